"""Any grey-box model: feedthrough, given starts, time units and the checks at construction.

References: central finite differences of the model's own simulation, closed forms (a pure feedthrough's
information is ``sum u^2``), and a second formulation of the same predictions (the condensed predictions against a
step-by-step simulation).
"""

from __future__ import annotations

import numpy as np
import pytest

import doe_mpc_cvx as dmc
from doe_mpc_cvx.errors import ControllerError, ModelError
from doe_mpc_cvx.maths.responses import impulse_responses
from doe_mpc_cvx.maths.sensitivity import AugmentedModel, condense, discretise

LIMITS = dmc.Limits(u_min=-5.0, u_max=5.0, du_dt_max=2.0, y_min=3.0, y_max=4.2)


def cell(soc: float = 0.6, **theta: float) -> dmc.GreyBoxModel:
    """A 1-RC cell: state of charge (an integrator) and RC voltage; terminal voltage with the R0 feedthrough."""

    def f(x, u, th):
        return np.array([-u[0] / 9000.0, -x[1] / (th[1] * th[2]) + u[0] / th[2]])

    def g(x, u, th):
        return np.array([3.0 + 0.9 * x[0] - 0.3 * x[0] ** 2 + 0.6 * x[0] ** 3 - x[1] - th[0] * u[0]])

    info = dmc.ModelInfo(input_names=("I",), output_names=("V",), input_units=("A",), output_units=("mV",),
                         output_scale=(1e-3,), limits=LIMITS, sample_time_s=1.0)
    values = {"R0": 0.01, "R1": 0.015, "C1": 2000.0, **theta}
    return dmc.GreyBoxModel.nonlinear(f, g, theta=values, u0=0.0, x0=[soc, 0.0], info=info, steady_state=False)


def pulses(n: int) -> np.ndarray:
    return np.resize(np.concatenate([np.full(10, 5.0), np.zeros(20), np.full(10, -5.0), np.zeros(20)]), n)


def finite_difference_psi(model, u, params, rel=1e-6):
    cols = []
    for name in params:
        v = model.parameter(name)
        yp, _ = dmc.output_sensitivities(model.with_parameters(**{name: v * (1 + rel)}), u, params[:1])
        ym, _ = dmc.output_sensitivities(model.with_parameters(**{name: v * (1 - rel)}), u, params[:1])
        cols.append((yp - ym) / (2 * rel * v))
    return np.stack(cols, axis=1)


def test_pure_feedthrough_information_is_the_sum_of_squared_inputs():
    model, u = cell(), pulses(200)
    assert dmc.fisher_information(model, u, "R0") == pytest.approx(np.sum(u**2), rel=1e-12)


def test_feedthrough_and_given_start_sensitivities_match_finite_differences():
    model, u = cell(), pulses(150)
    params = ("R0", "R1", "C1")
    _, psi = dmc.output_sensitivities(model, u, params)
    fd = finite_difference_psi(model, u, params)
    assert np.abs(psi - fd).max() <= 1e-6 * np.abs(fd).max()


def test_a_given_start_is_not_moved_to_a_steady_state():
    model = cell(soc=0.3)
    assert model.operating_point().x0.tolist() == [0.3, 0.0]
    assert np.all(model.steady_state_sensitivity() == 0.0)
    y, _ = dmc.output_sensitivities(model, np.full(50, 2.0), ["R0"])
    assert y[-1, 0] < y[0, 0]  # discharging: the voltage falls, there is no steady state to return to


def test_an_integrator_at_a_steady_state_is_one_model_error_that_suggests_a_given_start():
    def f(x, u, th):
        return np.array([-u[0] / 9000.0, -x[1] / th[0] + u[0]])

    with pytest.raises(ModelError, match="steady_state=False"):
        dmc.GreyBoxModel.nonlinear(f, lambda x, th: x[:1], theta={"tau": 30.0}, u0=0.0, x0=[0.6, 0.0])


def linear_with_feedthrough() -> dmc.GreyBoxModel:
    def matrices(th):
        a = np.array([[-th[0], 0.2], [0.0, -0.5]])
        b = np.array([[1.0, 0.0], [0.3, th[1]]])
        c = np.array([[1.0, 0.0], [0.5, 1.0]])
        d = np.array([[th[2], 0.0], [0.0, 0.1 * th[1]]])
        return a, b, c, d

    return dmc.GreyBoxModel.linear(matrices, theta={"a": 0.8, "b": 0.7, "d": 0.4}, n_inputs=2,
                                   info=dmc.ModelInfo(input_names=("u1", "u2"), output_names=("y1", "y2"),
                                                      sample_time_s=0.5))


def test_linear_feedthrough_simulation_impulse_responses_and_finite_differences_agree():
    model = linear_with_feedthrough()
    u = np.random.default_rng(3).normal(size=(80, 2))
    disc = discretise(model, ("a", "b", "d"))
    y, psi = disc.simulate(u)
    y_fast, psi_fast = impulse_responses(disc, 80).respond(u)
    assert np.allclose(y_fast, y, rtol=0, atol=1e-10) and np.allclose(psi_fast, psi, rtol=0, atol=1e-10)
    fd = finite_difference_psi(model, u, ("a", "b", "d"))
    assert np.abs(psi - fd).max() <= 1e-6 * np.abs(fd).max()
    assert np.allclose(y[0], disc.y0 + (disc.C @ disc.Bd + disc.D) @ (u[0] - disc.u0))  # sample 1 sees u_0 via D


def test_condensed_predictions_with_feedthrough_equal_the_simulation():
    model = linear_with_feedthrough()
    disc = discretise(model, ("a", "d"))
    horizon = 12
    pred = condense(AugmentedModel.from_discrete(disc), horizon)
    du = np.random.default_rng(4).normal(size=(horizon, 2))
    u = np.cumsum(du, axis=0) + disc.u0  # from rest at the operating point
    y, psi = disc.simulate(u)
    predicted = pred.Phi @ du.ravel() + pred.offset  # zero augmented state: at rest
    assert np.allclose(predicted[pred.rows(0)], (y - disc.y0).ravel(), atol=1e-10)
    for i in range(2):
        assert np.allclose(predicted[pred.rows(1 + i)], psi[:, i].ravel(), atol=1e-10)


def test_supplied_derivatives_are_checked_against_the_complex_step():
    def matrices(th):
        return np.array([[-th[0]]]), np.array([[1.0]]), np.array([[th[1]]])

    def wrong(th):  # dA/da is -1; this says -10
        return np.array([[[-10.0]], [[0.0]]]), np.zeros((2, 1, 1)), np.array([[[0.0]], [[1.0]]]), np.zeros((2, 1))

    with pytest.raises(ModelError, match="dA for parameter 'a'"):
        dmc.GreyBoxModel.linear(matrices, theta={"a": 1.0, "c": 2.0}, n_inputs=1, derivatives=wrong)


@pytest.mark.parametrize(("f", "message"), [
    (lambda x, u, th: np.array([np.nan * x[0]]), "not finite"),
    (lambda x, u, th: np.array([-th[0] * np.abs(x[0] - 1.0) + u[0]]), "complex step"),
])
def test_model_functions_are_checked_at_the_start_point_in_one_line(f, message):
    kwargs = dict(theta={"k": 2.0}, u0=1.0, x0=[0.5], steady_state=False,
                  info=dmc.ModelInfo(input_names=("u",), output_names=("y",), sample_time_s=0.1))
    with pytest.raises(ModelError, match=message):
        dmc.GreyBoxModel.nonlinear(f, lambda x, th: x, **kwargs)


def test_an_integration_step_that_explodes_is_refused_with_the_remedy():
    def stiff(x, u, th):
        return np.array([-th[0] * (x[0] - u[0])])

    info = dmc.ModelInfo(input_names=("u",), output_names=("y",), sample_time_s=1.0)
    with pytest.raises(ModelError, match="substeps"):
        dmc.GreyBoxModel.nonlinear(stiff, lambda x, th: x, theta={"k": 500.0}, u0=0.0, x0=[1.0], info=info,
                                   steady_state=False, substeps=2)


def test_a_parameter_no_output_depends_on_is_refused_at_construction():
    def matrices(th):
        return np.array([[-1.0]]), np.array([[1.0]]), np.array([[1.0 + 0.0 * th[1]]])

    model = dmc.GreyBoxModel.linear(matrices, theta={"a": 1.0, "ghost": 2.0}, n_inputs=1,
                                    info=dmc.ModelInfo(input_names=("u",), output_names=("y",), sample_time_s=0.1,
                                                       limits=dmc.Limits(-1.0, 1.0, 1.0)))
    with pytest.raises(ControllerError, match="'ghost'"):
        dmc.DoeMpc(model, param="ghost", q_I=1.0, horizon=5)


def test_time_unit_names_the_time_columns_and_is_checked():
    model = cell()
    info = dmc.ModelInfo(input_names=("I",), output_names=("V",), sample_time_s=0.01, time_unit="h")
    hours = dmc.GreyBoxModel.nonlinear(model.f, model.g, theta=dict(zip(model.param_names, model.theta, strict=True)),
                                       u0=0.0,
                                       x0=[0.6, 0.0], info=info, steady_state=False)
    ctrl = dmc.DoeMpc(hours, param="R0", q_R=1.0, q_I=1.0, horizon=5)
    res = dmc.run_closed_loop(hours, ctrl, reference=np.full(20, 3.56))
    assert res.to_frame().columns[0] == "t_h" and res.schedule().columns[0] == "t_h"
    with pytest.raises(ModelError, match="time_unit"):
        dmc.GreyBoxModel.nonlinear(model.f, model.g, theta={"R0": 0.01, "R1": 0.015, "C1": 2000.0}, u0=0.0,
                                   x0=[0.6, 0.0], steady_state=False,
                                   info=dmc.ModelInfo(input_names=("I",), output_names=("V",), time_unit="days"))


def test_the_cell_design_keeps_its_limits_and_beats_a_pulse_test():
    model = cell()
    n = 120  # 2 min: the design's log det is 4.2 above the pulses' (5.2 on 240 samples), the test asks for 1
    ctrl = dmc.DoeMpc(model, q_R=0.0, q_I=1.0, r=1e-3, criterion="D", horizon=20, sigma=1e-3, reversal_starts=2)
    res = dmc.run_closed_loop(model, ctrl, reference=np.full(n, 3.5616), noise=1e-3, seed=1)
    u = np.concatenate([[0.0], res.u_cmd])
    assert res.solver_failures == 0
    assert LIMITS.u_min <= u.min() and u.max() <= LIMITS.u_max and np.abs(np.diff(u)).max() <= 2.0 + 1e-9
    theta = np.array([0.01, 0.015, 2000.0])

    def log_det(v):
        return np.linalg.slogdet(dmc.fisher_information(model, v, ["R0", "R1", "C1"]) * np.outer(theta, theta))[1]

    assert log_det(res.u) > log_det(pulses(n)) + 1.0
