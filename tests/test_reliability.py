"""Reliability: injected solver faults on both backends, the per-solve time budget, non-finite signals, Ctrl-C."""

import os
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pandas as pd
import pytest
from faults import FAULTS, FaultInjector, assert_within_limits
from hostile import finished_points

import doe_mpc_cvx as dmc
import doe_mpc_cvx.control.simulator as simulator
from doe_mpc_cvx.cli import main
from doe_mpc_cvx.control.backends import DaqpBackend
from doe_mpc_cvx.control.status import StepStatus

STUDY = """
study: faults
n_steps: 120
controller: {param: V, q_I: 2.0e+4, horizon: 10, backend: BACKEND}
outputs: {figures: []}
"""


@pytest.mark.parametrize("backend", ["daqp", "cvxpy"])
def test_injected_solver_faults_fall_back_are_counted_and_keep_the_limits(model, monkeypatch, backend):
    faults = FaultInjector(rate=0.3, seed=7).install(monkeypatch)
    ctrl = dmc.DoeMpc(model, param="V", q_I=2.0e4, horizon=10, backend=backend, convexify="fold")
    res = dmc.run_closed_loop(model, ctrl, disturbance=dmc.InputStep(t=3.0), n_steps=60)
    assert res.n_steps == 60 and faults.calls == 60
    assert set(faults.injected) == set(FAULTS) and res.solver_failures == len(faults.injected)
    failed = [s for s in res.status if not StepStatus.parse(s).ok]
    assert [StepStatus.parse(s).kind for s in failed] == [StepStatus.parse(FAULTS[f]).kind for f in faults.injected]
    assert all(s.startswith(FAULTS[f]) for s, f in zip(failed, faults.injected, strict=True))
    assert any("injected: division by zero" in s for s in failed)  # the exception's text is in the status
    assert_within_limits(res, 50.0)
    assert np.isfinite(res.fisher) and np.all(np.isnan(res.slack_kpa[[not StepStatus.parse(s).ok
                                                                       for s in res.status]]))


def test_a_programming_error_in_the_solver_call_is_not_swallowed(model, monkeypatch):
    def broken(self, *step):
        raise TypeError("a bug, not a solver failure")

    monkeypatch.setattr(DaqpBackend, "solve", broken)
    monkeypatch.setattr(DaqpBackend, "solve_step", broken)
    ctrl = dmc.DoeMpc(model, param="V", q_I=2.0e4, horizon=10, backend="daqp", convexify="fold")
    with pytest.raises(TypeError, match="a bug"):
        dmc.run_closed_loop(model, ctrl, n_steps=5)


@pytest.mark.parametrize("backend", ["daqp", "cvxpy"])
def test_injected_faults_are_counted_in_the_study_summary(tmp_path, monkeypatch, backend):
    faults = FaultInjector(rate=0.2, seed=3).install(monkeypatch)
    config = tmp_path / "faults.yaml"
    config.write_text(STUDY.replace("BACKEND", backend))
    assert main(["run", str(config), "--out", str(tmp_path), "--jobs", "1", "--quiet"]) == 0
    table = pd.read_csv(tmp_path / "faults" / "summary.csv")
    assert table["solver_failures"].tolist() == [len(faults.injected)] and len(faults.injected) > 10
    assert table["error"].isna().all() and table["n_steps"].tolist() == [120]
    series = pd.read_csv(next((tmp_path / "faults" / "timeseries").glob("*.csv")))
    assert sum(not StepStatus.parse(s).ok for s in series["status"]) == len(faults.injected)


@pytest.mark.parametrize("backend", ["daqp", "cvxpy"])
def test_a_real_time_budget_ends_slow_steps_as_user_limit(model, backend, monkeypatch):
    """1 ns: Clarabel stops every step; DAQP at least its cold first step on the QP with the soft output limits
    (warm starts may need no iteration, nor does the QP without them here)."""
    ctrl = dmc.DoeMpc(model, param="V", q_I=2.5e4, horizon=50, backend=backend, time_limit_s=1e-9, convexify="fold")
    monkeypatch.setattr(ctrl, "_outputs_free", lambda u_prev: False)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Solution may be inaccurate")  # cvxpy's word on user_limit
        res = dmc.run_closed_loop(model, ctrl, n_steps=20)
    failed = {s for s in res.status if not StepStatus.parse(s).ok}
    assert res.solver_failures >= 1 and failed == {"user_limit"}
    assert_within_limits(res, 50.0)


def test_time_limit_is_refused_for_a_solver_without_one(model):
    with pytest.raises(dmc.ControllerError, match="time_limit_s needs backend 'daqp' or solver CLARABEL"):
        dmc.DoeMpc(model, param="V", horizon=5, solver="OSQP", backend="cvxpy", time_limit_s=0.01, convexify="fold")
    with pytest.raises(dmc.ControllerError, match="positive number of seconds"):
        dmc.DoeMpc(model, param="V", horizon=5, time_limit_s=0.0, convexify="fold")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_reference_is_refused_up_front_naming_the_sample(model, bad):
    ref = np.full(50, 110000.0)
    ref[12] = bad
    ctrl = dmc.DoeMpc(model, param="V", horizon=5, backend="daqp", convexify="fold")
    with pytest.raises(dmc.SignalError, match=r"reference is \[-?(nan|inf)\] at sample 13 \(t = 1.3 s\)"):
        dmc.run_closed_loop(model, ctrl, reference=ref)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_measurement_stops_the_run_naming_the_step_and_quantity(model, monkeypatch, bad):
    step = simulator.ModelSimulator.step
    calls = []

    def sensor_fault(self, x, u):
        calls.append(1)
        x_next, y = step(self, x, u)
        return (np.full_like(x_next, bad), np.full_like(y, bad)) if len(calls) == 25 else (x_next, y)

    monkeypatch.setattr(simulator.ModelSimulator, "step", sensor_fault)
    ctrl = dmc.DoeMpc(model, param="V", horizon=5, backend="daqp", convexify="fold")
    with pytest.raises(dmc.SignalError, match=r"measured output is \[(nan|inf)\] at sample 25 \(t = 2.5 s\)"):
        dmc.run_closed_loop(model, ctrl, n_steps=40)


N_STEPS = 150
# The default backend: the interrupt's landing point does not depend on the solver (the run advances in short
# stopped-and-continued slices, see interrupt_after), and the cvxpy backend's 8 x 150 Clarabel solves cost a minute.
GRID = f"""
study: grid
n_steps: {N_STEPS}
controller: {{param: V, horizon: 30}}
outputs: {{figures: []}}
sweep:
  controller.q_I: [0.0, 5.0e+3, 1.0e+4, 1.5e+4, 2.0e+4, 2.5e+4, 3.0e+4, 3.5e+4]
"""
N_POINTS = 8


def _cli(config, out, jobs):
    return subprocess.Popen([sys.executable, "-m", "doe_mpc_cvx", "run", str(config), "--out", str(out), "--jobs",
                             str(jobs), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def interrupt_after(config, out, jobs, n_cached, sig):
    """Run the CLI and send ``sig`` to its process group (as a terminal's Ctrl-C does) once ``n_cached`` points are
    cached; return the exit code, stderr and the number of points cached.

    The run advances in short slices between SIGCONT and SIGSTOP of its group, and the cache is counted while the
    group is stopped: the signal reaches a run that is still in progress, however loaded the machine is (counting
    a running process left a window in which its last points and its summary could be written before the signal).
    """
    cache = out / config.stem / "cache"
    proc = _cli(config, out, jobs)
    deadline = time.monotonic() + 600  # generous: the machine may be shared
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
            os.killpg(proc.pid, signal.SIGSTOP)
            cached = len(finished_points(cache))
            assert cached < N_POINTS, "every point was cached within one slice: no run in progress to interrupt"
            if cached >= n_cached:
                break
            os.killpg(proc.pid, signal.SIGCONT)
        assert proc.poll() is None, "the run ended before the signal could be sent"
        os.killpg(proc.pid, sig)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGCONT)
    _, err = proc.communicate(timeout=60)
    return proc.returncode, err, len(finished_points(cache))


def assert_complete_files(folder):
    """No temporary leftovers; summary.csv and every time series parse completely."""
    assert not [p for p in folder.rglob(".*") if p.is_file()]
    table = pd.read_csv(folder / "summary.csv")
    for path in (folder / "timeseries").glob("*.csv"):
        series = pd.read_csv(path)
        assert len(series) == N_STEPS and series.notna()[["t_s", "u", "y", "status"]].all().all()
    return table.assign(error=table["error"].astype(object).fillna(""))


@pytest.mark.parametrize("sig", [signal.SIGINT, pytest.param(signal.SIGKILL, marks=pytest.mark.stress)])
def test_an_interrupted_parallel_sweep_exits_cleanly_and_resumes_to_identical_results(tmp_path, sig):
    config = tmp_path / "grid.yaml"
    config.write_text(GRID)
    code, err, cached = interrupt_after(config, tmp_path / "cut", 2, 1, sig)
    if sig == signal.SIGINT:  # the writes in progress remove their temporary files
        assert code == 130
        assert err == "interrupted: finished points are cached; run the same command again to continue\n"
        assert not [p for p in (tmp_path / "cut").rglob(".*") if p.is_file()]
    else:  # a write cut by SIGKILL may leave its temporary file: the rerun removes it (assert_complete_files)
        assert code == -signal.SIGKILL
    assert 1 <= cached < N_POINTS and not (tmp_path / "cut" / "grid" / "summary.csv").exists()
    assert main(["run", str(config), "--out", str(tmp_path / "cut"), "--jobs", "1", "--quiet"]) == 0  # resumes
    assert main(["run", str(config), "--out", str(tmp_path / "full"), "--jobs", "1", "--quiet"]) == 0
    resumed, full = assert_complete_files(tmp_path / "cut" / "grid"), assert_complete_files(tmp_path / "full" / "grid")
    pd.testing.assert_frame_equal(resumed, full)
