"""The offline optimum (majorise-minimise over the whole experiment) against independent references: the exact
sensitivity model, a dense condensed QP solved by another solver, the closed-form maximiser of a one-signed
sensitivity, and the limits."""

from __future__ import annotations

from dataclasses import replace

import cvxpy as cp
import numpy as np
import pytest

import doe_mpc_cvx as dmc
from doe_mpc_cvx.analysis.ceiling import information_ceiling
from doe_mpc_cvx.analysis.offline import (
    MajoriserQp,
    OfflineProblem,
    default_starts,
    interpolate_front,
    majorise_minimise,
    offline_front,
    offline_optimum,
    pareto_envelope,
    triangle_wave,
)
from doe_mpc_cvx.errors import ControllerError
from doe_mpc_cvx.maths.responses import impulse_responses
from doe_mpc_cvx.maths.sensitivity import discretise

# its module fixtures are built once: the whole file runs on one xdist worker (make test: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("offline")

MODEL = dmc.CathodeModel()
N = 200
#: A pressure ceiling the designs below would exceed, so the output limits are active constraints.
TIGHT = replace(dmc.CATHODE_LIMITS, y_max=118_000.0)


@pytest.fixture(scope="module")
def v_design() -> dmc.analysis.offline.OfflineDesign:
    starts = {"benchmark": dmc.polarization_curve(MODEL)[:N], "triangle": triangle_wave(N, MODEL.u0, TIGHT, 2, 0.1)}
    return offline_optimum(MODEL, "V", 1.0, 1e3, 0.1, n_steps=N, limits=TIGHT, starts=starts,
                           disturbance=dmc.InputStep(t=10.0, amplitude=-50.0), max_iter=25)


def test_objective_never_increases(v_design):
    history = np.array(v_design.objective)
    assert history.size >= 3
    assert np.all(np.diff(history) <= 1e-9 * np.abs(history[1:]))
    assert history[-1] < history[0]  # the iteration did something


def test_predicted_information_is_the_exact_one(v_design):
    exact = dmc.fisher_information(MODEL, v_design.u, "V", sigma=1000.0, relative=True)
    assert v_design.predicted_fim[0, 0] == pytest.approx(exact, rel=1e-8)
    assert v_design.fisher == pytest.approx(dmc.fisher_information(MODEL, v_design.u, "V"), rel=1e-12)


def test_every_limit_holds_exactly(v_design):
    d = dmc.InputStep(t=10.0, amplitude=-50.0).values(N, 0.1)
    u, u_cmd = v_design.u, v_design.u_cmd
    assert np.allclose(u, u_cmd + d, atol=0, rtol=0)
    assert u.min() >= TIGHT.u_min - 1e-9 and u.max() <= TIGHT.u_max + 1e-9
    assert np.abs(np.diff(np.concatenate([[MODEL.u0], u_cmd]))).max() <= TIGHT.du_dt_max * 0.1 + 1e-9
    y = dmc.output_response(MODEL, u, 0.1)
    assert y.max() <= TIGHT.y_max + 1e-9 and y.min() >= TIGHT.y_min - 1e-9
    assert y.max() > TIGHT.y_max - 1.0  # the pressure limit is active: the test checks a binding constraint


def test_pure_tracking_reproduces_the_benchmark():
    n = 300
    bench = dmc.polarization_curve(MODEL)[:n]
    design = offline_optimum(MODEL, "V", 1.0, 0.0, 1e-9, n_steps=n, starts={"triangle": triangle_wave(n, 50.0,
                             MODEL.default_limits(), 1, 0.1)})
    gain = design.fisher / dmc.fisher_information(MODEL, bench, "V") - 1.0
    assert design.tracking_rmse_scaled < 1e-4  # kPa
    assert abs(gain) < 1e-4
    assert np.abs(design.u - bench).max() < 1e-2


def _dense_mm(start: np.ndarray, q_R: float, q_I: float, r: float, n: int, iterations: int) -> np.ndarray:
    """The same majorise-minimise iteration in the condensed form: Toeplitz matrices of the impulse responses,
    a dense QP in the inputs only, solved by DAQP (active set) instead of Clarabel (interior point)."""
    resp = impulse_responses(discretise(MODEL, "V"), n)
    lag = np.arange(n)[:, None] - np.arange(n)[None, :]
    toeplitz = lambda h: np.where(lag >= 0, h[np.maximum(lag, 0)], 0.0)  # noqa: E731
    h_y, g = toeplitz(resp.h_y[:, 0, 0]), toeplitz(resp.h_psi[:, 0, 0, 0])
    ref = dmc.benchmark_reference(MODEL, 0.1)[:n]
    scale = MODEL.parameter("V") / 1000.0
    lim = MODEL.default_limits()
    u = cp.Variable(n)
    tangent = cp.Parameter(n)
    u_dev = u - MODEL.u0
    moves = cp.hstack([u[0] - MODEL.u0, u[1:] - u[:-1]])
    y = resp.y0[0] + h_y @ u_dev
    psi_scaled = scale * (resp.psi0[0, 0] + g @ u_dev)
    objective = q_R * cp.sum_squares((y - ref) / 1000.0) + r * cp.sum_squares(moves) + tangent @ psi_scaled
    problem = cp.Problem(cp.Minimize(objective), [u >= lim.u_min, u <= lim.u_max, cp.abs(moves) <= 1.0,
                                                  y >= lim.y_min, y <= lim.y_max])
    current = start
    for _ in range(iterations):
        tangent.value = -2.0 * q_I * scale * (resp.psi0[0, 0] + g @ (current - MODEL.u0))
        problem.solve(solver=cp.DAQP)
        current = u.value
    return current


def test_same_fixed_point_as_a_dense_formulation():
    n, q_R, q_I, r = 80, 1.0, 300.0, 1.0
    start = triangle_wave(n, MODEL.u0, MODEL.default_limits(), 1, 0.1)
    problem = OfflineProblem.build(MODEL, "V", n_steps=n)
    u_sparse, _, history, _ = majorise_minimise(MajoriserQp(problem), start, q_R, q_I, r, tol=1e-12, max_iter=15)
    u_dense = _dense_mm(start, q_R, q_I, r, n, len(history))
    assert np.abs(u_sparse[:, 0] - u_dense).max() < 1e-3  # A; the sparse QP's limits are tightened by 1e-7
    tracking, moves, info = problem.evaluate(problem.project(u_dense))
    j_dense = q_R * tracking + r * moves - q_I * info  # J of (O1), exact
    assert history[-1] == pytest.approx(j_dense, rel=1e-6)  # the margin moves J by about 2e-7


def test_one_signed_sensitivity_finds_the_closed_form_maximiser():
    """For c more current means more sensitivity at every sample, so the ramp to u_max maximises every term of
    the information at once: that is the global maximiser, and the ceiling is attained."""
    n = 150
    lim = MODEL.default_limits()
    design = offline_optimum(MODEL, "c", 0.0, 1.0, 0.0, n_steps=n,
                             starts={"benchmark": dmc.polarization_curve(MODEL)[:n]})
    ramp = np.minimum(MODEL.u0 + np.arange(1, n + 1) * 1.0, lim.u_max)
    assert np.abs(design.u - ramp).max() < 1e-3
    ceiling = information_ceiling(MODEL, "c", n, lim, n_random_starts=0).ceiling
    assert design.fisher == pytest.approx(ceiling, rel=1e-6)


def _two_by_two() -> dmc.GreyBoxModel:
    """A user's linear model: two inputs, two outputs, parameters named gain and tau, its own limits."""

    def matrices(th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        gain, tau = th
        return (np.array([[-1.0 / tau, 0.0], [0.3, -2.0 / tau]]), np.array([[gain, 0.0], [0.5, gain]]),
                np.eye(2))

    limits = dmc.Limits(u_min=(0.0, 0.0), u_max=(2.0, 3.0), du_dt_max=(1.0, 2.0), y_min=(-50.0, -0.8),
                        y_max=(50.0, 50.0))
    info = dmc.ModelInfo(input_names=("q1", "q2"), output_names=("h1", "h2"), output_scale=(1.0, 1.0),
                         limits=limits, sample_time_s=0.1)
    return dmc.GreyBoxModel.linear(matrices, {"gain": 2.0, "tau": 1.5}, n_inputs=2, u0=(1.0, 1.0), info=info)


def test_user_model_with_two_inputs_and_outputs():
    model = _two_by_two()
    n = 80
    reference = np.tile([1.0, -1.0], (n, 1))
    starts = default_starts(model, n, model.default_limits(), reversals=(1,))
    design = offline_optimum(model, ["gain", "tau"], 1.0, 1e-2, 0.1, reference=reference, starts=starts)
    exact = dmc.fisher_information(model, design.u, ["gain", "tau"], sigma=1.0, relative=True)
    np.testing.assert_allclose(design.predicted_fim, exact, rtol=1e-7)
    problem = OfflineProblem.build(model, ["gain", "tau"], reference=reference)
    assert max(problem.violation(design.u_cmd).values()) <= 1e-9
    assert design.y[:, 1].min() < -0.8 + 1e-3  # the second output cannot reach its reference: its limit binds
    assert np.all(np.diff(design.objective) <= 1e-9 * np.abs(np.array(design.objective[1:])))


def test_front_and_envelope():
    n = 120
    front = offline_front(MODEL, "V", 1.0, [0.0, 300.0], [1.0], n_steps=n, max_iter=10,
                          starts={"triangle": triangle_wave(n, MODEL.u0, MODEL.default_limits(), 1, 0.1)})
    assert list(front.columns[:6]) == ["param", "q_I", "r", "tracking_rmse_kpa", "fisher", "fisher_benchmark"]
    assert front.fisher_gain_pct.iloc[1] > front.fisher_gain_pct.iloc[0]
    assert front.tracking_rmse_kpa.iloc[1] > front.tracking_rmse_kpa.iloc[0]
    envelope = pareto_envelope([1.0, 2.0, 1.5, 3.0, 2.5], [10.0, 30.0, 5.0, 40.0, 45.0])
    assert envelope.tracking_rmse_kpa.tolist() == [1.0, 2.0, 2.5]
    assert interpolate_front(envelope, [1.5, 2.25, 4.0])[:2].tolist() == [20.0, 37.5]
    assert np.isnan(interpolate_front(envelope, 4.0)[0])


def test_refuses_impossible_limits():
    with pytest.raises(ControllerError, match="limits"):
        offline_optimum(MODEL, "V", 1.0, 1.0, 0.0, n_steps=50,
                        limits=replace(dmc.CATHODE_LIMITS, y_max=102_000.0))


# --- the epsilon-constraint form (O3) -------------------------------------------------------------------------------

EPS_N = 200


@pytest.fixture(scope="module")
def eps_qp() -> MajoriserQp:
    return MajoriserQp(OfflineProblem.build(MODEL, "V", n_steps=EPS_N), epsilon=True)


def _eps_starts(n: int = EPS_N) -> dict[str, np.ndarray]:
    return {"benchmark": dmc.polarization_curve(MODEL)[:n],
            "triangle": triangle_wave(n, MODEL.u0, MODEL.default_limits(), 2, 0.1)}


@pytest.fixture(scope="module")
def eps_design(eps_qp) -> dmc.analysis.offline.OfflineDesign:
    return offline_optimum(MODEL, "V", max_rmse=0.3, starts=_eps_starts(), qp=eps_qp)


def test_epsilon_budget_holds_and_binds(eps_design):
    assert eps_design.max_rmse == 0.3 and eps_design.converged
    assert eps_design.tracking_rmse_scaled <= 0.3 * (1 + 1e-9)
    assert eps_design.tracking_rmse_scaled >= 0.3 * (1 - 1e-6)  # active: more information needs more error
    bench = dmc.fisher_information(MODEL, dmc.polarization_curve(MODEL)[:EPS_N], "V")
    assert eps_design.fisher > 1.2 * bench
    problem = OfflineProblem.build(MODEL, "V", n_steps=EPS_N)
    assert max(problem.violation(eps_design.u_cmd).values()) == 0.0


def test_epsilon_information_never_decreases(eps_design):
    info = -np.array(eps_design.objective)  # r = 0, q_I = 1: J = -info
    assert info.size >= 3
    assert np.all(np.diff(info) >= -1e-9 * info[1:])
    assert info[-1] > info[0]


def test_epsilon_and_weighted_forms_share_their_fixed_point(eps_qp):
    """A fixed point of (O1) at tracking T is one of (O3) at N p eps^2 = T with the same q_I and r (module
    docstring): the epsilon iteration started there stays, to the budget's margin."""
    q_I, r = 300.0, 0.1
    weighted = offline_optimum(MODEL, "V", 1.0, q_I, r, n_steps=EPS_N, starts=_eps_starts(), tol=1e-12,
                               max_iter=200)
    eps = weighted.tracking_rmse_scaled
    constrained = offline_optimum(MODEL, "V", q_I=q_I, r=r, max_rmse=eps, qp=eps_qp,
                                  starts={"weighted": weighted.u_cmd}, tol=1e-12)
    assert constrained.fisher == pytest.approx(weighted.fisher, rel=1e-6)
    assert constrained.tracking_rmse_scaled == pytest.approx(eps, rel=1e-6)
    assert np.abs(constrained.u - weighted.u).max() < 1e-2  # A


def test_unreachable_budget_names_the_reachable_range():
    n = 60
    reference = dmc.benchmark_reference(MODEL, 0.1)[:n] + 3000.0  # 3 kPa above: the first samples cannot follow
    qp = MajoriserQp(OfflineProblem.build(MODEL, "V", n_steps=n, reference=reference), epsilon=True)
    smallest = qp.smallest_rmse()
    assert smallest > 0.1
    with pytest.raises(ControllerError, match=f"at least {smallest:.6g}"):
        offline_optimum(MODEL, "V", max_rmse=0.5 * smallest, qp=qp, starts=_eps_starts(n))
    design = offline_optimum(MODEL, "V", max_rmse=1.2 * smallest, qp=qp, starts=_eps_starts(n))
    assert smallest < design.tracking_rmse_scaled <= 1.2 * smallest * (1 + 1e-9)


def test_converged_flag_and_refusals(eps_qp):
    capped = offline_optimum(MODEL, "V", max_rmse=0.3, starts=_eps_starts(), qp=eps_qp, max_iter=1)
    assert not capped.converged and capped.iterations == 1
    with pytest.raises(ControllerError, match="q_R has no role"):
        offline_optimum(MODEL, "V", 1.0, max_rmse=0.3, qp=eps_qp)
    with pytest.raises(ControllerError, match="q_R"):
        offline_optimum(MODEL, "V", n_steps=EPS_N)
    with pytest.raises(ControllerError, match="epsilon=False"):
        offline_optimum(MODEL, "V", 1.0, 1.0, 0.0, qp=eps_qp)
    with pytest.raises(ControllerError, match="max_rmse"):
        offline_optimum(MODEL, "V", max_rmse=0.0, qp=eps_qp)
    with pytest.raises(ControllerError, match=r"n_steps, reference: the experiment is the one qp was built for"):
        offline_optimum(MODEL, "V", max_rmse=0.3, qp=eps_qp, n_steps=50, reference=np.zeros(50))  # not ignored


def test_move_penalty_homotopy_ends_at_a_fixed_point_of_the_problem():
    """r_homotopy only chooses the basin: its result is a fixed point of (O3) with the problem's own r = 0. On 120
    samples (the property does not depend on the length; on EPS_N = 200 the r = 0.03 stage takes 150 QPs)."""
    n = 120
    eps_qp = MajoriserQp(OfflineProblem.build(MODEL, "V", n_steps=n), epsilon=True)
    start = {"triangle": _eps_starts(n)["triangle"]}
    design = offline_optimum(MODEL, "V", max_rmse=0.3, starts=start, qp=eps_qp, r_homotopy=(0.03,))
    assert design.converged and design.tracking_rmse_scaled <= 0.3 * (1 + 1e-9)
    again = offline_optimum(MODEL, "V", max_rmse=0.3, starts={"it": design.u_cmd}, qp=eps_qp)
    assert again.fisher == pytest.approx(design.fisher, rel=1e-6) and again.iterations <= 3
    assert design.iterations > len(design.objective)  # the QPs of the r = 0.03 stage are counted
    with pytest.raises(ControllerError, match="r_homotopy"):
        offline_optimum(MODEL, "V", max_rmse=0.3, qp=eps_qp, r_homotopy=(-1.0,))


def test_epsilon_front():
    n = 80
    front = offline_front(MODEL, "V", max_rmse=[0.2, 0.4], n_steps=n, starts=_eps_starts(n))
    assert front.max_rmse.tolist() == [0.2, 0.4] and front.converged.all()
    assert np.all(front.tracking_rmse_kpa <= front.max_rmse * (1 + 1e-9))
    assert front.fisher_gain_pct.iloc[1] > front.fisher_gain_pct.iloc[0] > 0
    assert front.start.iloc[1] in ("previous", "benchmark", "triangle")


# --- the D-criterion (O4) -------------------------------------------------------------------------------------------

D_N = 100  # 10 s: the benchmark's first ramp already informs both parameters (log det finite)


@pytest.fixture(scope="module")
def joint() -> tuple[MajoriserQp, dict[str, np.ndarray], dmc.analysis.offline.OfflineDesign,
                     dmc.analysis.offline.OfflineDesign]:
    qp = MajoriserQp(OfflineProblem.build(MODEL, ["c", "V"], n_steps=D_N), epsilon=True)
    starts = _eps_starts(D_N)
    trace = offline_optimum(MODEL, ["c", "V"], max_rmse=0.5, qp=qp, starts=starts)
    d_opt = offline_optimum(MODEL, ["c", "V"], max_rmse=0.5, criterion="D", qp=qp,
                            starts={**starts, "trace": trace.u_cmd})
    return qp, {**starts, "trace": trace.u_cmd}, trace, d_opt


def test_d_optimal_beats_the_trace_design_and_its_starts(joint):
    qp, starts, trace, d_opt = joint
    problem = qp.problem
    assert d_opt.criterion == "D" and d_opt.converged
    assert d_opt.tracking_rmse_scaled <= 0.5 * (1 + 1e-9)
    assert d_opt.logdet > trace.logdet + 0.1  # W = I is all c: its log det is far from the best
    for name, u in starts.items():
        if problem.rmse(u) <= 0.5:
            assert d_opt.logdet >= np.linalg.slogdet(problem.information_matrix(u))[1], name
    np.testing.assert_allclose(d_opt.relative_fim, d_opt.predicted_fim, rtol=1e-7)
    outer = np.array(d_opt.objective)  # J_D = -log det of the accepted outer iterates
    assert np.all(np.diff(outer) < 0) and -outer[-1] == pytest.approx(d_opt.logdet, rel=1e-12)


def test_d_optimal_is_stationary(joint):
    """(O4): at the D-optimum u*, u* is optimal for the trace criterion weighted by W* = M(u*)^-1, so one more
    tangent step with W* finds no first-order gain: max over the admissible set of 2 sum z*' W* (z - z*) = 0."""
    qp, _, _, d_opt = joint
    problem = qp.problem
    u_star = np.asarray(d_opt.u_cmd).reshape(-1, 1)
    _, z_star = problem.respond(u_star)
    w_star = np.linalg.inv(problem.information_matrix(u_star))
    tangent = -2.0 * np.einsum("ij,kjo->kio", w_star, z_star)
    u_next, _ = qp.solve(0.0, 0.0, tangent, max_rmse=0.5)
    _, z_next = problem.respond(problem.project(u_next))
    gain = 2.0 * np.einsum("kio,ij,kjo->", z_star, w_star, z_next - z_star)
    assert gain < 1e-4 * 2  # relative to tr(W* M*) = P = 2
    assert gain > -1e-8


def test_weighted_d_optimal(joint):
    """The D-criterion in the weighted form (O1): J_D = q_R tracking - q_I log det M decreases over the outer
    iterations, and the design beats the benchmark's log det."""
    qp, starts, _, _ = joint
    bench = np.linalg.slogdet(qp.problem.information_matrix(starts["benchmark"]))[1]
    design = offline_optimum(MODEL, ["c", "V"], 1.0, 30.0, 0.0, criterion="D", n_steps=D_N,
                             starts={"benchmark": starts["benchmark"]})
    outer = np.array(design.objective)
    assert np.all(np.diff(outer) < 0)
    tracking = D_N * design.tracking_rmse_scaled**2
    assert outer[-1] == pytest.approx(tracking - 30.0 * design.logdet, rel=1e-9)
    assert design.logdet > bench + 0.1


def test_d_criterion_refusals(joint):
    qp, starts, _, _ = joint
    with pytest.raises(ControllerError, match="invariant"):
        offline_optimum(MODEL, ["c", "V"], max_rmse=0.5, criterion="D", weights=[1.0, 2.0], qp=qp, starts=starts)
    with pytest.raises(ControllerError, match="criterion"):
        offline_optimum(MODEL, ["c", "V"], max_rmse=0.5, criterion="A", qp=qp, starts=starts)
