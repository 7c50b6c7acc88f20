"""Numerical edge cases (extreme weights, parameters, horizons), the ill-conditioned Hessian warning, and
property-based tests (hypothesis) of limits, Fisher information and the Hessian check over random valid models."""

import warnings

import numpy as np
import pytest
from faults import assert_within_limits
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import doe_mpc_cvx as dmc
from doe_mpc_cvx.control.controller import HESSIAN_COND_WARN

NOMINAL_C = dmc.CathodeModel().c
#: name -> (model keywords, controller keywords): each must solve every step within the limits, finitely.
EDGE_CASES = {
    "q_I = 1e9": ({}, {"q_I": 1e9}),
    "r = (1 + 1e-9) r_min": ({}, {"q_I": 2.5e4, "r": dmc.RMinFactor(1 + 1e-9)}),
    "q_R = 0": ({}, {"q_R": 0.0, "q_I": 2.5e4}),
    "V = 1e-5 m^3": ({"V": 1e-5}, {"q_I": 2.5e4}),
    "V = 10 m^3": ({"V": 10.0}, {"q_I": 2.5e4}),
    "c x 1e-3": ({"c": NOMINAL_C * 1e-3}, {"q_I": 2.5e4}),
    "c x 1e3": ({"c": NOMINAL_C * 1e3}, {"q_I": 2.5e4}),
    "horizon 1": ({}, {"q_I": 2.5e4, "horizon": 1}),
    "c, q_I = 1e6": ({}, {"param": "c", "q_I": 1e6}),
}


@pytest.mark.parametrize("backend", ["daqp", "cvxpy"])
@pytest.mark.parametrize("case", list(EDGE_CASES))
def test_edge_cases_solve_within_the_limits(case, backend):
    """Every step solves (Clarabel reports optimal_inaccurate on ``c x 1e3``, whose relative sensitivities are
    1e-25 of the nominal: solved, with cvxpy's warning), no Hessian warning."""
    model_kw, ctrl_kw = EDGE_CASES[case]
    model = dmc.CathodeModel(**model_kw)
    with warnings.catch_warnings():
        warnings.simplefilter("error", dmc.IllConditionedHessianWarning)
        warnings.filterwarnings("ignore", "Solution may be inaccurate")
        ctrl = dmc.DoeMpc(model, **({"param": "V", "horizon": 10, "backend": backend} | ctrl_kw), convexify="fold")
        res = dmc.run_closed_loop(model, ctrl, disturbance=dmc.InputStep(t=2.0), n_steps=40)
    assert res.solver_failures == 0
    assert_within_limits(res, model.u0)
    assert np.isfinite(res.fisher) and res.fisher >= 0 and np.all(np.isfinite(res.y))
    assert ctrl.hessian_condition < HESSIAN_COND_WARN


def test_q_r_zero_from_the_steady_state_has_nothing_to_gain_and_holds_the_input(model):
    """Only information, no tracking: V's sensitivity is 0 at the steady state, so ``g = 0`` and the convex QP's
    optimum is ``dU = 0`` (the concave information term is outweighed by ``r > r_min`` in every direction)."""
    res = dmc.run_closed_loop(model, dmc.DoeMpc(model, param="V", q_R=0.0, q_I=2.5e4, horizon=10, backend="daqp",
                                                convexify="fold"),
                              n_steps=20)
    np.testing.assert_allclose(res.u_cmd, model.u0, atol=1e-9)


def test_an_ill_conditioned_hessian_is_warned_about_with_its_condition_number(model):
    r_min = dmc.DoeMpc(model, param="V", q_I=2.5e4, horizon=30, backend="daqp", convexify="fold").r_min
    with pytest.warns(dmc.IllConditionedHessianWarning, match=r"condition number 9.\d+e\+11 exceeds 1e\+10.*raise r"):
        ctrl = dmc.DoeMpc(model, param="V", q_I=2.5e4, horizon=30, r=r_min * (1 + 1e-12), backend="daqp",
                          convexify="fold")
    assert ctrl.hessian_condition > HESSIAN_COND_WARN
    with pytest.raises(dmc.HessianNotPositiveDefiniteError, match="r must exceed r_min"):
        dmc.DoeMpc(model, param="V", q_I=2.5e4, horizon=30, r=r_min * (1 + 1e-16), backend="daqp", convexify="fold")


def test_refused_settings_say_what_to_change(model):
    with pytest.raises(dmc.ControllerError, match="horizon = 0 must be an integer >= 1"):
        dmc.DoeMpc(model, horizon=0, convexify="fold")
    with pytest.raises(dmc.ControllerError, match="set q_R > 0"):
        dmc.DoeMpc(model, q_R=0.0, q_I=0.0, convexify="fold")
    with pytest.raises(dmc.ModelError):
        dmc.CathodeModel(V=-1.0)


# --- property-based tests ----------------------------------------------------------------------------------------
models = st.builds(
    dmc.CathodeModel,
    c=st.floats(0.3, 3.0).map(lambda f: f * NOMINAL_C),
    V=st.floats(1e-3, 0.1),
    T=st.floats(300.0, 360.0),
    stoichiometry=st.floats(1.5, 3.0),
    n_cells=st.integers(10, 400),
    u0=st.floats(20.0, 200.0),
)
designs = st.fixed_dictionaries({
    "param": st.sampled_from(["c", "V"]),
    "q_R": st.floats(0.1, 10.0),
    "q_I_exp": st.floats(-2.0, 5.0),
    "r_factor": st.floats(1.001, 3.0),
    "horizon": st.integers(5, 15),
    "u_max_above": st.floats(10.0, 300.0),
    "du_dt_max": st.floats(1.0, 50.0),
})
PROPERTY = settings(max_examples=15, derandomize=True, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


def _controller(model: dmc.CathodeModel, design: dict) -> dmc.DoeMpc:
    limits = dmc.Limits(u_min=0.0, u_max=model.u0 + design["u_max_above"], du_dt_max=design["du_dt_max"])
    return dmc.DoeMpc(model, param=design["param"], q_R=design["q_R"], q_I=10.0 ** design["q_I_exp"],
                      r=dmc.RMinFactor(design["r_factor"]), horizon=design["horizon"], limits=limits,
                      backend="daqp", convexify="fold")


@PROPERTY
@given(model=models, design=designs, seed=st.integers(0, 2**16))
def test_input_limits_hold_in_closed_loop_and_fisher_information_is_reproducible(model, design, seed):
    rng = np.random.default_rng(seed)
    reference = model.operating_point().y0[0] + rng.uniform(-5e3, 2e4) * np.sign(rng.standard_normal(30))
    disturbance = dmc.InputStep(t=1.0, amplitude=float(rng.uniform(-50, 50)))
    res = dmc.run_closed_loop(model, _controller(model, design), disturbance=disturbance, reference=reference)
    assert res.solver_failures == 0
    assert_within_limits(res, model.u0)
    fisher = dmc.fisher_information(model, res.u, design["param"])
    assert fisher >= 0 and res.fisher >= 0
    again = dmc.run_closed_loop(model, _controller(model, design), disturbance=disturbance, reference=reference)
    assert again.fisher == res.fisher and np.array_equal(again.u, res.u)  # bit for bit
    assert dmc.fisher_information(model, res.u, design["param"]) == fisher


@PROPERTY
@given(model=models, design=designs)
def test_the_hessian_check_agrees_with_an_eigenvalue_computation_of_the_folded_qp(model, design):
    ctrl = _controller(model, design)
    qp = ctrl.qp
    folded = qp.q_R * qp.Phi_R.T @ qp.Phi_R - qp.w_I * qp.Phi_I.T @ qp.Phi_I
    lam = np.linalg.eigvalsh(folded)
    scale = max(1.0, float(np.abs(lam).max()))
    assert ctrl.r_min == pytest.approx(max(0.0, -lam[0]), abs=1e-9 * scale)
    np.testing.assert_allclose(qp.H, folded + ctrl.r * np.eye(ctrl.n_vars), rtol=0, atol=1e-12 * scale)
    assert np.linalg.eigvalsh(qp.H)[0] > 0 and ctrl.r > ctrl.r_min
