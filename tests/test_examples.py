"""The any-model examples in a short form, and output feedback of models measured by their outputs only.

The examples run through ``ctrl.start(reference).step(y)`` from noisy outputs (an extended Kalman filter); their
references are closed forms (a pure feedthrough's information is ``sum u^2``) and the experiments they replace (a
pulse test, constant feeds). The glitch cases compare one run with and without a single absurd reading.
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import numpy as np
import pytest

import doe_mpc_cvx as dmc

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import battery_cell
import fed_batch

pytestmark = pytest.mark.xdist_group("examples")


def within_limits(u_cmd: np.ndarray, u0: float, limits: dmc.Limits, dt: float) -> bool:
    u = np.concatenate([[u0], np.ravel(u_cmd)])
    return bool(limits.u_min <= u.min() and u.max() <= limits.u_max
                and np.abs(np.diff(u)).max() <= limits.du_dt_max * dt * (1 + 1e-12))


def test_battery_cell_design_from_noisy_voltages_beats_a_pulse_test_with_smaller_error_bars():
    out = battery_cell.run(n_steps=120)  # 2 min of the 15: the comparison holds with margin (its log det +4, not +1)
    design = out["design"]
    assert design.solver_failures == 0
    assert within_limits(design.u_cmd, 0.0, battery_cell.LIMITS, 1.0)
    assert out["fi_R0"] == pytest.approx(np.sum(design.u**2), rel=1e-12)
    assert out["design_logdet"] > out["pulses_logdet"] + 1.0
    fit, pulses = out["design_fit"], out["pulses_fit"]
    truth = np.array(list(battery_cell.THETA.values()))
    assert np.all(np.abs(fit.theta - truth) < 4 * fit.std_errors)  # the error bars cover the truth
    assert np.prod(fit.std_errors) < np.prod(pulses.std_errors)


def test_fed_batch_design_from_noisy_biomass_beats_every_constant_feed():
    out = fed_batch.run(n_steps=120)
    design = out["design"]
    assert design.solver_failures == 0
    assert within_limits(design.u_cmd, 0.0, fed_batch.LIMITS, fed_batch.DT_H)
    assert out["design_logdet"] > max(out["constant_logdet"].values())
    assert design.to_frame().columns[0] == "t_h"


def heater() -> dmc.GreyBoxModel:
    """Element and body temperatures (K), heating power (W), radiation from the element; the body is measured."""

    def f(x, u, th):
        loss = 5.67e-8 * 0.01 * (x[0] ** 4 - 293.0**4)
        return np.array([(u[0] - th[0] * (x[0] - x[1]) - loss) / 200.0,
                         (th[0] * (x[0] - x[1]) - th[1] * (x[1] - 293.0)) / 800.0])

    info = dmc.ModelInfo(input_names=("P",), output_names=("T_body",), input_units=("W",), output_units=("K",),
                         output_scale=(0.1,), limits=dmc.Limits(0.0, 200.0, 2.0, 290.0, 360.0), sample_time_s=5.0)
    return dmc.GreyBoxModel.nonlinear(f, lambda x, th: x[1:], theta={"k12": 2.0, "h": 1.5}, u0=60.0,
                                      x0=[330.0, 320.0], info=info)


def test_a_nonlinear_heater_measured_by_one_of_its_two_states_runs_from_noisy_outputs():
    model = heater()
    ctrl = dmc.DoeMpc(model, q_R=1.0, q_I=1.0, criterion="D", horizon=20)
    reference = np.full(120, model.operating_point().y0[0] + 3.0)
    exact = dmc.run_closed_loop(model, ctrl, reference=reference)
    noisy = dmc.run_closed_loop(model, ctrl, reference=reference, noise=0.05, seed=3)
    assert noisy.solver_failures == 0 and exact.solver_failures == 0
    assert within_limits(noisy.u_cmd, 60.0, model.info.limits, 5.0)
    assert abs(np.mean(noisy.y[-40:]) - reference[-1]) < 0.5  # offset-free from the filter's disturbance


def glitched_run(model, ctrl, reference, glitch: float | None, k_glitch: int, noise: float, seed: int = 0):
    """A bench loop of noisy outputs with, optionally, one absurd reading at sample ``k_glitch``."""
    rng = np.random.default_rng(seed)
    session = ctrl.start(reference, n_steps=reference.shape[0] - ctrl.horizon, observer="kalman",
                         measurement_noise=noise)
    sim = dmc.control.simulator.ModelSimulator(model, ctrl.params, ctrl.dt)
    x, u = sim.x.copy(), sim.u.copy()
    for k in range(session.n_steps):
        y = sim.output(x, u) + noise * rng.standard_normal(ctrl.n_outputs)
        if glitch is not None and k == k_glitch:
            y = np.full_like(y, glitch)
        u = np.atleast_1d(session.step(y))
        x, _ = sim.step(x, u)
    session.finish(sim.output(x, u))
    return session.result(), session.observer


def cathode_glitch_setup():
    """The model, a fresh controller and the reference of the cathode glitch test."""
    model = dmc.CathodeModel()
    return model, dmc.DoeMpc(model, param="V", q_I=500.0, r=0.3), dmc.benchmark_reference(model, 0.1)[:450]


@pytest.fixture(scope="module")
def cathode_clean_run():
    """The glitch-free noisy cathode loop both glitch tests compare with (the same seed, so the same run): computed
    once; each test gets its own copy."""
    model, ctrl, reference = cathode_glitch_setup()
    return glitched_run(model, ctrl, reference, None, 100, 100.0)[0]


@pytest.mark.parametrize("glitch", [np.finfo(np.float32).max, 1e9])
def test_one_absurd_pressure_reading_barely_changes_the_cathode_design(glitch, cathode_clean_run):
    model, ctrl, reference = cathode_glitch_setup()
    clean = copy.deepcopy(cathode_clean_run)
    hit, observer = glitched_run(model, ctrl, reference, glitch, 100, 100.0)
    assert observer.rejected >= 1 and hit.solver_failures == 0
    rms = np.sqrt(np.mean((hit.u_cmd[130:] - clean.u_cmd[130:]) ** 2))
    assert rms <= 0.5  # A
    assert hit.fisher >= 0.98 * clean.fisher


def test_one_absurd_reading_barely_changes_a_design_on_the_extended_filter():
    model = heater()
    ctrl = dmc.DoeMpc(model, q_R=1.0, q_I=1.0, criterion="D", horizon=20)
    reference = np.full(140, model.operating_point().y0[0] + 3.0)
    clean, _ = glitched_run(model, ctrl, reference, None, 30, 0.05)
    hit, observer = glitched_run(model, ctrl, reference, 1e9, 30, 0.05)
    assert observer.rejected >= 1 and hit.solver_failures == 0
    assert np.sqrt(np.mean((hit.u_cmd[60:] - clean.u_cmd[60:]) ** 2)) <= 0.5  # W
    assert np.linalg.slogdet(hit.fim)[1] >= np.linalg.slogdet(clean.fim)[1] - 0.02
