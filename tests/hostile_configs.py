"""A seeded generator of hostile study files, and a worker that runs each through ``doe-mpc validate`` under caps.

:func:`generate` returns ``n`` cases (a fixed seed gives the same cases): huge, tiny, infinite and NaN numbers,
wrong types, booleans and quoted numbers in every numeric field of the three study kinds; deep nesting; alias
bombs; duplicate and unknown keys; huge sweeps; bad study names; bad file kinds (FIFO, ``/dev/zero``, directory,
oversized, binary, not UTF-8) for the study file and its CSV reference; damaged text; Python tags and unreadable
values. Each case is a dict (JSON-serialisable) that :func:`materialise` writes into a folder.

``python hostile_configs.py CASES.json RESULTS.jsonl`` is the worker: it limits its own address space
(``RLIMIT_AS``), then runs every case in-process through :func:`doe_mpc_cvx.cli.main` with a per-case deadline
(``SIGALRM``), and writes one JSON line per case: exit code, stdout, stderr, seconds, and any exception that
escaped (a traceback a user would see) or the deadline.
"""

from __future__ import annotations

import contextlib
import copy
import io
import itertools
import json
import os
import random
import re
import resource
import signal
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
SECRET = "SECRET_TOKEN=abc123"
#: Per-case deadline (s) and the worker's address-space cap (bytes; the interpreter with numpy and cvxpy
#: imported reserves about 0.5 GB).
DEADLINE_S = 30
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


def _small_doe() -> dict[str, Any]:
    """The paper study with a short horizon (quick to validate), long enough for its disturbance at 70 s."""
    tree = yaml.safe_load((ROOT / "experiments" / "paper.yaml").read_text())
    tree["n_steps"] = 800
    tree["controller"]["horizon"] = 10
    return tree


def _base(rng: random.Random) -> tuple[str, dict[str, Any]]:
    kind = rng.choice(["doe", "doe", "doe", "validation", "multi_cathode", "multi_quadtank"])
    if kind == "doe":
        return kind, _small_doe()
    name = {"validation": "validation", "multi_cathode": "cathode_joint", "multi_quadtank": "quadtank"}[kind]
    return kind, yaml.safe_load((ROOT / "experiments" / f"{name}.yaml").read_text())


def _numbers_of(kind: str) -> list[str]:
    return {"doe": DOE_NUMBERS, "validation": VALIDATION_NUMBERS}.get(kind, MULTI_NUMBERS)


def _case_number(rng: random.Random) -> dict[str, Any]:
    kind, tree = _base(rng)
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        tree = _set_path(tree, rng.choice(_numbers_of(kind)), rng.choice(HOSTILE_VALUES))
    return {"category": "numbers", "text": _dump(tree)}


def _case_type(rng: random.Random) -> dict[str, Any]:
    tree = _set_path(_small_doe(), rng.choice(DOE_OTHERS), rng.choice(HOSTILE_VALUES))
    return {"category": "types", "text": _dump(tree)}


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
    return {"category": "unknown", "text": _dump(tree)}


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
    return {"category": "sweep", "text": _dump(tree)}


def _case_name(rng: random.Random) -> dict[str, Any]:
    _, tree = _base(rng)
    tree["study"] = rng.choice(BAD_NAMES)
    return {"category": "name", "text": _dump(tree)}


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


GENERATORS = [_case_number, _case_number, _case_number, _case_type, _case_nesting, _case_alias, _case_duplicate,
              _case_unknown, _case_sweep, _case_name, _case_file, _case_text, _case_value]


def generate(n: int, seed: int = 11) -> list[dict[str, Any]]:
    """``n`` hostile cases, the same for the same seed; every category appears when ``n >= 13``."""
    _install_resolver()
    rng = random.Random(seed)
    cases = []
    for i in range(n):
        case = GENERATORS[i % len(GENERATORS)](rng)
        case["id"] = i
        cases.append(case)
    return cases


def materialise(case: dict[str, Any], folder: Path) -> Path:
    """Write a case's study file (and the files it names) into ``folder``; return the path to validate."""
    config = folder / "study.yaml"
    special = case.get("special", "")
    text = case["text"]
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


def run_case(case: dict[str, Any]) -> dict[str, Any]:
    """Run one case through ``doe-mpc validate`` in this process; what a user would see, and how long it took."""
    from doe_mpc_cvx.cli import main

    with tempfile.TemporaryDirectory() as tmp:
        config = materialise(case, Path(tmp))
        out, err = io.StringIO(), io.StringIO()
        escaped = ""
        start = time.perf_counter()
        signal.alarm(DEADLINE_S)
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                code = main(["validate", str(config)])
        except _Deadline:
            code, escaped = -1, f"deadline of {DEADLINE_S} s exceeded"
        except BaseException as exc:  # what the command line would show as a traceback
            code, escaped = -2, "".join(traceback.format_exception(exc))[-2000:]
        finally:
            signal.alarm(0)
        seconds = time.perf_counter() - start
    return {"id": case["id"], "category": case["category"], "special": case.get("special", ""), "code": code,
            "stdout": out.getvalue(), "stderr": err.getvalue(), "escaped": escaped, "seconds": seconds,
            "maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}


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
