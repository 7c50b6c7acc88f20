"""Several parameters in the MPC: linearised D-, A-, E-criteria, the QP against an independent solve, MIMO and
nonlinear models by successive linearisation."""

import daqp
import numpy as np
import pytest
from conftest import independent_predictions

import doe_mpc_cvx as dmc

# its module fixtures are built once: the whole file runs on one xdist worker (make test: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("criteria")


def test_criterion_weights_are_the_scaled_gradients_of_the_criteria():
    rng = np.random.default_rng(0)
    root = rng.normal(size=(3, 3))
    fim = root @ root.T + 0.5 * np.eye(3)
    step = rng.normal(size=(3, 3))
    step = step @ step.T
    lam = np.linalg.eigvalsh(fim)
    criteria = {  # criterion value, and the relative improvement the weight must give to first order
        "D": (lambda m: np.linalg.slogdet(m)[1], 1.0),
        "A": (lambda m: -np.trace(np.linalg.inv(m)), np.trace(np.linalg.inv(fim))),
        "E": (lambda m: np.linalg.eigvalsh(m)[0], lam[0]),
    }
    h = 1e-6
    for name, (value, scale) in criteria.items():
        derivative = (value(fim + h * step) - value(fim - h * step)) / (2 * h) / scale
        assert np.trace(dmc.criterion_weight(name, fim) @ step) == pytest.approx(derivative, rel=1e-6), name
    np.testing.assert_allclose(dmc.criterion_weight("trace", fim, np.array([1.0, 2.0, 0.0])), np.diag([1, 2, 0]))


def test_joint_trace_design_with_one_weight_is_the_single_parameter_design(model):
    single = dmc.DoeMpc(model, param="V", q_I=2e4, horizon=20, convexify="fold")
    joint = dmc.DoeMpc(model, param=["c", "V"], q_I=2e4, horizon=20, weights=[0.0, 1.0], convexify="fold")
    assert joint.r == pytest.approx(single.r, rel=1e-9)
    a = dmc.run_closed_loop(model, single, n_steps=120)
    b = dmc.run_closed_loop(model, joint, n_steps=120)
    np.testing.assert_allclose(b.u, a.u, atol=1e-6)
    assert b.fim[1, 1] == pytest.approx(a.fisher, rel=1e-6)


def two_parameter_state(disc, u_hist):
    """Augmented state of eq. (18) after ``u_hist`` by stepping eqs. (7a)-(7d) for both parameters."""
    x, xi = np.zeros(1), np.zeros((2, 1))
    x_prev, xi_prev = x, xi
    for uk in u_hist - disc.u0[0]:
        x_prev, xi_prev = x, xi
        xi = disc.Ad_th @ x + xi @ disc.Ad.T + disc.Bd_th @ np.atleast_1d(uk)
        x = disc.Ad @ x + disc.Bd @ np.atleast_1d(uk)
    psi_dev = disc.C_th @ x + xi @ disc.C.T
    return dmc.AugmentedModel.from_discrete(disc).state(x - x_prev, xi - xi_prev, disc.C @ x, psi_dev)


@pytest.mark.parametrize("criterion", ["D", "A", "E"])
def test_d_a_e_first_move_equals_an_independent_qp_with_the_weight_at_past_plus_predicted_information(model,
                                                                                                       criterion):
    rng = np.random.default_rng(4)
    horizon, q_I, limits = 15, 3e3, dmc.CATHODE_LIMITS
    ctrl = dmc.DoeMpc(model, param=["c", "V"], q_I=q_I, horizon=horizon, criterion=criterion, convexify="fold")
    assert ctrl.problem.is_dpp() and "hessian_factor" in {p.name() for p in ctrl.problem.parameters()}
    u_hist = np.clip(np.concatenate([np.linspace(50, 180, 60), 180 + np.cumsum(rng.uniform(-1, 1, 30))]), 0, 350)
    state = two_parameter_state(ctrl.disc, u_hist)
    information = np.array([[4e4, 150.0], [150.0, 3.0]])
    plan = rng.uniform(-1, 1, horizon)
    y_ref = ctrl.disc.y0[0] + 20000.0 + rng.normal(0, 2000.0, horizon)
    step = ctrl.solve(state, u_hist[-1], y_ref, information=information, plan=plan)
    assert step.ok
    # independent: brute-force predictions, the criterion's weight at prior + past + predicted, folded by hand
    preds = [independent_predictions(model, p, u_hist, horizon) for p in ("c", "V")]
    y_free, phi_y = preds[0][0], preds[0][2]
    z_free = np.stack([p[1] for p in preds], axis=1)  # (N, P): relative sensitivities, sigma = 1 kPa
    phi_z = np.stack([p[3] for p in preds], axis=1)  # (N, P, N)
    z_plan = z_free + phi_z @ plan
    weight = dmc.criterion_weight(criterion, np.eye(2) + information + z_plan.T @ z_plan)
    info_hessian = np.einsum("kiu,ij,kjv->uv", phi_z, weight, phi_z)
    folded = phi_y.T @ phi_y - q_I * info_hessian
    r_min = max(0.0, -np.linalg.eigvalsh(folded)[0])
    assert step.r_min == pytest.approx(r_min, rel=1e-6)
    H = folded + step.r * np.eye(horizon)
    g = 2 * (phi_y.T @ (y_free - y_ref / 1000.0) - q_I * np.einsum("kiu,ij,kj->u", phi_z, weight, z_free))
    expected = daqp_solve(H, g, phi_y, y_free, u_hist[-1], limits, horizon)
    np.testing.assert_allclose(step.du_plan, expected, atol=1e-5)


def daqp_solve(H, g, phi_y, y_free, u_prev, limits, n, rho=1e4):
    """``min dU' H dU + g' dU + rho 1's`` with the rate, amplitude and soft output limits, by DAQP directly."""
    H_full = np.block([[2 * H, np.zeros((n, n))], [np.zeros((n, n)), np.zeros((n, n))]])
    f = np.concatenate([g, rho * np.ones(n)])
    zero, tri, big = np.zeros((n, n)), np.tril(np.ones((n, n))), 1e30 * np.ones(n)
    A = np.block([[tri, zero], [phi_y, np.eye(n)], [phi_y, -np.eye(n)]])
    du = limits.du_dt_max * 0.1 * np.ones(n)
    upper = np.concatenate([du, big, (limits.u_max - u_prev) * np.ones(n), big, limits.y_max / 1000 - y_free])
    lower = np.concatenate([-du, 0 * big, (limits.u_min - u_prev) * np.ones(n), limits.y_min / 1000 - y_free, -big])
    x, _, exitflag, _ = daqp.solve(H_full, f, A, upper, lower, np.zeros(5 * n, dtype=np.int32), primal_tol=1e-10)
    assert exitflag == 1, exitflag
    return x[:n]


def test_bad_criterion_settings_are_refused(model):
    with pytest.raises(dmc.ControllerError, match="criterion"):
        dmc.DoeMpc(model, criterion="G", convexify="fold")
    with pytest.raises(dmc.ControllerError, match="prior"):
        dmc.DoeMpc(model, criterion="D", prior=0.0, convexify="fold")
    with pytest.raises(dmc.ControllerError, match="weights"):
        dmc.DoeMpc(model, weights=[1.0], convexify="fold")


@pytest.fixture(scope="module")
def tank():
    return dmc.quadruple_tank()


def test_successive_linearisation_predicts_the_nonlinear_plant(tank):
    ctrl = dmc.DoeMpc(tank, q_I=1.0, horizon=20, dt=1.0, criterion="D", convexify="fold")
    assert ctrl.nonlinear and ctrl.problem.is_dpp() and "Phi_R" in {p.name() for p in ctrl.problem.parameters()}
    u = dmc.random_steps(80, [2.0, 2.0], [4.5, 4.5], 10.0, 30.0, [0.1, 0.1], [3.0, 3.0], seed=3, dt=1.0)
    _, psi, _ = tank.simulate(u, 1.0)
    # sensitivities of the state at samples 79 and 80 by the complex-step integrator
    x, xi_state = tank.operating_point().x0, tank.steady_state_sensitivity()
    states = []
    for uk in u:
        x, xi_state = tank.rk4_step(x, uk, 1.0, xi_state)
        states.append((x, xi_state))
    (x_prev, xi_prev), (x_now, xi_now) = states[-2], states[-1]
    ctrl.linearise(x_now, u[-1], xi_now, psi[-1])
    state = ctrl.augmented.state(x_now - x_prev, xi_now - xi_prev, np.zeros(2), np.zeros((6, 2)))
    du = np.zeros(40)
    du[0::2], du[1::2] = 0.05, -0.05  # both pumps ramp, 1 V over the horizon
    pred = ctrl.predictions
    y_pred = (pred.F @ state + pred.Phi @ du + pred.offset).reshape(20, 7, 2)
    u_future = u[-1] + np.cumsum(du.reshape(20, 2), axis=0)
    y_true, psi_true, _ = tank.simulate(np.concatenate([u, u_future]), 1.0)
    change = y_true[80:] - y_true[79]
    np.testing.assert_allclose(y_pred[:, 0] + y_true[79], y_true[80:], atol=0.02 * np.abs(change).max())
    psi_change = psi_true[80:] - psi_true[79]
    np.testing.assert_allclose(y_pred[:, 1:], psi_true[80:], atol=0.05 * np.abs(psi_change).max())


def test_nonlinear_closed_loop_keeps_the_limits_and_reports_the_plant_information(tank):
    ctrl = dmc.DoeMpc(tank, q_I=30.0, horizon=15, dt=1.0, criterion="D", convexify="fold")
    reference = np.tile(tank.operating_point().y0, (60, 1))
    res = dmc.run_closed_loop(tank, ctrl, reference=reference)
    lim = tank.default_limits()
    u_min, u_max, rate = lim.inputs(2)
    y_min, y_max = lim.outputs(2)
    assert res.solver_failures == 0
    assert np.all(res.u >= u_min - 1e-9) and np.all(res.u <= u_max + 1e-9)
    assert np.abs(np.diff(np.vstack([tank.u0, res.u]), axis=0)).max() <= rate.max() * 1.0 + 1e-6
    assert np.all(res.y >= y_min) and np.all(res.y <= y_max)
    np.testing.assert_allclose(res.fim, dmc.fisher_information(tank, res.u, list(tank.param_names), dt=1.0),
                               rtol=1e-9)
    assert np.ptp(res.u, axis=0).min() > 0.2  # the design moves both pumps


def test_random_linear_mimo_model_runs_with_every_criterion():
    rng = np.random.default_rng(1)
    a1, b1 = rng.normal(size=(2, 2)), rng.normal(size=(2, 2))

    def matrices(th):
        return -np.diag([0.5, 0.8]) * th[0] + 0.1 * a1, np.eye(2) + th[1] * b1, np.eye(2)

    model = dmc.GreyBoxModel.linear(matrices, {"k": 1.0, "b": 0.3}, n_inputs=2)
    reference = np.zeros((40, 2))
    reference[10:] = [0.5, -0.3]
    for criterion in dmc.CRITERIA:
        ctrl = dmc.DoeMpc(model, q_I=0.5, horizon=10, dt=0.5, criterion=criterion, convexify="fold")
        res = dmc.run_closed_loop(model, ctrl, reference=reference)
        assert res.solver_failures == 0 and res.u.shape == (40, 2) and res.y.shape == (40, 2), criterion
        assert np.all(np.linalg.eigvalsh(res.fim) > 0), criterion
