"""The controller's pieces on their own (issue 14): the criteria table, the choice of r, the typed step status, the
Parameters after a fast-path step, and one weighting of the information rows per step."""

import numpy as np
import pytest
from conftest import augmented_trajectory

import doe_mpc_cvx as dmc
from doe_mpc_cvx.control.criteria import CRITERION_TABLE, InformationCriterion
from doe_mpc_cvx.control.penalty import R_AUTO_FACTOR, RMinFactor, choose_r, penalised_hessian
from doe_mpc_cvx.control.qp import PredictionRows
from doe_mpc_cvx.control.status import StepStatus


def _state_and_reference(ctrl: dmc.DoeMpc) -> tuple[np.ndarray, np.ndarray]:
    """A state after a ramp of the current (one parameter; several: the operating point) and a reference 3 kPa up."""
    if len(ctrl.params) == 1:
        state = augmented_trajectory(ctrl.disc, ctrl.augmented, np.linspace(50.0, 80.0, 20))[0][-1]
    else:
        state = np.zeros(ctrl.augmented.A.shape[0])
    return state, np.full(ctrl.horizon, ctrl.disc.y0[0] + 3000.0)


def test_a_criterion_added_to_the_table_is_used_by_the_controller(model, monkeypatch):
    """A test-local criterion with the constant weight 2 I: the fold's QP is the trace criterion's at 2 q_I."""
    monkeypatch.setitem(CRITERION_TABLE, "double", InformationCriterion(lambda fim, w: 2.0 * np.eye(fim.shape[0]),
                                                                        varies=False))
    kwargs = {"param": "V", "horizon": 15, "convexify": "fold"}
    double = dmc.DoeMpc(model, criterion="double", q_I=1e3, **kwargs)
    trace = dmc.DoeMpc(model, criterion="trace", q_I=2e3, **kwargs)
    assert double.r_min == pytest.approx(trace.r_min, rel=1e-12) and double.r == pytest.approx(trace.r, rel=1e-12)
    state, y_ref = _state_and_reference(trace)
    np.testing.assert_allclose(double.solve(state, 80.0, y_ref).du_plan, trace.solve(state, 80.0, y_ref).du_plan,
                               atol=1e-6)
    np.testing.assert_allclose(dmc.criterion_weight("double", np.eye(2)), 2.0 * np.eye(2))
    with pytest.raises(dmc.ControllerError, match="criterion = 'nope': use one of trace, D, A, E, double"):
        dmc.DoeMpc(model, criterion="nope", **kwargs)


def test_the_choice_of_r_is_one_function_for_construction_and_steps():
    assert choose_r("auto", "fold", 100.0, 1.0) == R_AUTO_FACTOR * 100.0 + 1.0
    assert choose_r("spectral", "fold", 100.0, 1.0) == R_AUTO_FACTOR * 100.0 + 1.0
    assert choose_r(RMinFactor(2.0), "fold", 100.0, 1.0) == 201.0
    assert choose_r(150.0, "fold", 100.0, 1.0) == 150.0
    with pytest.raises(dmc.HessianNotPositiveDefiniteError):
        choose_r(50.0, "fold", 100.0, 1.0)  # at construction a number below r_min is refused
    assert choose_r(50.0, "fold", 100.0, 1.0, strict=False) == R_AUTO_FACTOR * 100.0 + 1.0  # at a step: a floor
    assert choose_r("auto", "tangent", 100.0, 1.0) == 0.0 and choose_r(0.3, "tangent", 100.0, 1.0) == 0.3
    with pytest.raises(dmc.ControllerError, match="plain move penalty"):
        choose_r("spectral", "tangent", 100.0, 1.0)


@pytest.mark.parametrize("text", ["optimal", "optimal_inaccurate", "infeasible", "user_limit",
                                  "solver_error: cycling", "solver_error: ValueError: injected: bad data",
                                  "invalid_data: a Parameter value makes the QP data infinite or NaN",
                                  "limit_violation: the planned moves are not finite (solver status optimal)"])
def test_a_step_status_reads_back_from_its_text(text):
    status = StepStatus.parse(text)
    assert str(status) == text and status.kind == text.split(":")[0]
    assert status.ok == (status.kind in ("optimal", "optimal_inaccurate"))


def test_a_status_text_of_no_known_kind_is_a_solver_error():
    status = StepStatus.parse("something odd")
    assert status.kind == "solver_error" and status.detail == "something odd" and not status.ok


def test_a_step_reports_a_typed_status(model):
    ctrl = dmc.DoeMpc(model, param="V", q_I=1e3, horizon=15, convexify="fold")
    state, y_ref = _state_and_reference(ctrl)
    step = ctrl.solve(state, 80.0, y_ref)
    assert isinstance(step.status, StepStatus) and step.status.kind == "optimal" and step.ok == step.status.ok


@pytest.mark.parametrize("kwargs", [{"param": "V", "q_I": 2.5e4},
                                    {"param": ["c", "V"], "criterion": "D", "q_I": 5e6, "r": "spectral"}])
def test_after_a_fast_path_step_the_parameters_hold_the_values_it_was_solved_with(model, kwargs):
    ctrl = dmc.DoeMpc(model, horizon=15, backend="daqp", convexify="fold", **kwargs)
    state, y_ref = _state_and_reference(ctrl)
    step = ctrl.solve(state, 80.0, y_ref)
    assert step.ok
    values = {name: param.value for name, param in ctrl.problem.param_dict.items()}
    np.testing.assert_array_equal(values["u_prev"], [80.0])
    np.testing.assert_array_equal(values["y_free"], ctrl.qp.F_R @ state)
    np.testing.assert_array_equal(values["g"], ctrl.qp.linear_term(state, ctrl.reference_deviation(y_ref),
                                                                   np.zeros(ctrl.n_vars)))
    if ctrl.hessian_varies:
        np.testing.assert_array_equal(values["hessian_factor"], np.linalg.cholesky(ctrl.hessian).T)
    fast = ctrl.fast_qp
    assert fast is not None
    solved, public = ctrl.dense_qp(), fast.dense_qp(fast.param_vector())  # the last solve's QP, the Parameters'
    for name in ("H", "f", "A", "lower", "upper"):  # equal to round-off where the step map gave DAQP its data
        np.testing.assert_allclose(getattr(public, name), getattr(solved, name), rtol=1e-13, atol=0)


@pytest.mark.parametrize("n_concave", [0, 3, 9, 12])
def test_the_spectral_hessian_is_the_eigendecomposition_with_each_concave_direction_compensated(n_concave):
    """r = "spectral": ``H = sum_i margin_i v_i v_i' + floor I`` with ``margin_i = lam_i`` for a convex direction and
    ``(R_AUTO_FACTOR - 1) |lam_i|`` for a concave one, from a full eigendecomposition (the reference); the
    function computes at most the eigenvectors of the smaller side, none where every direction is concave."""
    rng = np.random.default_rng(n_concave)
    vectors, _ = np.linalg.qr(rng.standard_normal((12, 12)))
    lam = np.sort(np.concatenate([-rng.uniform(0.5, 50.0, n_concave), rng.uniform(0.5, 50.0, 12 - n_concave)]))
    folded = (vectors * lam) @ vectors.T
    floor = 1e-3
    margin = np.where(lam < 0, (R_AUTO_FACTOR - 1.0) * -lam, lam) + floor
    expected = (vectors * margin) @ vectors.T
    got = penalised_hessian(folded, np.eye(12), 0.0, floor, "fold", np.linalg.eigvalsh(folded))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * abs(lam).max())
    assert np.linalg.eigvalsh(got)[0] >= floor * (1 - 1e-9)


def test_the_information_rows_are_weighted_once_per_step(model, monkeypatch):
    calls = []
    weighted = PredictionRows.weighted
    monkeypatch.setattr(PredictionRows, "weighted", lambda self, w: calls.append(1) or weighted(self, w))
    ctrl = dmc.DoeMpc(model, param=["c", "V"], criterion="D", q_I=5e6, r="spectral", horizon=15, convexify="fold")
    assert len(calls) == 1  # at construction
    state, y_ref = _state_and_reference(ctrl)
    ctrl.solve(state, 80.0, y_ref)
    assert len(calls) == 2


def test_the_fast_path_qp_is_refused_on_the_cvxpy_backend(model):
    ctrl = dmc.DoeMpc(model, param="V", q_I=1e3, horizon=5, backend="cvxpy", convexify="fold")
    assert ctrl.fast_qp is None
    with pytest.raises(dmc.ControllerError, match="backend='daqp'"):
        ctrl.dense_qp()


def test_a_step_hessian_is_factored_checked_and_its_eigenvalues_are_of_the_current_step(model):
    """Where ``H`` varies (D fold), each step's Cholesky factor is the problem's Parameter and the eigenvalues read
    afterwards are those of the last step's ``H`` (computed on demand, never the construction's); an ``H`` that is
    not positive definite is refused with the typed error."""
    ctrl = dmc.DoeMpc(model, horizon=15, sigma=1000.0, criterion="D", q_I=5e6, r="spectral", convexify="fold")
    first = ctrl.hessian_eigenvalues.copy()
    dmc.run_closed_loop(model, ctrl, n_steps=20)
    np.testing.assert_array_equal(ctrl.hessian_eigenvalues, np.linalg.eigvalsh(ctrl.hessian))
    assert not np.array_equal(ctrl.hessian_eigenvalues, first)  # the information moved W, hence H
    factor = ctrl.problem.param_dict["hessian_factor"].value
    np.testing.assert_allclose(factor.T @ factor, ctrl.hessian, rtol=1e-12, atol=1e-12 * abs(ctrl.hessian).max())
    ctrl._hessian = -np.eye(ctrl.n_vars)  # what a wrong r would give
    with pytest.raises(dmc.HessianNotPositiveDefiniteError):
        ctrl._step_hessian_factor()
