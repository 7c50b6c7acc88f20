"""Closed-loop properties on the full paper experiment (1560 samples): reproduction, limits, the paper's results."""

import dataclasses

import numpy as np
import pytest
from conftest import HEATER_DT, heater_reference

import doe_mpc_cvx as dmc
from doe_mpc_cvx.control.estimator import noise_covariance
from doe_mpc_cvx.control.simulator import ModelSimulator
from doe_mpc_cvx.studies.config import load_study
from doe_mpc_cvx.studies.runner import run_experiment

# its module fixtures are built once: the whole file runs on one xdist worker (make test: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("closed_loop")

DISTURBANCE = dmc.InputStep(t=70.0, amplitude=-50.0)


@pytest.fixture(scope="module")
def reproduction(model):
    return dmc.run_closed_loop(model, dmc.DoeMpc(model, param="V", q_I=0.0, convexify="fold"))


@pytest.mark.parametrize("param", ["c", "V"])
def test_without_information_weight_the_mpc_reproduces_the_benchmark(model, benchmark, reproduction, param):
    assert reproduction.n_steps == benchmark.size == 1560
    fi_bench = dmc.fisher_information(model, benchmark, param)
    fi = dmc.fisher_information(model, reproduction.u, param)
    assert fi == pytest.approx(reproduction.fisher if param == "V" else fi)
    assert abs(fi / fi_bench - 1.0) < 0.01
    assert reproduction.tracking_rmse_kpa < 0.05
    np.testing.assert_allclose(reproduction.u, benchmark, atol=0.5)


@pytest.fixture(scope="module")
def disturbed(model):
    return dmc.run_closed_loop(model, dmc.DoeMpc(model, param="V", q_I=5e4, convexify="fold"), disturbance=DISTURBANCE)


def test_disturbed_run_solves_every_step_within_the_limits(disturbed):
    res = disturbed
    lim = res.limits
    assert res.solver_failures == 0
    # at CLARABEL_OPTIONS' tight gap, Clarabel stops a few V steps at the floating-point floor ("optimal_inaccurate")
    assert all(s in dmc.control.status.SOLVED_KINDS for s in res.status)
    rate = np.abs(np.diff(np.concatenate([[50.0], res.u_cmd])))
    assert rate.max() <= lim.du_dt_max * res.dt + 1e-6
    assert res.u_cmd.min() >= lim.u_min - 1e-6 and res.u_cmd.max() <= lim.u_max + 1e-6
    assert res.u.min() >= lim.u_min and res.u.max() <= lim.u_max
    # the applied current differs from the command by the unknown step from sample 700 on
    np.testing.assert_allclose(res.u[:700], res.u_cmd[:700])
    assert np.all(res.u[700:] <= res.u_cmd[700:] - 50.0 + 1e-9) or res.u[700:].min() == 0.0
    assert np.all(np.isfinite(res.slack_kpa)) and res.max_slack_kpa >= 0.0
    assert res.disturbance == "step -50 A at 70 s"
    frame = res.to_frame()
    assert len(frame) == 1560 and {"u", "u_cmd", "y", "y_ref", "psi_V", "slack_kpa", "solve_ms"} <= set(frame)


def test_a_disturbance_that_forces_a_pressure_violation_is_absorbed_by_the_slack(model):
    """A +100 A step under a tight 130 kPa limit: the rate limit cannot undo it at once, the pressure overshoots."""
    limits = dataclasses.replace(dmc.CATHODE_LIMITS, y_max=130000.0)
    ctrl = dmc.DoeMpc(model, param="V", q_I=0.0, horizon=20, limits=limits, convexify="fold")
    res = dmc.run_closed_loop(model, ctrl, disturbance=dmc.InputStep(t=10.0, amplitude=100.0),
                              reference=np.full(300, 128000.0))
    assert res.solver_failures == 0
    assert res.y.max() > 130000.0  # the plant is pushed above the limit by the disturbance ...
    assert res.max_slack_kpa > 1.0  # ... the QP stays feasible and reports the slack it needed ...
    assert res.y[-50:].max() < 130000.0  # ... and brings the pressure back within the limit
    assert np.nanmax(res.slack_kpa[:95]) < 1e-6  # no slack before the disturbance


@pytest.fixture(scope="module")
def paper_runs():
    study = load_study("experiments/paper.yaml")
    return {(cfg.controller.param, cfg.disturbance is None): run_experiment(cfg) for cfg in study.runs}


def test_paper_headline_gains_are_reached_undisturbed(paper_runs):
    c_row = paper_runs[("c", True)].row
    v_row = paper_runs[("V", True)].row
    assert c_row["fisher_gain_pct"] >= 10.3
    assert v_row["fisher_gain_pct"] >= 132.0
    for row in (c_row, v_row):
        assert row["solver_failures"] == 0 and row["n_steps"] == 1560 and np.isfinite(row["tracking_rmse_kpa"])


def test_paper_disturbed_scenarios_are_reported_against_the_disturbed_benchmark(model, benchmark, paper_runs):
    for param in ("c", "V"):
        row = paper_runs[(param, False)].row
        assert row["disturbance"] == "step -50 A at 70 s"
        bench_disturbed = np.clip(benchmark + DISTURBANCE.values(benchmark.size, 0.1), 0.0, 350.0)
        assert row["fisher_benchmark"] == pytest.approx(dmc.fisher_information(model, bench_disturbed, param))
        assert row["fisher_gain_pct"] > 0.0 and row["solver_failures"] == 0
    # the step alone raises the benchmark's FI for V by ~45 % and lowers it for c by ~20 %
    fi_v = paper_runs[("V", False)].row["fisher_benchmark"] / paper_runs[("V", True)].row["fisher_benchmark"]
    fi_c = paper_runs[("c", False)].row["fisher_benchmark"] / paper_runs[("c", True)].row["fisher_benchmark"]
    assert 1.35 < fi_v < 1.55 and 0.7 < fi_c < 0.9


def test_paper_qualitative_behaviour(paper_runs, benchmark):
    # c: the MPC raises the current to push the pressure up (paper section 3, Fig. 2a, 2c)
    c_res = paper_runs[("c", True)].result
    assert np.mean(c_res.y - c_res.y_ref) > 500.0
    assert np.mean(c_res.u) > np.mean(benchmark)
    # V: the current moves at the rate limit far more often than the benchmark and oscillates (Fig. 2d)
    v_res = paper_runs[("V", True)].result
    du = np.diff(np.concatenate([[50.0], v_res.u]))
    du_bench = np.diff(np.concatenate([[50.0], benchmark]))
    at_limit = np.mean(np.abs(du) > 0.99)
    assert at_limit > 0.65 > 0.4 > np.mean(np.abs(du_bench) > 0.99)
    reversals = np.sum(np.diff(np.sign(du[np.abs(du) > 0.5])) != 0)
    assert reversals >= 6


def test_the_paper_study_reproduces_its_committed_summary(paper_runs):
    """run_closed_loop (a plant and an ExperimentSession) gives the numbers of results/paper/summary.csv."""
    import pandas as pd

    committed = pd.read_csv("results/paper/summary.csv")
    for _, row in committed.iterrows():
        run = paper_runs[(row["param"], row["disturbance"] == "none")].row
        for column in ("fisher", "fisher_benchmark", "fisher_gain_pct", "tracking_rmse_kpa", "r", "r_min"):
            assert run[column] == pytest.approx(row[column], rel=1e-8, abs=1e-12), column
        assert run["max_slack_kpa"] == pytest.approx(row["max_slack_kpa"], abs=1e-9)
        assert run["solver_failures"] == row["solver_failures"] == 0


@pytest.mark.parametrize("case", ["cathode, state measured", "heater, output only"])
def test_an_undisturbed_run_is_a_bench_loop_that_reports_every_applied_input(model, heater, case):
    """run_closed_loop tells the session the applied input only under a disturbance (without one it is the command);
    a loop that reports it at every step, as a bench does, gives the same record to the bit: the cathode with its
    state measured, and a two-state heater (its own units and 5 s samples) measured by its noisy output only."""
    n = 200
    if case.startswith("cathode"):
        plant, noise, reference = model, None, dmc.benchmark_reference(model, 0.1)
        options = {"param": "V", "q_I": 2.5e4, "horizon": 15, "convexify": "fold"}
    else:
        plant, noise, reference = heater, 0.05, heater_reference(n)
        options = {"param": "k", "q_I": 1e2, "horizon": 10, "sigma": noise, "dt": HEATER_DT}
    result = dmc.run_closed_loop(plant, dmc.DoeMpc(plant, **options), reference=reference, n_steps=n, noise=noise,
                                 seed=3)
    ctrl = dmc.DoeMpc(plant, **options)  # a new one: a controller's solver starts where its last run ended
    covariance = None if noise is None else noise_covariance(noise, 1)  # the sensor of run_closed_loop, seed 3
    session = ctrl.start(reference, n_steps=n, plan_from="command", measurement_noise=covariance)
    sim, rng = ModelSimulator(plant, ctrl.params, ctrl.dt), np.random.default_rng(3)
    root = None if noise is None else np.sqrt(np.linalg.eigh(covariance)[0])[None, :]
    x, u_applied = sim.x.copy(), None
    y = sim.output(x, sim.u)

    def reading():
        return (y, x) if noise is None else (y + root @ rng.standard_normal(y.size), None)

    for _ in range(n):
        u_applied = np.atleast_1d(session.step(*reading(), u_applied))
        x, y = sim.step(x, u_applied)
    session.finish(*reading(), u_applied)
    reported = session.result(plant)
    for name in ("u_cmd", "u", "psi"):
        np.testing.assert_array_equal(getattr(reported, name), getattr(result, name), err_msg=name)
    assert reported.fisher == result.fisher and np.ptp(result.u_cmd) > 0  # the design moved the input
