"""Start-up and the rerun from cache: what is imported before a file passed, and what a warm rerun redoes.

Properties, never timings (those are in results/bench/pipeline.csv): ``import doe_mpc_cvx`` and ``doe-mpc
validate`` of a file with a schema error load no solver, table or plotting library; a rerun of finished studies
computes no point, draws no figure and loads no solver, root finder, signal or plotting library; a removed figure
is drawn again, and only it; a changed configuration value computes again and redraws what depends on it;
``--force`` recomputes and redraws everything; the cached multi study and ceilings give the same tables as their
computation.

Each study of this file is computed once, by the module fixture ``computed`` (so the file runs on one xdist worker);
a test works on its own copy of that output folder, whose tables and figures are the ones the computation wrote.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from doe_mpc_cvx import workers
from doe_mpc_cvx.cli import main
from doe_mpc_cvx.studies import validation
from doe_mpc_cvx.studies.cache import EntryCache

# its module fixture is built once: the whole file runs on one xdist worker (make test: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("startup")

HEAVY = ("cvxpy", "scipy.signal", "scipy.optimize", "matplotlib", "pandas", "daqp")

DOE = """
study: warm_doe
n_steps: 40
controller: {param: V, q_I: 1.0e+4, horizon: 10}
sweep: {controller.q_R: [1.0, 2.0]}
outputs: {figures: [runs, pareto], timeseries: false}
"""
MULTI = """
kind: multi
study: warm_multi
model: {kind: cathode}
params: [c, V]
n_steps: 40
controller: {q_R: 1.0, horizon: 10, convexify: fold}
runs:
  - {name: single_V, criterion: trace, params: [V], q_I: 1.0e+4}
  - {name: D, criterion: D, q_I: 1.0e+6, r: spectral}
"""
VALIDATION = """
kind: validation
study: warm_validation
benchmark: {high: 70.0, step: 10.0, dwell_s: 1.0, rate_per_s: 10.0}
controller: {horizon: 10}
sigma: 100.0
monte_carlo: {n_realisations: 4, seed: 1, chunk_size: 2, workers: 1}
designs:
  - {signal: polarization}
  - {signal: doe, name: doe_V, param: V, q_I: 5.0e+4}
mismatch: {adaptive: false}
ceiling: {n_random_starts: 0}
"""

QUADTANK = """
kind: multi
study: warm_quadtank
model: {kind: quadtank}
params: [a1, gamma1]
dt: 1.0
n_steps: 30
benchmark: {kind: random_steps, seed: 0, min_dwell_s: 5.0, max_dwell_s: 10.0}
reference: operating_point
controller: {q_R: 1.0, horizon: 5, r: spectral, prior: benchmark, convexify: fold}
runs:
  - {name: D, criterion: D, q_I: 300.0}
"""
PARETO = """
kind: pareto
study: warm_pareto
horizon: 10
fronts: {V: {fold_q_I: [1.0e+3]}}
"""
#: The validation study with open-loop designs whose signals need scipy.signal (PRBS, chirp) and an adaptive one.
EXCITATIONS = VALIDATION.replace("study: warm_validation", "study: warm_excitations").replace(
    "  - {signal: polarization}\n", "  - {signal: polarization}\n"
    "  - {signal: prbs, low: 50.0, high: 70.0, bit_s: 0.5}\n"
    "  - {signal: chirp, low: 50.0, high: 70.0, f0_hz: 0.05, f1_hz: 1.0}\n").replace(
    "mismatch: {adaptive: false}", "mismatch: {cases: [{design: doe_V, plant: {V: 0.013}}], update_every_s: 2.0}")


def _loaded_after(code: str) -> tuple[list[str], subprocess.CompletedProcess[str]]:
    """Run ``code`` in a fresh interpreter; the heavy modules it left in ``sys.modules``."""
    probe = f"{code}\nimport sys\nprint('LOADED', [m for m in {HEAVY!r} if m in sys.modules])"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    line = next(x for x in done.stdout.splitlines() if x.startswith("LOADED"))
    return eval(line.removeprefix("LOADED ")), done


#: Runs each probe of a JSON list ``[name, code]`` in turn, each in its own namespace with its output captured and
#: the warnings filters restored, and prints one JSON line per probe: what it printed and the heavy modules loaded.
_PROBE_RUNNER = """
import contextlib, io, json, sys, warnings
for name, code in json.loads(sys.argv[1]):
    out, err = io.StringIO(), io.StringIO()
    with warnings.catch_warnings(), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        exec(compile(code, name, "exec"), {"__name__": "__main__"})
    loaded = [m for m in HEAVY if m in sys.modules]
    print(json.dumps({"name": name, "stdout": out.getvalue(), "stderr": err.getvalue(), "loaded": loaded}))
"""

SCHEMA_ERRORS = [
    ("study: bad\ncontroller: {horizon: -3}\n", "controller.horizon = -3"),
    ("kind: multi\nstudy: bad\nparams: [c]\nruns: []\n", "runs"),
    ("kind: validation\nstudy: bad\ndesigns: [{signal: chirp, low: 1.0e+9}]\n", "designs"),
    ("kind: pareto\nstudy: bad\nfronts: {W: {}}\n", "fronts"),
]


@pytest.fixture(scope="module")
def start_up(tmp_path_factory) -> dict[str, dict]:
    """The start-up probes, one after the other in one fresh interpreter: ``import doe_mpc_cvx``, ``--help``,
    ``validate`` of each file of :data:`SCHEMA_ERRORS`, and last the import of two names (which may load
    scipy.signal). Each probe but the last must leave no heavy module loaded, so each starts from an interpreter in
    which nothing heavy was imported either: what it loads is what it loads in an interpreter of its own (one
    interpreter instead of seven; a heavy module a probe loads is still seen after it, and after every later one)."""
    folder = tmp_path_factory.mktemp("start_up")
    cli = "from doe_mpc_cvx.cli import main\n"
    probes = [("import", "import doe_mpc_cvx"),
              ("help", f"{cli}try:\n    main(['--help'])\nexcept SystemExit:\n    pass")]
    for i, (text, _) in enumerate(SCHEMA_ERRORS):
        (folder / f"bad{i}.yaml").write_text(text)
        probes.append((f"validate{i}", f"{cli}print('EXIT', main(['validate', {str(folder / f'bad{i}.yaml')!r}]))"))
    probes.append(("names", "from doe_mpc_cvx import CathodeModel, prbs"))
    done = subprocess.run([sys.executable, "-c", f"HEAVY = {HEAVY!r}\n{_PROBE_RUNNER}", json.dumps(probes)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stderr == "", done.stderr  # every probe's output is in its own record
    results = [json.loads(line) for line in done.stdout.splitlines()]
    assert [r["name"] for r in results] == [name for name, _ in probes]
    return {r["name"]: r for r in results}


def test_importing_the_package_loads_no_solver_table_or_plotting_library(start_up):
    assert start_up["import"]["loaded"] == []
    loaded = start_up["names"]["loaded"]
    assert "cvxpy" not in loaded and "matplotlib" not in loaded


@pytest.mark.parametrize("case", range(len(SCHEMA_ERRORS)), ids=[m for _, m in SCHEMA_ERRORS])
def test_validate_of_a_schema_error_loads_no_controller(start_up, case):
    done, message = start_up[f"validate{case}"], SCHEMA_ERRORS[case][1]
    assert "EXIT 2" in done["stdout"]
    assert len(done["stderr"].strip().splitlines()) == 1 and message in done["stderr"], done["stderr"]
    assert done["loaded"] == [], f"imported before the schema passed: {done['loaded']}"


def test_help_loads_no_controller(start_up):
    assert "validate" in start_up["help"]["stdout"] and start_up["help"]["loaded"] == []


#: Every study of this file, by its file name in the folder of the fixture ``computed``.
STUDIES = {"doe.yaml": DOE, "multi.yaml": MULTI, "quadtank.yaml": QUADTANK, "excitations.yaml": EXCITATIONS,
           "pareto.yaml": PARETO, "validation.yaml": VALIDATION}


@pytest.fixture(scope="module")
def computed(tmp_path_factory) -> Path:
    """A folder with every study file of :data:`STUDIES` and ``out/``, where one in-process run computed them all."""
    folder = tmp_path_factory.mktemp("computed")
    for name, text in STUDIES.items():
        (folder / name).write_text(text)
    args = ["run", *(str(folder / name) for name in STUDIES), "--out", str(folder / "out"), "--jobs", "1", "--quiet"]
    assert main(args) == 0
    return folder


def _copy(computed: Path, tmp_path: Path) -> tuple[Path, Path]:
    """This test's copy of the computed folder (modification times kept, so figures are new files only when drawn
    again): the output folder and the path of a study file to write."""
    shutil.copytree(computed, tmp_path, dirs_exist_ok=True)
    return tmp_path / "out", tmp_path / "study.yaml"


def test_a_rerun_from_the_cache_loads_no_solver_root_finder_signal_or_plotting_library(computed, tmp_path):
    """Every kind (the quadruple tank's nonlinear model too): the second run, in a fresh interpreter, reads every
    point, table input and figure key from the cache; it needs pandas to write the tables, and nothing heavier."""
    out, _ = _copy(computed, tmp_path)
    paths = [str(tmp_path / name) for name in ("doe.yaml", "multi.yaml", "quadtank.yaml", "excitations.yaml",
                                               "pareto.yaml")]
    args = ["run", *paths, "--out", str(out), "--jobs", "1", "--quiet"]
    loaded, done = _loaded_after(f"from doe_mpc_cvx.cli import main\nprint('EXIT', main({args!r}))")
    assert "EXIT 0" in done.stdout, done.stderr
    assert done.stdout.count(": 0 points computed") == len(paths), done.stdout
    assert loaded == ["pandas"], f"a rerun from the cache imported {loaded}"


def _stamps(folder: Path) -> dict[str, tuple[int, int]]:
    """Every figure of a study folder with its inode and modification time (a redrawn figure is a new file)."""
    return {str(p.relative_to(folder)): (p.stat().st_ino, p.stat().st_mtime_ns) for p in folder.rglob("*.png")}


def _run(path: Path, out: Path, *extra: str) -> None:
    assert main(["run", str(path), "--out", str(out), "--jobs", "1", "--quiet", *extra]) == 0


def test_a_warm_rerun_computes_nothing_and_draws_no_figure_a_removed_one_is_drawn_again(computed, tmp_path, capsys):
    out, path = _copy(computed, tmp_path)
    for text in (DOE, MULTI):
        path.write_text(text)
        name = text.split("study: ")[1].split()[0]
        folder = out / name
        first = _stamps(folder)  # as the computation drew them
        table = pd.read_csv(folder / "summary.csv")
        assert len(first) >= 2
        capsys.readouterr()
        _run(path, out)
        assert f"{name}: 0 points computed" in capsys.readouterr().out
        assert _stamps(folder) == first  # not one figure drawn again
        pd.testing.assert_frame_equal(pd.read_csv(folder / "summary.csv"), table, check_exact=True)
        removed = sorted(first)[0]
        (folder / removed).unlink()
        _run(path, out)
        again = _stamps(folder)
        assert set(again) == set(first) and again[removed] != first[removed]
        assert {k: v for k, v in again.items() if k != removed} == {k: v for k, v in first.items() if k != removed}
        _run(path, out, "--force")
        assert all(_stamps(folder)[k] != again[k] for k in again)  # --force draws every figure again


def test_a_changed_value_computes_again_and_redraws_what_depends_on_it(computed, tmp_path, capsys):
    out, path = _copy(computed, tmp_path)
    first = _stamps(out / "warm_doe")
    capsys.readouterr()
    path.write_text(DOE.replace("q_R: [1.0, 2.0]", "q_R: [1.0, 3.0]"))
    _run(path, out)
    assert "warm_doe: 1 points computed, 1 from cache" in capsys.readouterr().out
    second = _stamps(out / "warm_doe")
    assert len(set(second) - set(first)) == 1  # the new point's figure
    assert all(second[k] != first[k] for k in second if k.startswith("pareto_"))  # the front has a new point
    unchanged = set(second) & set(first) - {k for k in second if k.startswith("pareto_")}
    assert unchanged and all(second[k] == first[k] for k in unchanged)  # the cached point's figure is kept

    fresh = pd.read_csv(out / "warm_multi" / "summary.csv")  # as computed
    logdet = _stamps(out / "warm_multi")
    capsys.readouterr()
    path.write_text(MULTI.replace("q_I: 1.0e+6", "q_I: 2.0e+6"))
    _run(path, out)
    assert "warm_multi: 2 points computed, 0 from cache" in capsys.readouterr().out
    changed = pd.read_csv(out / "warm_multi" / "summary.csv")
    assert changed.loc[changed["run"] == "D", "q_I"].item() == 2.0e6
    assert all(_stamps(out / "warm_multi")[k] != logdet[k] for k in logdet)
    path.write_text(MULTI)  # back to the first file: read from the cache, the same table as when computed
    _run(path, out)
    assert "warm_multi: 0 points computed, 2 from cache" in capsys.readouterr().out
    pd.testing.assert_frame_equal(pd.read_csv(out / "warm_multi" / "summary.csv"), fresh, check_exact=True)


def test_a_corrupted_multi_entry_is_discarded_and_computed_again(computed, tmp_path, capsys):
    out, path = _copy(computed, tmp_path)
    path.write_text(MULTI)
    fresh = pd.read_csv(out / "warm_multi" / "summary.csv")
    (entry,) = (out / "warm_multi" / "cache").glob("*.json")
    record = json.loads(entry.read_text())
    record["data"]["rows"][1]["run"] = "someone_else"  # with a valid digest: caught by the study's own checks
    with np.load(entry.with_suffix(".npz")) as arrays:
        EntryCache(entry.parent).store(record["key"], record["data"], dict(arrays))
    capsys.readouterr()
    _run(path, out)
    captured = capsys.readouterr()
    assert "warning: cache entry" in captured.err and "one row per run" in captured.err
    assert "warm_multi: 2 points computed" in captured.out
    again = pd.read_csv(out / "warm_multi" / "summary.csv")
    pd.testing.assert_frame_equal(again, fresh, check_exact=True)  # computed again: the same numbers


def test_validation_ceilings_are_read_from_the_cache(computed, tmp_path, monkeypatch):
    out, path = _copy(computed, tmp_path)
    path.write_text(VALIDATION)
    fresh = pd.read_csv(out / "warm_validation" / "summary.csv")
    assert len(list((out / "warm_validation" / "cache" / "ceilings").glob("*.json"))) == 2  # c and V
    def refuse(*args, **kwargs):
        raise AssertionError("a cached ceiling was computed again")

    monkeypatch.setattr(validation, "information_ceiling", refuse)
    first = _stamps(out / "warm_validation")
    _run(path, out)  # the whole summary from the cache
    pd.testing.assert_frame_equal(pd.read_csv(out / "warm_validation" / "summary.csv"), fresh, check_exact=True)
    assert _stamps(out / "warm_validation") == first
    (out / "warm_validation" / "ceiling.png").unlink()  # scored again, from the cached loops, chunks and ceilings
    _run(path, out)
    pd.testing.assert_frame_equal(pd.read_csv(out / "warm_validation" / "summary.csv"), fresh, check_exact=True)
    again = _stamps(out / "warm_validation")
    assert again["ceiling.png"] != first["ceiling.png"]
    assert {k: v for k, v in again.items() if k != "ceiling.png"} == {
        k: v for k, v in first.items() if k != "ceiling.png"}
    path.write_text(VALIDATION.replace("sigma: 100.0", "sigma: 50.0"))  # another noise: other ceilings
    with pytest.raises(AssertionError, match="computed again"):
        main(["run", str(path), "--out", str(out), "--jobs", "1", "--quiet"])


def test_the_shared_pool_starts_at_its_first_task_and_only_once(monkeypatch):
    from concurrent.futures import ThreadPoolExecutor
    from contextlib import contextmanager

    started: list[int] = []

    @contextmanager
    def fake_pool(n_workers=None, preload=()):
        started.append(n_workers)
        with ThreadPoolExecutor(n_workers) as pool:
            yield pool

    monkeypatch.setattr(workers, "worker_pool", fake_pool)
    with workers.pool_on_demand(2):
        pass
    assert started == []  # nothing submitted: no worker started
    with workers.pool_on_demand(2) as pool:
        assert list(pool.map(abs, [-1, -2, -3])) == [1, 2, 3]
        assert pool.submit(abs, -4).result() == 4
    assert started == [2]


def test_an_output_write_cut_short_leaves_no_key_that_vouches_for_it(tmp_path):
    """A figure of inputs A is on disk with A's key; the write of B's figure fails midway (Ctrl-C, a full disk):
    the file is then not up to date for A any more, so a later run of A draws it again."""
    from doe_mpc_cvx.studies.outputs import up_to_date, write_keyed

    path = tmp_path / "figure.png"
    write_keyed(path, "A", tmp_path, lambda p: p.write_bytes(b"drawn from A"))
    assert up_to_date(path, "A", tmp_path)

    def cut_short(tmp):
        tmp.write_bytes(b"half of B")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_keyed(path, "B", tmp_path, cut_short)
    assert path.read_bytes() == b"drawn from A"  # the atomic write left the old file ...
    assert not up_to_date(path, "A", tmp_path) and not up_to_date(path, "B", tmp_path)  # ... but no key for it
