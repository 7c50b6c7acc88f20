"""``make stress``: long runs (``pytest -m stress``), their figures written to ``results/stress/summary.csv``.

One hour of samples in bounded memory, many injected faults on a long run, horizon 1000, and SIGINT / SIGKILL
during a long experiment run by the command line.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from faults import FaultInjector, assert_within_limits

import doe_mpc_cvx as dmc
from doe_mpc_cvx.studies.outputs import atomic_write

pytestmark = pytest.mark.stress
OUT = Path(__file__).resolve().parents[1] / "results" / "stress"
FIGURES: list[dict[str, object]] = []


@pytest.fixture(scope="module", autouse=True)
def summary():
    """Collect one row per figure and write ``results/stress/summary.csv`` (atomically) at the end."""
    yield
    table = pd.DataFrame(FIGURES, columns=["check", "figure", "value", "unit"])
    atomic_write(OUT / "summary.csv", lambda p: table.to_csv(p, index=False))


def record(check: str, figure: str, value: float, unit: str = "") -> None:
    FIGURES.append({"check": check, "figure": figure, "value": value, "unit": unit})


def test_one_hour_of_samples_runs_in_bounded_memory():
    """Peak RSS of 36000 steps against 9000, each in a fresh process: the difference is the result arrays."""
    script = Path(__file__).with_name("stress_memory.py")
    rows = {}
    for n in (9000, 36000):
        out = subprocess.run([sys.executable, str(script), str(n)], capture_output=True, text=True, check=True)
        _, rss, traced, arrays, failures = out.stdout.split()
        rows[n] = (float(rss), float(traced), float(arrays), int(failures))
        record(f"closed loop {n} steps (daqp, N = 50)", "peak RSS", float(rss), "MB")
        record(f"closed loop {n} steps (daqp, N = 50)", "tracemalloc peak during the loop", float(traced), "MB")
        record(f"closed loop {n} steps (daqp, N = 50)", "result arrays", float(arrays), "MB")
        record(f"closed loop {n} steps (daqp, N = 50)", "solver failures", int(failures))
    growth_rss = rows[36000][0] - rows[9000][0]
    growth_traced = rows[36000][1] - rows[9000][1]
    record("36000 vs 9000 steps", "peak RSS growth", growth_rss, "MB")
    record("36000 vs 9000 steps", "tracemalloc peak growth", growth_traced, "MB")
    # the loop holds per-sample arrays and one status string reference per step; nothing else grows
    assert growth_traced < 3 * (rows[36000][2] - rows[9000][2]) + 5.0
    assert growth_rss < 50.0


@pytest.mark.parametrize("backend", ["daqp", "cvxpy"])
def test_many_injected_faults_on_a_long_run(monkeypatch, backend):
    model = dmc.CathodeModel()
    n = 3000 if backend == "daqp" else 600
    faults = FaultInjector(rate=0.05, seed=11).install(monkeypatch)
    ctrl = dmc.DoeMpc(model, param="V", q_I=2.5e4, horizon=50, backend=backend, convexify="fold")
    res = dmc.run_closed_loop(model, ctrl, disturbance=dmc.InputStep(t=30.0), n_steps=n)
    assert res.solver_failures == len(faults.injected) and res.n_steps == n
    assert_within_limits(res, model.u0)
    record(f"fault injection, {backend}, {n} steps", "faults injected and survived", len(faults.injected))


def test_horizon_1000_is_allowed_but_slow():
    model = dmc.CathodeModel()
    start = time.perf_counter()
    ctrl = dmc.DoeMpc(model, param="V", q_I=2.5e4, horizon=1000, backend="daqp", convexify="fold")
    built = time.perf_counter() - start
    res = dmc.run_closed_loop(model, ctrl, n_steps=20)
    assert_within_limits(res, model.u0)
    record("horizon 1000 (daqp)", "controller build", built, "s")
    record("horizon 1000 (daqp)", "median solve", float(np.median(res.solve_times_s) * 1e3), "ms")
    record("horizon 1000 (daqp)", "solver failures in 20 steps", res.solver_failures)
    record("horizon 1000 (daqp)", "Hessian condition number", ctrl.hessian_condition)


LONG = """
study: long
n_steps: 3000
controller: {param: V, q_I: 2.5e+4, horizon: 50, backend: cvxpy}
outputs: {figures: []}
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_an_interrupted_long_experiment_leaves_no_partial_file_and_reruns_identically(tmp_path, sig):
    config = tmp_path / "long.yaml"
    config.write_text(LONG)
    proc = subprocess.Popen([sys.executable, "-m", "doe_mpc_cvx", "run", str(config), "--out", str(tmp_path / "cut"),
                             "--jobs", "1", "--quiet"], stderr=subprocess.PIPE, text=True, start_new_session=True)
    time.sleep(15.0)  # inside the 3000-step experiment (about 60 s on one core)
    assert proc.poll() is None
    os.killpg(proc.pid, sig)
    _, err = proc.communicate(timeout=60)
    folder = tmp_path / "cut" / "long"
    assert not (folder / "summary.csv").exists() and not [p for p in tmp_path.rglob(".*") if p.is_file()]
    if sig == signal.SIGINT:
        assert proc.returncode == 130 and err.strip().splitlines()[-1].startswith("interrupted:")
    full = tmp_path / "full"
    for out in (tmp_path / "cut", full):
        assert subprocess.run([sys.executable, "-m", "doe_mpc_cvx", "run", str(config), "--out", str(out), "--jobs",
                               "1", "--quiet"]).returncode == 0
    cut, ref = pd.read_csv(folder / "summary.csv"), pd.read_csv(full / "long" / "summary.csv")
    pd.testing.assert_frame_equal(cut, ref)
    series = pd.read_csv(next((folder / "timeseries").glob("*.csv")))
    assert len(series) == 3000
    record(f"long experiment interrupted by {signal.Signals(sig).name}", "rerun identical (1 = yes)", 1)
