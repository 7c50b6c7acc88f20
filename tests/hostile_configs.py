"""A seeded generator of hostile study files, and a worker that runs each through ``doe-mpc validate`` under caps.

:func:`generate` returns ``n`` cases (a fixed seed gives the same cases): huge, tiny, infinite and NaN numbers,
wrong types, booleans and quoted numbers in every numeric field of the four study kinds; ``q_I: {max_rmse: e}``
mappings; CSV reference profiles (in range, above the output limits, of 1 Pa or 1e-300 Pa, NaN, unordered);
combinations of values each within its schema range; deep nesting; alias bombs; duplicate and unknown keys; huge
sweeps; bad study names; bad file kinds (FIFO, ``/dev/zero``, directory, oversized, binary, not UTF-8) for the
study file and its CSV reference; damaged text; Python tags and unreadable values. Each case is a dict
(JSON-serialisable) that :func:`materialise` writes into a folder. The study files are short (100 samples, horizon
5, two noise realisations), so that every one that ``validate`` accepts can be run.

``python hostile_configs.py CASES.json RESULTS.jsonl`` is the worker: it limits its own address space
(``RLIMIT_AS``), then runs every case in-process through :func:`doe_mpc_cvx.cli.main` with a per-case deadline
(``SIGALRM``): ``validate``, and for a file it accepts ``run`` (unless :func:`too_costly` says it would take more
than the campaign's budget), and writes one JSON line per case: exit codes, stdout, stderr, seconds, and any
exception that escaped (a traceback a user would see) or the deadline.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import io
import itertools
import json
import math
import os
import random
import re
import resource
import signal
import sys
import tempfile
import time
import traceback
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
SECRET = "SECRET_TOKEN=abc123"
#: Per-case deadline (s) of ``validate`` and of ``run``, and the worker's address-space cap (bytes; the interpreter
#: with numpy and cvxpy imported reserves about 0.5 GB).
DEADLINE_S = 30
RUN_DEADLINE_S = 120
ADDRESS_SPACE_BYTES = 3 * 1024**3

HOSTILE_VALUES: list[Any] = [
    1e308, -1e308, 1e-308, 1e-300, 5e-324, float("inf"), float("-inf"), float("nan"), 0, -1, -0.0, 1e12, 10**30,
    2**63, True, False, "2.5e4", "1e5", "", "abc", None, [], [1, 2], {}, {"a": 1}, 0.5, 1.5, 1e6, 2000, 345, 1e-3,
]
DOE_NUMBERS = [
    "model.c", "model.V", "model.T", "model.stoichiometry", "model.n_cells", "model.u0", "model.p_atm", "plant.c",
    "plant.V", "benchmark.high", "benchmark.step", "benchmark.dwell_s", "benchmark.rate_per_s", "limits.u_min",
    "limits.u_max", "limits.du_dt_max", "limits.y_min", "limits.y_max", "disturbance.t", "disturbance.amplitude",
    "controller.q_R", "controller.q_I", "controller.r", "controller.horizon", "controller.sigma",
    "controller.slack_penalty", "n_steps", "seed", "outputs.best_max_rmse_kpa", "controller.r.r_min_factor",
    "runs[0].controller.q_I", "reference.steps", "reference.steps[0][1]",
]
DOE_OTHERS = ["study", "kind", "description", "controller.param", "controller.backend", "controller.solver",
              "outputs.figures", "outputs.timeseries", "reference", "reference.kind", "runs", "sweep", "disturbance",
              "reference.path", "plant", "model", "runs[0]"]
VALIDATION_NUMBERS = [
    "sigma", "monte_carlo.n_realisations", "monte_carlo.guess_spread", "monte_carlo.chunk_size",
    "monte_carlo.workers", "mismatch.update_every_s", "ceiling.n_random_starts", "designs[3].bit_s",
    "designs[4].min_hold_s", "designs[5].n_tones", "designs[6].f1_hz", "designs[1].q_I", "designs[3].low",
    "mismatch.cases[0].plant.V", "model.u0", "benchmark.dwell_s", "limits.u_max", "controller.horizon",
    "controller.q_I", "designs[3].seed", "mismatch.adaptive",
]
MULTI_NUMBERS = ["dt", "n_steps", "benchmark.min_dwell_s", "benchmark.seed", "controller.q_R", "controller.horizon",
                 "controller.prior", "runs[0].q_I", "runs[0].weights", "model.values.u0", "controller.r", "runs[1].r",
                 "model.values.n_cells", "params", "runs", "runs[0].name"]
PARETO_NUMBERS = ["q_R", "horizon", "reversal_starts", "fronts.V.fold_q_I[0]", "fronts.V.tangent_q_I[0]",
                  "fronts.V.tangent_r[0]", "disturbances[0]", "fronts.V", "fronts", "offline.tol"]
#: Keys set to values within their schema ranges (log-uniform between the bounds), several at a time: what the
#: schema accepts must run (or be refused by a cross-field check in one line).
IN_RANGE = {
    "doe": {"model.c": (1e-12, 1e-2), "model.V": (1e-6, 100.0), "model.T": (200.0, 500.0), "model.u0": (1.0, 340.0),
            "model.stoichiometry": (1.0, 20.0), "model.p_atm": (3e4, 2e5), "plant.c": (1e-12, 1e-2),
            "plant.V": (1e-6, 100.0), "limits.y_min": (1e3, 1.5e5), "limits.y_max": (1.1e5, 1e7),
            "limits.du_dt_max": (1e-3, 1e6), "controller.q_R": (1e-6, 1e6), "runs[1].controller.q_I": (1e-6, 1e9),
            "runs[0].controller.q_I": (1e-9, 1e9), "controller.sigma": (1.0, 1e6), "controller.slack_penalty":
            (1e-3, 1e9), "reference": (1e3, 1e7), "benchmark.high": (60.0, 1e4), "limits.u_max": (60.0, 1e4)},
    "validation": {"sigma": (1.0, 1e6), "mismatch.cases[0].plant.V": (1e-6, 100.0), "model.V": (1e-6, 100.0),
                   "mismatch.cases[2].plant.c": (1e-12, 1e-2), "designs[1].q_I": (1e-9, 1e9),
                   "model.c": (1e-12, 1e-2), "designs[2].q_I": (1e-6, 1e9), "controller.q_R": (1e-6, 1e6),
                   "monte_carlo.guess_spread": (1e-3, 0.9)},
    "multi_cathode": {"runs[0].q_I": (1e-9, 1e9), "runs[3].q_I": (1e-6, 1e9), "controller.q_R": (1e-6, 1e6),
                      "controller.prior": (1e-12, 1e12), "model.values.V": (1e-6, 100.0),
                      "model.values.c": (1e-12, 1e-2)},
    "multi_quadtank": {"model.values.a1": (1e-3, 999.0), "model.values.a3": (1e-3, 999.0), "runs[0].q_I": (1e-6, 1e9),
                       "model.values.gamma1": (1e-3, 0.999), "controller.q_R": (1e-6, 1e6)},
    "pareto": {"fronts.V.tangent_q_I[0]": (1e-9, 1e9), "fronts.V.tangent_r[0]": (1e-9, 1e12), "q_R": (1e-6, 1e6),
               "fronts.V.fold_q_I[0]": (1e-9, 1e9)},
}
#: ``q_I: {max_rmse: e}`` targets (kPa), reachable, loose and unreachable ones and hostile values.
RMSE_TARGETS: list[Any] = [1e-6, 1e-3, 0.05, 0.5, 2.0, 5.0, 20.0, 50.0, 1000.0, 1001.0, 0.0, -1.0, float("nan"),
                           float("inf"), True, "5", None, [], {}]
#: CSV reference profiles (t_s, y_Pa rows).
PROFILES = {
    "in range": [(0, 110000), (3, 140000), (6, 120000)], "above y_max": [(0, 120000), (4, 200000)],
    "one pascal": [(0, 1)], "1e-300 pascal": [(0, 1e-300), (5, 110000)], "ten MPa": [(0, 1e7)], "beyond": [(0, 2e7)],
    "one row": [(2, 130000)], "unordered": [(5, 110000), (1, 120000)], "below y_min": [(0, 5e4), (2, 110000)],
    "nan": [(0, "nan")], "long": [(0.05 * k, 110000 + 20000 * (k % 3)) for k in range(300)],
}
BAD_NAMES = ["..", ".", "...", "../escape", "a/b", "", "x" * 300, "ü", "-rf", 123, True, None, "a b", "/abs"]


def _lol_bomb(levels: int = 9) -> str:
    names = "abcdefghijk"[:levels]
    text = f"{names[0]}: &{names[0]} [lol,lol,lol,lol,lol,lol,lol,lol,lol]\n"
    for prev, name in itertools.pairwise(names):
        text += f"{name}: &{name} [{','.join([f'*{prev}'] * 9)}]\n"
    return text


class _Dumper(yaml.SafeDumper):
    """Quotes the strings that the study loader would read as numbers (``'2.5e4'`` stays text)."""


def _install_resolver() -> None:
    from doe_mpc_cvx.studies.studyfile import YAML12_FLOAT, YAML12_INT

    _Dumper.add_implicit_resolver("tag:yaml.org,2002:float", YAML12_FLOAT, list("-+.0123456789"))
    _Dumper.add_implicit_resolver("tag:yaml.org,2002:int", YAML12_INT, list("-+0123456789"))


def _dump(tree: Any) -> str:
    return yaml.dump(tree, Dumper=_Dumper, sort_keys=False, allow_unicode=True)


class _Later:
    """A case's study file text, dumped from ``tree`` only if the case is kept (:func:`generate`): drawing a case
    takes no random number after its tree, so a dropped case needs no text."""

    def __init__(self, tree: Any) -> None:
        self.tree = tree


_PART = re.compile(r"([^.\[\]]+)|\[(\d+)\]")


def _set_path(tree: Any, dotted: str, value: Any) -> Any:
    """``tree`` with ``value`` at ``a.b[2].c`` (creating mappings on the way where needed)."""
    tree = copy.deepcopy(tree)
    parts = [name if name else int(index) for name, index in _PART.findall(dotted)]
    node = tree
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(part, int):
            if not isinstance(node, list) or part >= len(node):
                return tree
            if last:
                node[part] = value
            node = node[part]
            continue
        if not isinstance(node, dict):
            return tree
        if last:
            node[part] = value
        elif not isinstance(node.get(part), dict | list):
            node[part] = {}
        node = node[part]
    return tree


@functools.cache
def _shipped(name: str) -> dict[str, Any]:
    """``experiments/<name>.yaml`` as parsed, read once (copy it before changing it)."""
    return yaml.safe_load((ROOT / "experiments" / f"{name}.yaml").read_text())


def _small_doe() -> dict[str, Any]:
    """The paper study, short: 100 samples, horizon 5, its disturbance at 5 s."""
    tree = copy.deepcopy(_shipped("paper"))
    tree["n_steps"] = 100
    tree["controller"]["horizon"] = 5
    tree["sweep"]["disturbance"][1]["t"] = 5.0
    return tree


def _small(kind: str) -> dict[str, Any]:
    """A shipped study of ``kind``, short (see :func:`_small_doe`): the validation study on a 70 A polarization
    curve with two noise realisations in this process, the multi studies over 100 and 60 samples, a Pareto study
    of three V points."""
    if kind == "doe":
        return _small_doe()
    if kind == "pareto":
        return {"kind": "pareto", "study": "fronts", "horizon": 5, "reversal_starts": 1, "disturbances": ["none"],
                "fronts": {"V": {"fold_q_I": [1.0e+3], "tangent_q_I": [300.0], "tangent_r": [0.3]}}}
    name = {"validation": "validation", "multi_cathode": "cathode_joint", "multi_quadtank": "quadtank"}[kind]
    tree = copy.deepcopy(_shipped(name))
    tree["controller"]["horizon"] = 5
    if kind == "validation":
        tree["benchmark"] = {"high": 70.0, "step": 10.0, "dwell_s": 1.0, "rate_per_s": 10.0}
        tree["monte_carlo"] = {"n_realisations": 2, "seed": 1, "guess_spread": 0.3, "chunk_size": 25, "workers": 1}
    else:
        tree["n_steps"] = 100 if kind == "multi_cathode" else 60
    return tree


def _base(rng: random.Random) -> tuple[str, dict[str, Any]]:
    kind = rng.choice(["doe", "doe", "doe", "validation", "multi_cathode", "multi_quadtank", "pareto"])
    return kind, _small(kind)


def _numbers_of(kind: str) -> list[str]:
    return {"doe": DOE_NUMBERS, "validation": VALIDATION_NUMBERS, "pareto": PARETO_NUMBERS}.get(kind, MULTI_NUMBERS)


def _case_number(rng: random.Random) -> dict[str, Any]:
    kind, tree = _base(rng)
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        tree = _set_path(tree, rng.choice(_numbers_of(kind)), rng.choice(HOSTILE_VALUES))
    return {"category": "numbers", "text": _Later(tree)}


def _case_type(rng: random.Random) -> dict[str, Any]:
    tree = _set_path(_small_doe(), rng.choice(DOE_OTHERS), rng.choice(HOSTILE_VALUES))
    return {"category": "types", "text": _Later(tree)}


def _case_nesting(rng: random.Random) -> dict[str, Any]:
    depth = rng.choice([33, 100, 1000, 50_000])
    opening = rng.choice(["[", "{a: ", "study: x\nmodel: ", "study: x\nsweep: {controller.q_I: "])
    if opening.startswith("study"):
        text = opening + "[" * depth + "1" + "]" * depth + ("}" if "sweep" in opening else "") + "\n"
    elif rng.random() < 0.5:
        text = opening * depth
    else:
        text = "".join("  " * i + "a:\n" for i in range(min(depth, 300))) + "  " * min(depth, 300) + "b: 1\n"
    return {"category": "nesting", "text": text}


def _case_alias(rng: random.Random) -> dict[str, Any]:
    text = rng.choice([
        _lol_bomb(9), _lol_bomb(rng.randint(2, 8)),
        "study: &s x\nmodel: {u0: 50}\n",
        "base: &b {q_I: 1.0}\nstudy: x\ncontroller: *b\n",
        "study: x\ncontroller: &c {q_I: 1.0}\nruns:\n  - controller: {<<: *c, param: c}\n",
        "study: x\nsweep: {controller.q_I: &l [1, 2]}\nruns: [*l]\n",
    ])
    return {"category": "alias", "text": text}


def _case_duplicate(rng: random.Random) -> dict[str, Any]:
    _, tree = _base(rng)
    lines = yaml.safe_dump(tree, default_flow_style=False, sort_keys=False).splitlines()
    entries = [i for i, line in enumerate(lines) if re.match(r"^\s*(- )?[A-Za-z_][\w.]*: \S", line)]
    i = rng.choice(entries)
    indent, rest = re.match(r"^(\s*(?:- )?)(.*)$", lines[i]).groups()
    lines.insert(i + 1, " " * len(indent) + rest)
    return {"category": "duplicate", "text": "\n".join(lines) + "\n"}


def _case_unknown(rng: random.Random) -> dict[str, Any]:
    _, tree = _base(rng)
    section = rng.choice([None, *(k for k, v in tree.items() if isinstance(v, dict))])
    key = rng.choice(["bogus", "q_i", "Horizon", "controler", "__class__", "0", "model.c", "ünïcode"])
    if section is None:
        tree[key] = rng.choice(HOSTILE_VALUES)
    else:
        tree[section] = {**tree[section], key: rng.choice(HOSTILE_VALUES)}
    return {"category": "unknown", "text": _Later(tree)}


def _case_sweep(rng: random.Random) -> dict[str, Any]:
    tree = _small_doe()
    tree.pop("sweep", None)
    choice = rng.random()
    if choice < 0.5:  # a huge grid, mostly beyond the cap
        keys = rng.sample(["controller.q_I", "controller.q_R", "model.T", "controller.sigma", "limits.y_max"],
                          rng.randint(2, 4))
        size = rng.choice([10, 30, 100, 1000])
        tree["sweep"] = {k: [float(1 + j) for j in range(size)] for k in keys}
    elif choice < 0.8:  # hostile values inside a small grid
        tree["sweep"] = {rng.choice(DOE_NUMBERS): [rng.choice(HOSTILE_VALUES) for _ in range(rng.randint(1, 3))]}
    else:  # malformed sweeps
        tree["sweep"] = rng.choice([5, "controller.q_I", [], {"controller.q_I": 5}, {"nope.q_I": [1]},
                                    {"controller": [1]}, {"controller.q_I": []}, {"study": ["a", "b"]},
                                    {"controller.q_I.x": [1]}, {"runs": [[]]}])
    return {"category": "sweep", "text": _Later(tree)}


def _case_name(rng: random.Random) -> dict[str, Any]:
    _, tree = _base(rng)
    tree["study"] = rng.choice(BAD_NAMES)
    return {"category": "name", "text": _Later(tree)}


def _case_file(rng: random.Random) -> dict[str, Any]:
    special = rng.choice(["fifo", "devzero", "directory", "missing", "empty", "binary", "latin1", "oversized",
                          "symlink_loop", "ref_devzero", "ref_directory", "ref_fifo", "ref_binary", "ref_secret",
                          "ref_missing", "ref_passwd", "ref_empty", "ref_nan"])
    return {"category": "file", "special": special, "text": "study: x\nn_steps: 40\ncontroller: {horizon: 10}\n"}


def _case_text(rng: random.Random) -> dict[str, Any]:
    source = rng.choice(sorted((ROOT / "experiments").glob("*.yaml")))
    text = source.read_text()
    cut = rng.randrange(len(text))
    text = text[:cut] if rng.random() < 0.5 else text[:cut] + text[cut + 1:]
    return {"category": "text", "text": text.replace("horizon: 50", "horizon: 10")}


def _case_value(rng: random.Random) -> dict[str, Any]:
    text = rng.choice([
        "study: x\nseed: " + "9" * 5000 + "\n", "study: x\nseed: 2023-02-30\n", "study: !!python/name:os.system\n",
        "study: x\ncontroller: !!python/object/apply:os.system [echo pwned]\n", "study: !!binary aGk=\n",
        "study: x\nmodel: !!set {a, b}\n", "study: x\ncontroller: !!omap [{q_I: 1}]\n", "study: x\n? [a, b]\n: 1\n",
        "study: x\ndescription: " + "x" * 200_000 + "\n", "study: x\nmodel: {u0: 1e5}\n", "study: x\n\x00\n",
        "study: x\ncontroller: {q_I: 0x10}\n", "study: x\ncontroller: {horizon: 0o12}\n", "study: x\nn_steps: 1_0\n",
        "--- \nstudy: x\n--- \nstudy: y\n", "study: x\nmodel: {u0: 1:30}\n", "[1, 2, 3]\n", "just text\n", "~\n",
    ])
    return {"category": "value", "text": text}


def _case_rmse(rng: random.Random) -> dict[str, Any]:
    """``q_I: {max_rmse: e}``: reachable, loose and unreachable targets, a tolerance, hostile values and keys."""
    tree = _small_doe()
    target: dict[str, Any] = {"max_rmse": rng.choice(RMSE_TARGETS)}
    if rng.random() < 0.3:
        target["tolerance"] = rng.choice([0.01, 0.1, 0.5, 0.6, 0.0, "0.1"])
    if rng.random() < 0.1:
        target[rng.choice(["bogus", "max_rms"])] = 1.0
    tree["runs"] = [{"controller": {"param": rng.choice(["c", "V"]), "q_I": target}}]
    tree["controller"]["convexify"] = rng.choice(["fold", "tangent"])
    if rng.random() < 0.4:
        tree["reference"] = {"steps": [[0.0, rng.choice([110000.0, 130000.0, 150000.0, 170000.0])]]}
    if rng.random() < 0.7:
        tree.pop("sweep")
    return {"category": "rmse", "text": _Later(tree)}


def _case_csv(rng: random.Random) -> dict[str, Any]:
    """A CSV reference profile of the kinds in :data:`PROFILES`."""
    tree = _small_doe()
    tree.pop("sweep")
    tree["reference"] = {"path": "profile.csv"}
    rows = PROFILES[rng.choice(sorted(PROFILES))]
    return {"category": "csv", "text": _Later(tree), "profile": "t_s,y_Pa\n" + "".join(f"{t},{y}\n" for t, y in rows)}


def _log_uniform(rng: random.Random, low: float, high: float) -> float:
    return float(f"{math.exp(rng.uniform(math.log(low), math.log(high))):.4g}")


def _case_in_range(rng: random.Random) -> dict[str, Any]:
    """Two to four keys of one study set to values within their ranges (:data:`IN_RANGE`)."""
    kind, tree = _base(rng)
    ranges = IN_RANGE[kind]
    for key in rng.sample(sorted(ranges), rng.randint(2, min(4, len(ranges)))):
        value = _log_uniform(rng, *ranges[key])
        if key == "reference":
            tree["reference"] = {"steps": [[0.0, value]]}
        else:
            tree = _set_path(tree, key, value)
    return {"category": "in_range", "text": _Later(tree)}


GENERATORS = [_case_number, _case_number, _case_number, _case_type, _case_nesting, _case_alias, _case_duplicate,
              _case_unknown, _case_sweep, _case_name, _case_file, _case_text, _case_value, _case_rmse, _case_csv,
              _case_in_range, _case_in_range]


def generate(n: int, seed: int = 11, keep: Iterable[int] | None = None) -> list[dict[str, Any]]:
    """``n`` hostile cases, the same for the same seed; every category appears when ``n >= 17``. With ``keep``,
    only the cases of those ids (in id order): all ``n`` are drawn, so each is the case ``generate(n)`` gives."""
    _install_resolver()
    rng = random.Random(seed)
    kept = set(range(n) if keep is None else keep)
    cases = []
    for i in range(n):
        case = GENERATORS[i % len(GENERATORS)](rng)
        if i in kept:
            if isinstance(case["text"], _Later):
                case["text"] = _dump(case["text"].tree)
            cases.append(case | {"id": i})
    return cases


def materialise(case: dict[str, Any], folder: Path) -> Path:
    """Write a case's study file (and the files it names) into ``folder``; return the path to validate."""
    config = folder / "study.yaml"
    special = case.get("special", "")
    text = case["text"]
    if "profile" in case:
        (folder / "profile.csv").write_text(case["profile"])
    if special.startswith("ref_"):
        name = {"ref_passwd": "/etc/passwd", "ref_missing": "absent.csv"}.get(special, "profile.csv")
        text += f"reference: {{path: '{name}'}}\n"
        profile = folder / "profile.csv"
        if special == "ref_devzero":
            profile.symlink_to("/dev/zero")
        elif special == "ref_directory":
            profile.mkdir()
        elif special == "ref_fifo":
            os.mkfifo(profile)
        elif special == "ref_binary":
            profile.write_bytes(bytes(range(256)) * 4)
        elif special == "ref_secret":
            profile.write_text(f"{SECRET}\n1,2\n")
        elif special == "ref_empty":
            profile.write_text("")
        elif special == "ref_nan":
            profile.write_text("t_s,y_Pa\n0,nan\n1,1e400\n")
    if special == "fifo":
        os.mkfifo(config)
    elif special == "devzero":
        config.symlink_to("/dev/zero")
    elif special == "directory":
        config.mkdir()
    elif special == "missing":
        pass
    elif special == "symlink_loop":
        config.symlink_to(config)
    elif special == "empty":
        config.write_text("")
    elif special == "binary":
        config.write_bytes(bytes(random.Random(case["id"]).randrange(256) for _ in range(4096)))
    elif special == "latin1":
        config.write_bytes((text + "description: caf\xe9\n").encode("latin-1"))
    elif special == "oversized":
        config.write_text(text + "#" * 300_000 + "\n")
    else:
        config.write_text(text, encoding="utf-8", errors="surrogateescape")
    return config


class _Deadline(BaseException):
    """Raised by SIGALRM in the worker when a case exceeds :data:`DEADLINE_S` (a hang)."""


def _on_alarm(signum: int, frame: Any) -> None:
    raise _Deadline


def _invoke(argv: list[str], deadline_s: int) -> dict[str, Any]:
    """``doe-mpc <argv>`` in this process: exit code, stdout, stderr, an exception that escaped, seconds."""
    from doe_mpc_cvx.cli import main

    out, err = io.StringIO(), io.StringIO()
    escaped = ""
    start = time.perf_counter()
    signal.alarm(deadline_s)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(argv)
    except _Deadline:
        code, escaped = -1, f"deadline of {deadline_s} s exceeded"
    except BaseException as exc:  # what the command line would show as a traceback
        code, escaped = -2, "".join(traceback.format_exception(exc))[-2000:]
    finally:
        signal.alarm(0)
    return {"code": code, "stdout": out.getvalue(), "stderr": err.getvalue(), "escaped": escaped,
            "seconds": time.perf_counter() - start}


#: The campaign's budget of one run: points (each with its figures), closed-loop samples times the horizon, fitted
#: samples, worker processes.
RUN_BUDGET = {"points": 64, "loop": 2_000_000, "fits": 5_000_000, "processes": 1}


def too_costly(config: Path) -> str | None:
    """Why running a file ``validate`` accepted would exceed :data:`RUN_BUDGET` (None if it does not): a legitimate
    study of a million samples, 100,000 noise realisations or 1024 worker processes is no campaign case."""
    from doe_mpc_cvx.studies.experiment import Experiment
    from doe_mpc_cvx.studies.registry import load

    _, study = load(config)
    kind = getattr(study, "kind", "doe")
    points = len(getattr(study, "runs", None) or study.designs)
    if kind == "doe":
        loop = sum(Experiment.from_config(p).n_steps * p.controller.horizon * (1 if isinstance(
            p.controller.q_I, float) else 25) for p in study.runs)
        fits = processes = 0
    elif kind == "validation":
        from doe_mpc_cvx.studies.validation import _Study

        n, mc = _Study(study, Path(".")).n, study.monte_carlo
        loops = len(study.designs) + 3 * len(study.mismatch.cases)
        loop, fits = n * loops * study.controller.horizon, n * mc.n_realisations * (loops + len(study.designs))
        processes = mc.workers or 1
    else:
        n = getattr(study, "n_steps", None) or 1560
        loop, fits, processes = n * len(study.runs) * study.controller.horizon if kind == "multi" else (
            n * len(study.runs) * study.horizon * (1 + study.reversal_starts + len(study.pulse_starts))), 0, 1
    for what, value in (("points", points), ("loop", loop), ("fits", fits), ("processes", processes)):
        if value > RUN_BUDGET[what]:
            return f"{what} {value:,} > {RUN_BUDGET[what]:,}"
    return None


def run_case(case: dict[str, Any]) -> dict[str, Any]:
    """Run one case through ``doe-mpc validate`` in this process, and a file it accepts through ``doe-mpc run``
    (unless :func:`too_costly`): what a user would see, and how long it took."""
    with tempfile.TemporaryDirectory() as tmp:
        config = materialise(case, Path(tmp))
        result = {"id": case["id"], "category": case["category"], "special": case.get("special", ""),
                  **_invoke(["validate", str(config)], DEADLINE_S)}
        if result["code"] == 0:
            skipped = too_costly(config)
            if skipped:
                result["run_skipped"] = skipped
            else:
                run = _invoke(["run", str(config), "--out", str(Path(tmp) / "out"), "--jobs", "1", "--quiet"],
                              RUN_DEADLINE_S)
                result |= {f"run_{key}": value for key, value in run.items()}
    return result | {"maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}


def worker(cases_file: Path, results_file: Path) -> None:
    """Run every case of ``cases_file`` under the address-space cap, one JSON line per case in ``results_file``."""
    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE_BYTES, ADDRESS_SPACE_BYTES))
    signal.signal(signal.SIGALRM, _on_alarm)
    import doe_mpc_cvx.cli
    import doe_mpc_cvx.studies.registry  # noqa: F401

    cases = json.loads(cases_file.read_text())
    with results_file.open("w") as handle:
        for case in cases:
            handle.write(json.dumps(run_case(case)) + "\n")
            handle.flush()


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    worker(Path(sys.argv[1]), Path(sys.argv[2]))
