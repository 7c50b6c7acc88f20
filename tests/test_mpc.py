from functools import partial

import daqp
import numpy as np
import pytest
from conftest import augmented_trajectory, independent_predictions, random_input

import doe_mpc_cvx as dmc
from doe_mpc_cvx.control import fastqp
from doe_mpc_cvx.control.fastqp import CYCLE_TOL


def solve_independently(model, param, u_hist, u_cmd_prev, y_ref, q_R, q_I, r, horizon, limits, sigma=1000.0, rho=1e4,
                        tangent_at=None):
    """The QP (22) assembled by hand from brute-force predictions and solved by DAQP (dual active set) directly.

    With ``tangent_at`` (increments), the information term is replaced by its tangent there: ``H`` keeps the tracking
    term, ``r`` and the floor ``1e-6 lambda_max(tracking)``, and ``g`` the information's gradient at that plan."""
    y_free, psi_free, phi_y, phi_psi = independent_predictions(model, param, u_hist, horizon)
    w = q_I / (sigma / 1000.0) ** 2
    ref = y_ref / 1000.0
    tracking = q_R * phi_y.T @ phi_y
    if tangent_at is None:
        H = tracking - w * phi_psi.T @ phi_psi + r * np.eye(horizon)
        psi_at = psi_free
    else:
        H = tracking + (r + 1e-6 * np.linalg.eigvalsh(tracking)[-1]) * np.eye(horizon)
        psi_at = psi_free + phi_psi @ tangent_at
    g = 2 * (q_R * phi_y.T @ (y_free - ref) - w * phi_psi.T @ psi_at)
    n = horizon
    slack_hessian = 2 * rho * dmc.control.qp.SLACK_CURVATURE * np.eye(n)  # the small quadratic slack cost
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
    limits = dmc.CATHODE_LIMITS
    ctrl = dmc.DoeMpc(model, param=param, q_R=q_R, q_I=q_I, horizon=horizon, limits=limits, backend="cvxpy",
                      convexify="fold")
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
    ctrl = dmc.DoeMpc(model, param="V", q_I=3e4, horizon=20, convexify="fold")
    states, _ = augmented_trajectory(ctrl.disc, ctrl.augmented, np.full(10, 200.0))
    step = ctrl.solve(states[-1], 200.0, np.full(20, ctrl.disc.y0[0] + 22500.0))
    assert np.isclose(np.abs(step.du_plan).max(), 1.0)
    ctrl = dmc.DoeMpc(model, param="c", q_I=0.1, horizon=20, convexify="fold")
    states, _ = augmented_trajectory(ctrl.disc, ctrl.augmented, np.full(10, 349.5))
    step = ctrl.solve(states[-1], 349.5, np.full(20, 170000.0))
    assert 349.5 + np.cumsum(step.du_plan).max() == pytest.approx(350.0, abs=1e-6)


def test_resolving_after_parameter_changes_equals_a_freshly_built_problem(model):
    rng = np.random.default_rng(5)
    reused = dmc.DoeMpc(model, param="V", q_I=1e4, horizon=25, backend="cvxpy", convexify="fold")
    for _ in range(5):
        u_hist = random_input(rng, 50)
        states, _ = augmented_trajectory(reused.disc, reused.augmented, np.append(u_hist, u_hist[-1]))
        y_ref = reused.disc.y0[0] + rng.uniform(0, 40000, 25)
        fresh = dmc.DoeMpc(model, param="V", q_I=1e4, horizon=25, backend="cvxpy", convexify="fold")
        a = reused.solve(states[-1], u_hist[-1], y_ref)
        b = fresh.solve(states[-1], u_hist[-1], y_ref)
        np.testing.assert_allclose(a.du_plan, b.du_plan, atol=1e-7)


def test_problem_is_dpp_and_compiled_once(model):
    ctrl = dmc.DoeMpc(model, param="V", q_I=1e4, horizon=10, convexify="fold")
    assert ctrl.problem.is_dpp()
    params = {p.name() for p in ctrl.problem.parameters()}
    assert {"g", "u_prev", "y_free", "y_lo", "y_hi", "u_min", "u_max", "du_max"} <= params


@pytest.mark.parametrize("param,q_I", [("V", 1e4), ("c", 0.5), ("c", 3.0)])
def test_r_min_is_the_negated_smallest_eigenvalue_of_the_folded_hessian(model, param, q_I):
    ctrl = dmc.DoeMpc(model, param=param, q_I=q_I, horizon=30, convexify="fold")
    u_hist = np.full(5, model.u0)
    _, _, phi_y, phi_psi = independent_predictions(model, param, u_hist, 30)
    folded = phi_y.T @ phi_y - q_I * phi_psi.T @ phi_psi
    assert ctrl.r_min == pytest.approx(max(0.0, -np.linalg.eigvalsh(folded)[0]), rel=1e-6, abs=1e-9)
    assert ctrl.r > ctrl.r_min
    assert np.linalg.eigvalsh(ctrl.hessian)[0] > 0


def test_r_at_or_below_r_min_is_refused_with_r_min_in_the_message(model):
    r_min = dmc.DoeMpc(model, param="V", q_I=1e4, horizon=20, convexify="fold").r_min
    assert r_min > 0
    with pytest.raises(dmc.HessianNotPositiveDefiniteError, match=f"r_min = {r_min:.6g}"):
        dmc.DoeMpc(model, param="V", q_I=1e4, horizon=20, r=0.999 * r_min, convexify="fold")
    with pytest.raises(dmc.HessianNotPositiveDefiniteError):
        dmc.DoeMpc(model, param="V", q_I=1e4, horizon=20, r=r_min, convexify="fold")
    ok = dmc.DoeMpc(model, param="V", q_I=1e4, horizon=20, r=1.5 * r_min, convexify="fold")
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
        dmc.DoeMpc(model, **kwargs, convexify="fold")


def test_limits_are_validated():
    with pytest.raises(dmc.ControllerError, match="u_min"):
        dmc.Limits(u_min=10.0, u_max=5.0, du_dt_max=1.0)


def test_other_solvers_are_selectable(model):
    ctrl = dmc.DoeMpc(model, param="V", q_I=1e3, horizon=15, solver="OSQP", backend="cvxpy", convexify="fold")
    states, _ = augmented_trajectory(ctrl.disc, ctrl.augmented, np.full(3, 50.0))
    step = ctrl.solve(states[-1], 50.0, np.full(15, ctrl.disc.y0[0]))
    assert step.ok and step.status.kind in ("optimal", "optimal_inaccurate")


TANGENT_CASES = [  # param, q_I, r, u level of the history, reference offset (Pa)
    ("V", 3e4, 0.0, 200.0, 0.0),
    ("V", 500.0, 0.3, 345.0, 20000.0),  # current limit and pressure limit near
    ("c", 0.1, 0.0, 60.0, -15000.0),
    ("c", 0.05, 10.0, 5.0, -30000.0),  # near the lower current and pressure limits
]


@pytest.mark.parametrize("param,q_I,r,level,ref_offset", TANGENT_CASES)
@pytest.mark.parametrize("backend", ["cvxpy", "daqp"])
def test_tangent_step_equals_an_independent_qp_linearised_at_the_given_plan(model, param, q_I, r, level, ref_offset,
                                                                           backend):
    """convexify='tangent': the QP of one step is the hand-made one with the information term's tangent at the plan,
    for r far below the paper's r_min (r = 0 included), on both backends."""
    rng = np.random.default_rng(11)
    horizon = 20
    limits = dmc.CATHODE_LIMITS
    ctrl = dmc.DoeMpc(model, param=param, q_I=q_I, r=r, horizon=horizon, limits=limits, convexify="tangent",
                      backend=backend)
    assert ctrl.r == r
    u_hist = np.clip(np.concatenate([np.linspace(50.0, level, 60), level + np.cumsum(rng.uniform(-1, 1, 20))]),
                     0.0, 350.0)
    states, _ = augmented_trajectory(ctrl.disc, ctrl.augmented, np.append(u_hist, u_hist[-1]))
    y_ref = ctrl.disc.y0[0] + (level - 50.0) * 150.0 + ref_offset + rng.normal(0, 3000.0, horizon)
    plan = rng.uniform(-1.0, 1.0, horizon)
    step = ctrl.solve(states[len(u_hist)], u_hist[-1], y_ref, plan=plan)
    assert step.ok, step.status
    expected = solve_independently(model, param, u_hist, u_hist[-1], y_ref, 1.0, q_I, r, horizon, limits,
                                   tangent_at=plan)
    np.testing.assert_allclose(step.du_plan, expected, atol=1e-5)


def test_tangent_hessian_is_the_tracking_term_and_constant(model):
    ctrl = dmc.DoeMpc(model, param="V", q_I=2.5e4, r=0.0, convexify="tangent", horizon=30)
    tracking = ctrl.qp.Phi_R.T @ ctrl.qp.Phi_R
    floor = 1e-6 * np.linalg.eigvalsh(tracking)[-1]
    np.testing.assert_allclose(ctrl.hessian, tracking + floor * np.eye(30), rtol=1e-12)
    assert not ctrl.hessian_varies and ctrl.hessian_eigenvalues[0] > 0 and ctrl.r_min > 1000.0


def test_tangent_iterations_never_increase_the_true_step_objective(model):
    """Majorise-minimise: each re-linearisation solves a majoriser of the true (concave-information) step objective
    that touches it at the previous plan, so the true objective of the successive plans is non-increasing."""
    ctrl = dmc.DoeMpc(model, param="V", q_I=2e3, r=0.1, horizon=30, convexify="tangent")
    states, _ = augmented_trajectory(ctrl.disc, ctrl.augmented, np.append(np.linspace(50, 150, 101), 150.0))
    state, y_ref = states[-1], np.full(30, ctrl.disc.y0[0] + 15000.0)
    ref = ctrl.reference_deviation(y_ref)
    plan, values = np.zeros(30), []
    for _ in range(8):
        step = ctrl.solve(state, 150.0, y_ref, plan=plan)
        assert step.ok and step.slack_max < 1e-12
        values.append(ctrl.qp.objective(step.du_plan, state, ref))
        plan = step.du_plan
    assert np.all(np.diff(values) <= 1e-9 * abs(values[0]))
    assert values[-1] < values[0]  # the iterations do move
    several = dmc.DoeMpc(model, param="V", q_I=2e3, r=0.1, horizon=30, convexify="tangent", iterations=8)
    np.testing.assert_allclose(several.solve(state, 150.0, y_ref).du_plan, plan, atol=1e-9)


def test_tangent_design_gets_more_volume_information_at_less_tracking_error_than_the_fold(model):
    """The principal point of the tangent method: on the paper's V design it is not tied to r > r_min, and beats the
    paper's fold (q_I 2.5e4, r auto) in information and tracking at once, within the limits."""
    from faults import assert_within_limits

    bench = dmc.fisher_information(model, dmc.polarization_curve(model), "V")
    fold = dmc.run_closed_loop(model, dmc.DoeMpc(model, param="V", q_I=2.5e4, backend="daqp", convexify="fold"))
    tangent = dmc.run_closed_loop(model, dmc.DoeMpc(model, param="V", q_I=500.0, r=0.3, backend="daqp",
                                                    convexify="tangent"))
    assert tangent.solver_failures == 0
    assert_within_limits(tangent, 50.0)
    assert tangent.fisher > fold.fisher > 2.3 * bench
    assert tangent.tracking_rmse_kpa < 0.5 * fold.tracking_rmse_kpa


@pytest.mark.parametrize("backend", ["cvxpy", "daqp"])
def test_reversal_starts_keep_the_best_admissible_local_solution(model, backend):
    """Multi-start tangent: the step keeps, among the tangent solutions from the shifted plan and from the
    rate-limit plans that reverse once, the one of lowest true objective: never worse than the single start, and
    equal to the best of the starts solved one by one."""
    kwargs = {"param": "V", "q_I": 200.0, "r": 0.3, "horizon": 30, "convexify": "tangent", "backend": backend}
    multi = dmc.DoeMpc(model, reversal_starts=3, **kwargs)
    single = dmc.DoeMpc(model, **kwargs)
    states, _ = augmented_trajectory(single.disc, single.augmented, np.append(np.linspace(50, 150, 101), 150.0))
    state, y_ref = states[-1], np.full(30, single.disc.y0[0] + 12000.0)
    ref = single.reference_deviation(y_ref)
    shifted = np.linspace(1.0, -1.0, 30)
    chosen = multi.solve(state, 150.0, y_ref, plan=shifted)
    k = np.arange(30)
    starts = [shifted] + [sign * np.where(k < switch, 1.0, -1.0) for switch in (0, 10, 20) for sign in (1.0, -1.0)]
    values = [single.qp.objective(single.solve(state, 150.0, y_ref, plan=p).du_plan, state, ref) for p in starts]
    assert chosen.ok
    assert single.qp.objective(chosen.du_plan, state, ref) == pytest.approx(min(values), rel=1e-7)
    assert min(values) < values[0]  # a reversal start wins here: the option does something


def test_a_pulse_start_begins_an_excitation_where_the_tangent_is_flat(model):
    """At rest on the reference the sensitivity to V is zero, so is the tangent at the shifted (zero) plan: the
    single start stays at rest. The pulse starts (up at the rate limit for their rise, down again, and the mirror)
    are solved as well and the best true objective kept, equal to the best of the starts solved one by one, and a
    pulse wins: the step moves."""
    kwargs = {"param": "V", "q_I": 60.0, "r": 0.4, "horizon": 40, "convexify": "tangent"}
    multi = dmc.DoeMpc(model, pulse_starts=[0.5, 1.0], **kwargs)
    single = dmc.DoeMpc(model, **kwargs)
    states, _ = augmented_trajectory(single.disc, single.augmented, np.full(200, 150.0))
    state = states[-1]
    y_ref = np.full(40, float(np.ravel(dmc.output_response(model, np.full(400, 150.0), 0.1))[-1]))
    ref = single.reference_deviation(y_ref)
    rate, k = single.limits.du_dt_max * single.dt, np.arange(40)
    pulses = [sign * rate * np.where(k < rise, 1.0, np.where(k < 2 * rise, -1.0, 0.0))
              for rise in (5, 10) for sign in (1.0, -1.0)]
    values = [single.qp.objective(single.solve(state, 150.0, y_ref, plan=p).du_plan, state, ref)
              for p in [np.zeros(40), *pulses]]
    chosen = multi.solve(state, 150.0, y_ref)
    assert chosen.ok
    assert single.qp.objective(chosen.du_plan, state, ref) == pytest.approx(min(values), rel=1e-7)
    assert abs(values[0]) < 1e-9 * abs(min(values)) and min(values) < 0  # at rest alone; a pulse gains
    assert np.max(np.abs(chosen.du_plan)) > 0.5 * rate


def test_at_q_i_zero_the_extra_starts_are_one_qp(model):
    """Without the information term the tangent is zero at every start: one QP a step, the same commands."""
    kwargs = {"param": "V", "q_I": 0.0, "r": 0.4, "horizon": 30, "convexify": "tangent"}
    multi = dmc.DoeMpc(model, reversal_starts=2, pulse_starts=[1.0], **kwargs)
    runs = [dmc.run_closed_loop(model, c, disturbance=dmc.InputStep(), n_steps=200)
            for c in (multi, dmc.DoeMpc(model, **kwargs))]
    np.testing.assert_array_equal(runs[0].u_cmd, runs[1].u_cmd)
    assert len(multi.prepare()._starts_of(True)) == 1


@pytest.mark.parametrize("kwargs,match", [
    ({"reversal_starts": 2}, "reversal_starts needs convexify='tangent'"),
    ({"pulse_starts": [1.0]}, "pulse_starts needs convexify='tangent'"),
    ({"convexify": "tangent", "pulse_starts": [-1.0]}, "must be positive rise times"),
    ({"convexify": "tangent", "pulse_starts": "long"}, "must be positive rise times"),
    ({"convexify": "tangent", "pulse_starts": [3.0]}, "30 samples of 0.1; a pulse must rise for 1 to 25 samples"),
    ({"convexify": "tangent", "pulse_starts": [1.0], "limits": dmc.Limits(50.0, 350.0, np.inf)},
     "run at the rate limit: give every input a finite du_dt_max"),
    ({"convexify": "tangent", "reversal_starts": 51}, "from 0 to the horizon"),
    ({"convexify": "tangent", "r": "spectral"}, "plain move penalty"),
    ({"convexify": "tangent", "r": -1.0}, "plain move penalty"),
    ({"convexify": "fold", "iterations": 3}, "needs convexify='tangent'"),
    ({"convexify": "tangent", "iterations": 0}, "from 1 to 50"),
    ({"convexify": "concave"}, "use 'fold'"),
    ({"slack_penalty": -1e4}, "slack_penalty = -10000.0 must be a positive finite number"),
    ({"r": float("inf")}, "must be a finite number above r_min"),
    ({"q_I": 1e308}, r"numerically meaningless.*ratio of inf"),
    ({"q_I": 1.0, "sigma": 1e-300}, "overflows double precision: lower q_I"),
    ({"q_I": 0.06, "y_scale": 1e-160}, "overflows double precision"),  # the tracking term itself is not finite
    ({"q_I": 1e15}, r"numerically meaningless.*ratio of 9.88e\+15 > 1e\+14.*lower q_I \(now 1e\+15\)"),
    ({"r": 1e30}, r"numerically meaningless.*lower q_I \(now 0\) or r \(now 1e\+30\)"),
    ({"time_limit_s": "0.1"}, r"time_limit_s = '0.1' must be a positive number of seconds"),
    ({"time_limit_s": True}, r"time_limit_s = True must be a positive number of seconds"),
    # the tangent's information term (linear, curvature q_I |Phi_I|^2 = 9.9e14 here) beyond what the solvers resolve
    ({"convexify": "tangent", "q_I": 1e16, "r": 0.3}, r"lower q_I \(now 1e\+16\): under convexify='tangent' the "
                                                      r"information term enters the QP's linear term"),
    # a Hessian far below the slacks' curvature: more q_R or r, not less q_I
    ({"q_R": 1e-20, "q_I": 0.0}, r"numerically meaningless.*Hessian 3.07e-24 to 2.15e-19.*raise q_R or r .*lower "
                                 r"slack_penalty"),
])
def test_controller_arguments_are_refused_with_what_to_change(model, kwargs, match):
    with pytest.raises(dmc.ControllerError, match=match):
        dmc.DoeMpc(model, param="V", **{"convexify": "fold", **kwargs})
def test_the_fast_path_is_the_default_and_another_solver_needs_the_cvxpy_backend(model):
    ctrl = dmc.DoeMpc(model, param="V", q_I=1e3, horizon=15, convexify="fold")
    assert ctrl.backend == "daqp" and ctrl.fast_qp is not None
    reference = dmc.DoeMpc(model, param="V", q_I=1e3, horizon=15, backend="cvxpy", convexify="fold")
    states, _ = augmented_trajectory(ctrl.disc, ctrl.augmented, np.linspace(50.0, 80.0, 20))
    y_ref = np.full(15, ctrl.disc.y0[0] + 3000.0)
    np.testing.assert_allclose(ctrl.solve(states[-1], 80.0, y_ref).du_plan,
                               reference.solve(states[-1], 80.0, y_ref).du_plan, atol=1e-6)
    with pytest.raises(dmc.ControllerError, match="pass backend='cvxpy' as well"):
        dmc.DoeMpc(model, param="V", horizon=5, solver="OSQP", convexify="fold")


@pytest.mark.parametrize("cycle_tol", [10, CYCLE_TOL])
def test_a_fast_path_step_whose_daqp_working_set_cycles_is_re_solved_by_cvxpy(model, monkeypatch, cycle_tol):
    """The first step of the q_I = 0 V controller (every rate limit active from rest) stalls DAQP at that degenerate
    vertex on the QP with the soft output limits. With DAQP's default patience (10 iterations without progress) it
    reports cycling: the step is re-solved by the cvxpy backend instead of failing, and counted; with the fast
    path's (CYCLE_TOL) DAQP converges there, at least as well as Clarabel. Without the limits (they cannot bind
    there: the step's usual QP) DAQP does not stall, and its plan is at least as good as Clarabel's."""
    monkeypatch.setattr(fastqp, "CYCLE_TOL", cycle_tol)
    fast = dmc.DoeMpc(model, param="V", q_I=0.0, convexify="fold")
    reference = dmc.DoeMpc(model, param="V", q_I=0.0, backend="cvxpy", convexify="fold")
    y_ref = dmc.benchmark_reference(model, 0.1)[:50]
    state = np.zeros(fast.augmented.A.shape[0])
    screened, b = fast.solve(state, 50.0, y_ref), reference.solve(state, 50.0, y_ref)
    objective = partial(fast._qp.objective, state=state, y_ref_dev=fast.reference_deviation(y_ref))
    assert screened.ok and fast.fast_path_retries == 0 and fast.fast_qp is fast._starts_of(True)[0].fast
    assert objective(screened.du_plan) <= objective(b.du_plan) * (1 + 1e-9)
    monkeypatch.setattr(fast, "_outputs_free", lambda u_prev: False)
    fast._starts_of(False)[0].restart()
    a = fast.solve(state, 50.0, y_ref)
    assert a.ok and a.status.ok
    if cycle_tol == 10:  # Clarabel's plan
        assert fast.fast_path_retries == 1
        np.testing.assert_allclose(a.du_plan, b.du_plan, atol=1e-6)
    else:  # DAQP's, at the vertex itself (Clarabel stops 2e-5 inside it)
        assert fast.fast_path_retries == 0
        assert objective(a.du_plan) <= objective(b.du_plan) * (1 + 1e-9)
