"""The online session against a hostile caller: re-targeting mid-run, readings that are not numbers or not real."""

from __future__ import annotations

import numpy as np
import pytest

import doe_mpc_cvx as dmc
from doe_mpc_cvx.control.simulator import ModelSimulator


@pytest.fixture(scope="module")
def model() -> dmc.CathodeModel:
    return dmc.CathodeModel()


def controller(model: dmc.CathodeModel) -> dmc.DoeMpc:
    return dmc.DoeMpc(model, param="V", q_I=500.0, r=0.3, horizon=20)


def run(session: dmc.ExperimentSession, model, n: int, reading=None) -> None:
    """``n`` samples of the exact cathode; ``reading(k, y)`` may replace what the bench reports."""
    sim = ModelSimulator(model, ("V",), 0.1)
    x, u = sim.x.copy(), sim.u.copy()
    for k in range(n):
        y = sim.output(x, u)
        u = np.atleast_1d(session.step(y if reading is None else reading(k, y)))
        x, _ = sim.step(x, u)
    session.finish(sim.output(x, u))


def test_a_controller_retargeted_mid_session_is_booked_like_a_retune(model):
    ctrl = controller(model)
    session = ctrl.start(n_steps=80)
    sim = ModelSimulator(model, ("V",), 0.1)
    x, u = sim.x.copy(), sim.u.copy()
    for k in range(80):
        if k == 40:
            ctrl.retarget(model.with_parameters(V=0.012))
        u = np.atleast_1d(session.step(sim.output(x, u)))
        x, _ = sim.step(x, u)
    session.finish(sim.output(x, u))
    np.testing.assert_allclose(session.information, session.result().fim, rtol=1e-9)


def test_a_reference_that_is_not_numbers_is_one_signal_error(model):
    with pytest.raises(dmc.SignalError, match="reference has values of type"):
        controller(model).start(["a"] * 10)


def test_a_noise_level_without_a_finite_variance_is_refused_by_its_name(model):
    session = controller(model).start(measurement_noise=1e300, observer="kalman")
    with pytest.raises(dmc.SignalError, match="no finite variance"):
        session.step(model.operating_point().y0)


def test_a_stuck_sensor_is_reported_in_the_result_and_a_healthy_run_reports_nothing(model):
    healthy = controller(model).start(n_steps=120, observer="kalman", measurement_noise=100.0)
    run(healthy, model, 120)
    assert healthy.result().warnings == ()
    stuck = controller(model).start(n_steps=120, observer="kalman", measurement_noise=100.0)
    frozen = {}

    def reading(k, y):
        if k >= 60:
            frozen.setdefault("y", y)
            return frozen["y"]
        return y

    run(stuck, model, 120, reading)
    notes = [note for note in stuck.result().warnings if "stuck sensor" in note]
    assert len(notes) == 1 and "for 60 samples from sample 60" in notes[0]


def test_a_glitch_is_reported_as_a_rejected_reading(model):
    session = controller(model).start(n_steps=60, observer="kalman", measurement_noise=100.0)
    run(session, model, 60, lambda k, y: y * 1e4 if k == 30 else y)
    notes = session.result().warnings
    assert len(notes) == 1 and notes[0].startswith("1 readings failed the filter's innovation test")
