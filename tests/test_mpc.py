import cvxpy as cp
import daqp
import numpy as np
import pytest
from conftest import augmented_trajectory, independent_predictions, random_input

import doe_mpc_cvx as dmc


def solve_independently(model, param, u_hist, u_cmd_prev, y_ref, q_R, q_I, r, horizon, limits, sigma=1000.0, rho=1e4):
    """The QP (22) assembled by hand from brute-force predictions and solved by DAQP (dual active set) directly."""
    y_free, psi_free, phi_y, phi_psi = independent_predictions(model, param, u_hist, horizon)
    w = q_I / (sigma / 1000.0) ** 2
    ref = y_ref / 1000.0
    H = q_R * phi_y.T @ phi_y - w * phi_psi.T @ phi_psi + r * np.eye(horizon)
    g = 2 * (q_R * phi_y.T @ (y_free - ref) - w * phi_psi.T @ psi_free)
    n = horizon
    slack_hessian = 2 * rho * dmc.mpc.SLACK_CURVATURE * np.eye(n)  # the small quadratic slack cost
    H_full = np.block([[2 * H, np.zeros((n, n))], [np.zeros((n, n)), slack_hessian]])
    f = np.concatenate([g, rho * np.ones(n)])
    zero, tri = np.zeros((n, n)), np.tril(np.ones((n, n)))
    du_max = limits.du_dt_max * 0.1
    # simple bounds on [dU, s] first, then amplitude and the two soft pressure limits
    A = np.block([[tri, zero], [phi_y, np.eye(n)], [phi_y, -np.eye(n)]])
    upper = np.concatenate([du_max * np.ones(n), 1e30 * np.ones(n), (limits.u_max - u_cmd_prev) * np.ones(n),
                            1e30 * np.ones(n), limits.y_max / 1000 - y_free])
    lower = np.concatenate([-du_max * np.ones(n), np.zeros(n), (limits.u_min - u_cmd_prev) * np.ones(n),
                            limits.y_min / 1000 - y_free, -1e30 * np.ones(n)])
    x, _, exitflag, _ = daqp.solve(H_full, f, A, upper, lower, np.zeros(5 * n, dtype=np.int32),
                                   primal_tol=1e-10)
    assert exitflag == 1, exitflag
    return x[:n]


CASES = [  # param, q_I, q_R, u level of the history, reference offset (Pa)
    ("V", 3e4, 1.0, 200.0, 0.0),
    ("V", 1e3, 1.0, 345.0, 20000.0),  # current limit and pressure limit near
    ("c", 0.1, 1.0, 60.0, -15000.0),
    ("c", 0.05, 1.0, 5.0, -30000.0),  # near the lower current and pressure limits
    ("V", 0.0, 1.0, 150.0, 8000.0),
]


@pytest.mark.parametrize("param,q_I,q_R,level,ref_offset", CASES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_first_move_equals_an_independent_qp_solved_by_another_solver(model, param, q_I, q_R, level, ref_offset, seed):
    rng = np.random.default_rng(seed)
    horizon = 20
    limits = dmc.Limits()
    ctrl = dmc.DoeMpc(model, param=param, q_R=q_R, q_I=q_I, horizon=horizon, limits=limits, backend="cvxpy")
    ramp = np.linspace(50.0, level, 60)
    u_hist = np.clip(np.concatenate([ramp, level + np.cumsum(rng.uniform(-1, 1, 20))]), 0.0, 350.0)
    disc = ctrl.disc
    states, _ = augmented_trajectory(disc, ctrl.augmented, np.append(u_hist, u_hist[-1]))
    state = states[len(u_hist)]
    y_ref = disc.y0[0] + (level - 50.0) * 150.0 + ref_offset + rng.normal(0, 3000.0, horizon)
    step = ctrl.solve(state, u_hist[-1], y_ref)
    assert step.ok, step.status
    expected = solve_independently(model, param, u_hist, u_hist[-1], y_ref, q_R, q_I, ctrl.r, horizon, limits)
    np.testing.assert_allclose(step.du_plan[0], expected[0], atol=1e-6)
    np.testing.assert_allclose(step.du_plan, expected, atol=1e-5)


def test_constraints_are_active_in_the_equality_cases(model):
    """Guard: the cases above really exercise the rate and amplitude limits."""
    ctrl = dmc.DoeMpc(model, param="V", q_I=3e4, horizon=20)
    states, _ = augmented_trajectory(ctrl.disc, ctrl.augmented, np.full(10, 200.0))
    step = ctrl.solve(states[-1], 200.0, np.full(20, ctrl.disc.y0[0] + 22500.0))
    assert np.isclose(np.abs(step.du_plan).max(), 1.0)
    ctrl = dmc.DoeMpc(model, param="c", q_I=0.1, horizon=20)
    states, _ = augmented_trajectory(ctrl.disc, ctrl.augmented, np.full(10, 349.5))
    step = ctrl.solve(states[-1], 349.5, np.full(20, 170000.0))
    assert 349.5 + np.cumsum(step.du_plan).max() == pytest.approx(350.0, abs=1e-6)


def test_resolving_after_parameter_changes_equals_a_freshly_built_problem(model):
    rng = np.random.default_rng(5)
    reused = dmc.DoeMpc(model, param="V", q_I=1e4, horizon=25, backend="cvxpy")
    for _ in range(5):
        u_hist = random_input(rng, 50)
        states, _ = augmented_trajectory(reused.disc, reused.augmented, np.append(u_hist, u_hist[-1]))
        y_ref = reused.disc.y0[0] + rng.uniform(0, 40000, 25)
        fresh = dmc.DoeMpc(model, param="V", q_I=1e4, horizon=25, backend="cvxpy")
        a = reused.solve(states[-1], u_hist[-1], y_ref)
        b = fresh.solve(states[-1], u_hist[-1], y_ref)
        np.testing.assert_allclose(a.du_plan, b.du_plan, atol=1e-7)


def test_problem_is_dpp_and_compiled_once(model):
    ctrl = dmc.DoeMpc(model, param="V", q_I=1e4, horizon=10)
    assert ctrl.problem.is_dpp()
    params = {p.name() for p in ctrl.problem.parameters()}
    assert {"g", "u_prev", "y_free", "y_lo", "y_hi", "u_min", "u_max", "du_max"} <= params


@pytest.mark.parametrize("param,q_I", [("V", 1e4), ("c", 0.5), ("c", 3.0)])
def test_r_min_is_the_negated_smallest_eigenvalue_of_the_folded_hessian(model, param, q_I):
    ctrl = dmc.DoeMpc(model, param=param, q_I=q_I, horizon=30)
    u_hist = np.full(5, model.u0)
    _, _, phi_y, phi_psi = independent_predictions(model, param, u_hist, 30)
    folded = phi_y.T @ phi_y - q_I * phi_psi.T @ phi_psi
    assert ctrl.r_min == pytest.approx(max(0.0, -np.linalg.eigvalsh(folded)[0]), rel=1e-6, abs=1e-9)
    assert ctrl.r > ctrl.r_min
    assert np.linalg.eigvalsh(ctrl.hessian)[0] > 0


def test_r_at_or_below_r_min_is_refused_with_r_min_in_the_message(model):
    r_min = dmc.DoeMpc(model, param="V", q_I=1e4, horizon=20).r_min
    assert r_min > 0
    with pytest.raises(dmc.HessianNotPositiveDefiniteError, match=f"r_min = {r_min:.6g}"):
        dmc.DoeMpc(model, param="V", q_I=1e4, horizon=20, r=0.999 * r_min)
    with pytest.raises(dmc.HessianNotPositiveDefiniteError):
        dmc.DoeMpc(model, param="V", q_I=1e4, horizon=20, r=r_min)
    ok = dmc.DoeMpc(model, param="V", q_I=1e4, horizon=20, r=1.5 * r_min)
    assert ok.r == pytest.approx(1.5 * r_min)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"q_I": -1.0}, "q_I"),
        ({"horizon": 0}, "horizon"),
        ({"q_R": 0.0, "q_I": 0.0}, "no objective"),
        ({"solver": "NOPE"}, "not installed"),
        ({"r": "smallest"}, "auto"),
        ({"sigma": 0.0}, "sigma"),
    ],
)
def test_bad_controller_settings_are_refused(model, kwargs, match):
    with pytest.raises(dmc.ControllerError, match=match):
        dmc.DoeMpc(model, **kwargs)


def test_limits_are_validated():
    with pytest.raises(dmc.ControllerError, match="u_min"):
        dmc.Limits(u_min=10.0, u_max=5.0)


def test_other_solvers_are_selectable(model):
    ctrl = dmc.DoeMpc(model, param="V", q_I=1e3, horizon=15, solver="OSQP", backend="cvxpy")
    states, _ = augmented_trajectory(ctrl.disc, ctrl.augmented, np.full(3, 50.0))
    step = ctrl.solve(states[-1], 50.0, np.full(15, ctrl.disc.y0[0]))
    assert step.ok and step.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


def test_the_fast_path_is_the_default_and_another_solver_needs_the_cvxpy_backend(model):
    ctrl = dmc.DoeMpc(model, param="V", q_I=1e3, horizon=15)
    assert ctrl.backend == "daqp" and ctrl._fast is not None
    reference = dmc.DoeMpc(model, param="V", q_I=1e3, horizon=15, backend="cvxpy")
    states, _ = augmented_trajectory(ctrl.disc, ctrl.augmented, np.linspace(50.0, 80.0, 20))
    y_ref = np.full(15, ctrl.disc.y0[0] + 3000.0)
    np.testing.assert_allclose(ctrl.solve(states[-1], 80.0, y_ref).du_plan,
                               reference.solve(states[-1], 80.0, y_ref).du_plan, atol=1e-6)
    with pytest.raises(dmc.ControllerError, match="pass backend='cvxpy' as well"):
        dmc.DoeMpc(model, param="V", horizon=5, solver="OSQP")
