"""The fast backend (``FastQp`` on the compiled cvxpy problem) against the cvxpy backend at the same states.

Both backends solve the controller's one cvxpy problem: ``backend="cvxpy"`` by Clarabel at
:data:`doe_mpc_cvx.control.backends.CLARABEL_OPTIONS`, ``backend="daqp"`` through :class:`FastQp`. The paper
experiment is driven by the fast path and the states it meets are re-solved by a cvxpy-backend controller of the
same study.
A cvxpy solve costs 8-30 ms, so in ``make test`` each run re-solves every PAPER_STRIDE-th state (24 or 25), at
an offset of PAPER_STRIDE / 4 per run, so that together the four runs check every 16th sample index; ``make
stress`` re-solves every state of the four runs. (DAQP's working set changes at a third to two thirds of these
states: the plan alternates at the rate limit and shifts by a sample each step, so re-solving where it changes
would cost more than every 4th state.)
"""

from __future__ import annotations

import dataclasses

import cvxpy as cp
import numpy as np
import pytest
from conftest import HEATER_DT, augmented_trajectory, heater_reference

import doe_mpc_cvx as dmc
from doe_mpc_cvx.control import fastqp
from doe_mpc_cvx.control.backends import CLARABEL_OPTIONS, DaqpBackend
from doe_mpc_cvx.control.fastqp import FastQp

STRIDE = 32
PAPER_STRIDE = 64  # the paper runs: 24 or 25 states each, every 16th sample index of the four together
PAPER_RUNS = [("c", 0.06, None), ("c", 0.06, dmc.InputStep(70.0, -50.0)), ("V", 2.5e4, None),
              ("V", 2.5e4, dmc.InputStep(70.0, -50.0))]


class Checked:
    """A fast controller whose states are re-solved by a cvxpy-backend twin at samples ``offset + k stride``."""

    def __init__(self, fast: dmc.DoeMpc, reference: dmc.DoeMpc, offset: int, stride: int = STRIDE) -> None:
        self.fast = fast
        self.reference = reference
        self.offset = offset
        self.stride = stride
        self.gaps: list[float] = []
        self.calls = 0

    def __getattr__(self, name: str) -> object:
        return getattr(self.fast, name)

    def solve(self, state: np.ndarray, u_prev: np.ndarray, y_ref: np.ndarray, information: np.ndarray | None = None,
              plan: np.ndarray | None = None) -> dmc.MpcStep:
        step = self.fast.solve(state, u_prev, y_ref, information, plan)
        if self.calls % self.stride == self.offset:
            expected = self.reference.solve(state, u_prev, y_ref, information, plan)
            assert step.ok and expected.ok, (step.status, expected.status)
            m = self.fast.n_inputs
            self.gaps.append(float(np.max(np.abs(step.du_plan[:m] - expected.du_plan[:m]))))
        self.calls += 1
        return step

    def linearise(self, *args: np.ndarray) -> None:
        """Successive linearisation: both controllers at the same point."""
        self.fast.linearise(*args)
        self.reference.linearise(*args)


def check_paper_run(model: dmc.CathodeModel, run: int, stride: int) -> None:
    """Run ``run`` of PAPER_RUNS on the fast path, every ``stride``-th state re-solved by cvxpy (offset
    ``run stride / 4``): the same first moves to 1e-6 A."""
    param, q_I, disturbance = PAPER_RUNS[run]
    offset = run * stride // len(PAPER_RUNS)
    checked = Checked(dmc.DoeMpc(model, param=param, q_I=q_I, backend="daqp", convexify="fold"),
                      dmc.DoeMpc(model, param=param, q_I=q_I, backend="cvxpy", convexify="fold"), offset, stride)
    result = dmc.run_closed_loop(model, checked, disturbance=disturbance)
    assert result.n_steps == 1560 and result.solver_failures == 0
    assert len(checked.gaps) == len(range(offset, 1560, stride))
    assert max(checked.gaps) <= 1e-6


@pytest.mark.parametrize("run", range(len(PAPER_RUNS)))
def test_fast_moves_equal_cvxpy_over_the_paper_experiment(model, run):
    check_paper_run(model, run, PAPER_STRIDE)


#: At sample 1163 of the undisturbed c run Clarabel's first move is 1.68e-6 A from the fast path's, whose solution
#: there equals a cold DAQP solve to 6e-13 and meets the reduced QP's KKT conditions to 2e-12: the reference's error.
CLARABEL_OFF = pytest.mark.xfail(strict=True, reason="Clarabel is 1.68e-6 A off the optimum at sample 1163")


@pytest.mark.stress
@pytest.mark.parametrize("run", [pytest.param(0, marks=CLARABEL_OFF), 1, 2, 3])
def test_fast_moves_equal_cvxpy_at_every_state_of_the_paper_experiment(model, run):
    check_paper_run(model, run, 1)


def test_both_backends_give_the_same_experiment(model):
    """The other direction, end to end: each backend drives its own loop (V study, 150 samples: the benchmark ramps,
    holds and ramps again), same currents."""
    runs = [dmc.run_closed_loop(model, dmc.DoeMpc(model, param="V", q_I=1e4, backend=b, convexify="fold"), n_steps=150)
            for b in ("cvxpy", "daqp")]
    np.testing.assert_allclose(runs[1].u_cmd, runs[0].u_cmd, atol=1e-6)
    assert runs[1].fisher == pytest.approx(runs[0].fisher, rel=1e-8)


def twin_controllers(model, param, q_I, horizon, y_max):
    """Fast and cvxpy controllers of the same settings, under the cathode limits with the pressure limit ``y_max``."""
    limits = dataclasses.replace(dmc.CATHODE_LIMITS, y_max=y_max)
    return tuple(dmc.DoeMpc(model, param=param, q_I=q_I, horizon=horizon, limits=limits, backend=b, convexify="fold")
                 for b in ("daqp", "cvxpy"))


def random_state(fast, rng, level, ref_offset):
    """An augmented state after a random history near ``level``, its last input and a reference."""
    horizon = fast.horizon
    ramp = np.linspace(50.0, level, 60)
    u_hist = np.clip(np.concatenate([ramp, level + np.cumsum(rng.uniform(-1, 1, 20))]), 0.0, 350.0)
    states, _ = augmented_trajectory(fast.disc, fast.augmented, np.append(u_hist, u_hist[-1]))
    y_ref = fast.disc.y0[0] + (level - 50.0) * 150.0 + ref_offset + rng.normal(0, 3000.0, horizon)
    return states[len(u_hist)], u_hist[-1], y_ref


CASES = [  # param, q_I, u level of the history, reference offset (Pa), y_max (Pa): rate, amplitude, slack active
    ("V", 3e4, 200.0, 0.0, 160e3),
    ("V", 1e3, 345.0, 20000.0, 160e3),
    ("c", 0.1, 60.0, -15000.0, 160e3),
    ("c", 0.05, 5.0, -30000.0, 160e3),
    ("V", 0.0, 150.0, 8000.0, 160e3),
    ("c", 0.06, 300.0, 0.0, 140e3),  # the pressure starts above y_max: the soft limit needs slack
    ("V", 1e4, 300.0, 0.0, 140e3),
]


@pytest.mark.parametrize("horizon", [20, 50])
def test_fast_moves_equal_cvxpy_at_random_states_with_constraints_active(model, horizon):
    rng = np.random.default_rng(horizon)
    active = {"rate": 0, "amplitude": 0, "slack": 0}
    for param, q_I, level, ref_offset, y_max in CASES:
        fast, reference = twin_controllers(model, param, q_I, horizon, y_max)
        for _ in range(3):  # three states, one after the other on the same pair of controllers (warm-started)
            state, u_prev, y_ref = random_state(fast, rng, level, ref_offset)
            step, expected = fast.solve(state, u_prev, y_ref), reference.solve(state, u_prev, y_ref)
            assert step.ok and expected.ok, (step.status, expected.status)
            assert abs(step.du_plan[0] - expected.du_plan[0]) <= 1e-6
            np.testing.assert_allclose(step.du_plan, expected.du_plan, atol=1e-5)
            assert step.slack_max == pytest.approx(expected.slack_max, abs=1e-6)
            u_plan = u_prev + np.cumsum(step.du_plan)
            active["rate"] += bool(np.isclose(np.abs(step.du_plan).max(), 1.0, atol=1e-7))
            active["amplitude"] += bool(np.isclose(u_plan, 0.0, atol=1e-6).any()
                                        or np.isclose(u_plan, 350.0, atol=1e-6).any())
            active["slack"] += step.slack_max > 1e-3
    assert all(count > 0 for count in active.values()), active


@pytest.mark.parametrize("backend", ["cvxpy", "daqp"])
def test_an_infeasible_step_is_reported_not_raised(model, backend):
    ctrl = dmc.DoeMpc(model, param="V", q_I=1e3, horizon=20, backend=backend, convexify="fold")
    state = np.zeros(ctrl.augmented.A.shape[0])
    step = ctrl.solve(state, 1000.0, np.full(20, 110000.0))  # 1000 A cannot reach 350 A in 20 steps of 1 A
    assert not step.ok and step.status.kind == "infeasible" and np.isnan(step.u_cmd)


def test_a_reused_command_buffer_is_read_at_every_step(model):
    """A bench loop that keeps its command in one array (``u[:] = step.u_cmd``) gets the steps of fresh arrays:
    the fast path copies the step's values at every solve, also an array changed in place."""
    reused, fresh = (dmc.DoeMpc(model, param="V", q_I=1e3, horizon=20, backend="daqp", convexify="fold")
                     for _ in range(2))
    state, ref = np.zeros(reused.augmented.A.shape[0]), np.full(20, 120000.0)
    buffer = np.array([200.0])
    for u_prev in (200.0, 300.0, 350.0):
        buffer[:] = u_prev
        step, expected = reused.solve(state, buffer, ref), fresh.solve(state, np.array([u_prev]), ref)
        assert step.ok and expected.ok and step.u_cmd == expected.u_cmd


def test_fast_failures_are_reported_like_cvxpy_ones(model):
    """A previous command of 50 A against u_max = 40 A with a 1 A rate limit leaves no plan: both backends report
    the QP infeasible, with the same status (a session refuses to start there: test_session)."""
    limits = dataclasses.replace(dmc.CATHODE_LIMITS, u_max=40.0)
    ctrls = [dmc.DoeMpc(model, param="V", q_I=1e3, horizon=5, limits=limits, backend=b, convexify="fold")
             for b in ("cvxpy", "daqp")]
    states, _ = augmented_trajectory(ctrls[0].disc, ctrls[0].augmented, np.full(3, 50.0))
    steps = [ctrl.solve(states[-1], 50.0, np.full(5, ctrls[0].disc.y0[0])) for ctrl in ctrls]
    assert [step.ok for step in steps] == [False, False]
    assert steps[1].status == steps[0].status and steps[0].status.kind == "infeasible"
    assert all(np.all(np.isnan(step.du_plan)) for step in steps)


def test_infinite_data_gives_a_failed_solve(model):
    ctrl = dmc.DoeMpc(model, param="V", q_I=1e3, horizon=10, backend="daqp", convexify="fold")
    parameters = ctrl.problem.param_dict
    parameters["g"].value = np.full(10, np.inf)
    parameters["u_prev"].value, parameters["y_free"].value = np.array([50.0]), np.zeros(10)
    solution = ctrl.fast_qp.solve()
    assert not solution.ok and solution.status.startswith("invalid_data")


@pytest.mark.parametrize("kwargs", [{"param": "V", "q_I": 1e3},  # the step map's path, and the per-solve one
                                    {"param": ["c", "V"], "criterion": "D", "q_I": 5e6, "r": "spectral"}])
def test_a_parameter_left_without_a_value_is_an_error_not_a_failed_step(model, kwargs):
    """The package's own refusal inside a fast solve (here a limit Parameter emptied by hand) propagates as the
    ControllerError it is, as cvxpy's ParameterError does on the cvxpy backend, instead of ending the step as a
    solver failure with a fallback move (ControllerError is also a ValueError, which a solver binding's numerical
    errors are caught as)."""
    def controller() -> dmc.DoeMpc:
        return dmc.DoeMpc(model, horizon=10, backend="daqp", convexify="fold", **kwargs)

    state = np.zeros(controller().augmented.A.shape[0])
    assert controller().solve(state, 50.0, np.full(10, controller().disc.y0[0])).ok
    ctrl = controller()  # its fast path reads the limit Parameters at its first solve (the step map's constants)
    for compiled in (ctrl._compiled, ctrl._compiled_free):
        if compiled is not None:
            compiled.parameters["u_max"].value = None
    with pytest.raises(dmc.ControllerError, match="u_max"):
        ctrl.solve(state, 50.0, np.full(10, ctrl.disc.y0[0]))


def test_a_generic_dpp_qp_with_equalities_abs_and_parametric_bounds():
    """FastQp knows nothing about the MPC: a least-squares problem with norm1, equality, bounds and Parameters."""
    rng = np.random.default_rng(3)
    n, m = 8, 12
    x, y = cp.Variable(n, name="x"), cp.Variable(3, nonneg=True, name="y")
    b, lo, hi, cap = cp.Parameter(m), cp.Parameter(n), cp.Parameter(n), cp.Parameter(nonneg=True)
    M, E = rng.normal(size=(m, n)), rng.normal(size=(2, n))
    objective = cp.sum_squares(M @ x - b) + cp.norm1(x) + cp.sum(y) + 0.1 * cp.sum_squares(y)
    constraints = [E @ x == y[:2] - 1.0, x >= lo, x <= hi, cp.abs(x[:3]) <= cap, cp.sum(y) <= 10.0]
    problem = cp.Problem(cp.Minimize(objective), constraints)
    lo.value, hi.value, cap.value, b.value = -np.ones(n), np.ones(n), 0.5, np.zeros(m)
    fast = FastQp(problem)
    for _ in range(5):
        b.value = rng.normal(size=m) * 3
        lo.value = -rng.uniform(0.2, 1.0, n)
        hi.value = rng.uniform(0.2, 1.0, n)
        cap.value = rng.uniform(0.1, 0.6)
        solution = fast.solve()
        problem.solve(solver=cp.CLARABEL, **CLARABEL_OPTIONS)
        assert solution.ok, solution.status
        np.testing.assert_allclose(fast.value(x, solution), x.value, atol=1e-6)
        np.testing.assert_allclose(fast.value(y, solution), y.value, atol=1e-6)


def test_parameters_that_multiply_variables_in_the_objective_and_the_rows():
    """A Parameter factor in a least-squares term (an equality cvxpy adds) and a Parameter row, against Clarabel."""
    rng = np.random.default_rng(5)
    n, m = 6, 9
    x, s = cp.Variable(n, name="x"), cp.Variable(2, nonneg=True, name="s")
    L, row, b, cap = cp.Parameter((m, n)), cp.Parameter((2, n)), cp.Parameter(m), cp.Parameter(2)
    objective = cp.sum_squares(L @ x - b) + 0.1 * cp.sum_squares(x) + cp.sum(s) + 0.01 * cp.sum_squares(s)
    problem = cp.Problem(cp.Minimize(objective), [row @ x <= cap + s, cp.abs(x) <= 1.0])
    assert problem.is_dpp()
    fast = None
    for _ in range(6):
        L.value, row.value = rng.normal(size=(m, n)), rng.normal(size=(2, n))
        b.value, cap.value = 3 * rng.normal(size=m), rng.normal(size=2)
        fast = fast or FastQp(problem)
        solution = fast.solve()
        problem.solve(solver=cp.CLARABEL, **CLARABEL_OPTIONS)
        assert solution.ok, solution.status
        np.testing.assert_allclose(fast.value(x, solution), x.value, atol=1e-6)
        np.testing.assert_allclose(fast.value(s, solution), s.value, atol=1e-6)


def test_a_parameter_coefficient_in_an_equality_that_defines_a_variable_is_refused_with_a_hint():
    x, y, a = cp.Variable(2), cp.Variable(2), cp.Parameter(2, value=np.ones(2))
    problem = cp.Problem(cp.Minimize(cp.sum_squares(x) + cp.sum_squares(y) + x[0]), [x == cp.multiply(a, y)])
    with pytest.raises(dmc.ControllerError, match=r"Parameter-dependent coefficient.*backend='cvxpy'"):
        FastQp(problem)


@pytest.mark.parametrize("criterion", ["D", "E"])
def test_fast_moves_equal_cvxpy_for_a_criterion_that_changes_the_hessian(model, criterion):
    """D/E designs of (c, V): the Hessian factor is a Parameter; every STRIDE-th state of 150 is re-solved."""
    kwargs = {"param": ["c", "V"], "criterion": criterion, "q_I": 5e6, "r": "spectral", "horizon": 20,
              "convexify": "fold"}
    checked = Checked(dmc.DoeMpc(model, backend="daqp", **kwargs), dmc.DoeMpc(model, backend="cvxpy", **kwargs), 0)
    result = dmc.run_closed_loop(model, checked, n_steps=150)
    assert result.solver_failures == 0 and len(checked.gaps) == len(range(0, 150, STRIDE))
    assert max(checked.gaps) <= 1e-6


def test_fast_moves_equal_cvxpy_on_the_nonlinear_quadruple_tank():
    """Successive linearisation: the output rows Phi_R and the Hessian factor change at every step."""
    plant = dmc.quadruple_tank()
    kwargs = {"criterion": "D", "q_I": 300.0, "r": "spectral", "horizon": 10, "dt": 1.0, "prior": 1.0,
              "convexify": "fold"}
    checked = Checked(dmc.DoeMpc(plant, backend="daqp", **kwargs), dmc.DoeMpc(plant, backend="cvxpy", **kwargs), 1)
    reference = np.tile(plant.operating_point().y0, (60, 1))  # hold the levels at the operating point
    result = dmc.run_closed_loop(plant, checked, reference=reference, n_steps=60)
    assert result.solver_failures == 0 and len(checked.gaps) == len(range(1, 60, STRIDE))
    assert max(checked.gaps) <= 1e-6


def test_unknown_backend_is_refused(model):
    with pytest.raises(dmc.ControllerError, match=r"backend = 'osqp'.*'cvxpy'.*'daqp'"):
        dmc.DoeMpc(model, backend="osqp", convexify="fold")


@pytest.mark.parametrize("kwargs", [{"param": "V", "q_I": 2.5e4},
                                    {"param": ["c", "V"], "criterion": "D", "q_I": 5e6, "r": "spectral"}])
def test_the_dense_qp_of_the_last_solve_reproduces_its_moves(model, kwargs):
    """dense_qp() is the QP DAQP solved at the last step (whose Parameter values bypassed cvxpy), solved afresh."""
    import daqp

    ctrl = dmc.DoeMpc(model, horizon=15, backend="daqp", **kwargs, convexify="fold")
    result = dmc.run_closed_loop(model, ctrl, n_steps=30)
    qp = ctrl.dense_qp()
    z, _, exitflag, _ = daqp.solve(qp.H, qp.f, qp.A, qp.upper, qp.lower)
    assert exitflag == 1
    solution = ctrl.fast_qp.solve()  # at the Parameters' values, which are the last step's
    np.testing.assert_allclose(np.asarray(z), solution.z, atol=1e-9)
    assert result.solver_failures == 0


def test_the_cvxpy_range_read_by_the_fast_path_is_pinned_and_checked():
    """pyproject pins cvxpy to the range FastQp is tested against; a layout it cannot read is a clear refusal."""
    import tomllib
    from pathlib import Path

    from doe_mpc_cvx.control.fastqp import TESTED_CVXPY, _Program

    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    assert f"cvxpy{TESTED_CVXPY}" in [d.replace(" ", "") for d in project["dependencies"]]
    with pytest.raises(dmc.ControllerError, match=r"cannot read cvxpy .* tested with cvxpy >=1\.9,<1\.10"):
        _Program.from_cvxpy(object(), 3, np.arange(1), np.ones(1))


def _dense_arrays(qp):
    return [qp.H, qp.f, qp.A, qp.lower, qp.upper]


@pytest.mark.parametrize("kwargs", [{"param": "V", "q_I": 1e4, "convexify": "fold"},
                                    {"param": ["c", "V"], "criterion": "D", "q_I": 5e6, "r": "spectral",
                                     "horizon": 20, "convexify": "fold"}])
def test_a_problem_of_a_compiled_layout_gives_the_reduced_qp_of_its_own_compilation_to_the_bit(model, kwargs):
    """A second controller of the same structure (another q_I: other frozen values) takes the first one's compiled
    program, mapped by name: its reduced QP and its solution equal those of a FastQp that cvxpy compiles for its
    own problem."""
    assert dmc.DoeMpc(model, **kwargs).fast_qp is not None  # compiles the layout (the fast path, first needed)
    ctrl = dmc.DoeMpc(model, **{**kwargs, "q_I": kwargs["q_I"] * 3})
    compiled = ctrl._compiled
    stored = fastqp._CompiledLayout._stored[compiled.layout].prog
    assert ctrl.fast_qp._prog is stored
    result = dmc.run_closed_loop(model, ctrl, n_steps=40)
    assert result.solver_failures == 0
    problem = ctrl.problem  # its Parameters hold the last step's values
    frozen = [compiled.parameters[name] for name in compiled.model_constant]
    mapped = FastQp(problem, frozen=frozen, layout=compiled.layout)
    own = FastQp(problem, frozen=frozen)
    assert mapped._prog is stored and own._prog is not stored
    for got, expected in zip(_dense_arrays(mapped.dense_qp()), _dense_arrays(own.dense_qp()), strict=True):
        assert got.tobytes() == expected.tobytes()
    one, other = mapped.solve(), own.solve()
    assert one.ok and one.z.tobytes() == other.z.tobytes()
    assert mapped.value(compiled.du, one).tobytes() == own.value(compiled.du, other).tobytes()


@pytest.mark.parametrize("case", ["cathode", "heater"])
def test_controllers_of_the_same_frozen_values_share_one_reduction_and_step_as_a_fresh_one(model, heater, case):
    """Tangent controllers that differ only in q_I have the same frozen Parameters (the Hessian factor and the
    output response): the second one takes the first one's reduced QP, mapped onto its own variables, and its
    closed loop equals, bit for bit, that of a controller reduced afresh; re-targeting one of them reduces its QP
    again and leaves the other's as it was. The heater (two states, degC, dt 5 s) is measured by its output only,
    through the session's Kalman filter."""
    if case == "cathode":
        plant, q_i, kwargs, run = model, 10.0, {"param": "V"}, {}
        retargeted = model.with_parameters(V=model.V * 1.5)
    else:
        plant, q_i, kwargs = heater, 1e-3, {"param": ("k", "h"), "dt": HEATER_DT}
        run = {"reference": heater_reference(60), "noise": 0.05, "seed": 3}
        retargeted = heater.with_parameters(k=15.0)
    kwargs |= {"convexify": "tangent", "r": 0.3, "horizon": 30}
    first = dmc.DoeMpc(plant, q_I=q_i, **kwargs).prepare()
    shared = dmc.DoeMpc(plant, q_I=3 * q_i, **kwargs).prepare()
    for free in (False, True):
        assert shared._starts_of(free)[0].fast._reduction is first._starts_of(free)[0].fast._reduction
    first.retarget(retargeted)
    assert first.fast_qp._reduction is not shared.fast_qp._reduction
    runs = [dmc.run_closed_loop(plant, shared, n_steps=60, **run)]
    fastqp._CompiledLayout._stored.clear()  # nothing to share: compiled and reduced afresh
    runs.append(dmc.run_closed_loop(plant, dmc.DoeMpc(plant, q_I=3 * q_i, **kwargs), n_steps=60, **run))
    assert runs[0].solver_failures == 0 and runs[0].status == runs[1].status
    assert runs[0].u_cmd.tobytes() == runs[1].u_cmd.tobytes() and np.any(runs[0].u_cmd != runs[0].u_cmd[0])


def test_a_layout_key_whose_problem_does_not_match_is_compiled_afresh_and_the_store_is_bounded():
    """Under one key, a problem whose Parameters differ (names, shapes) is compiled by cvxpy, not mapped by name;
    the store keeps at most LAYOUT_CACHE_SIZE layouts."""
    x = cp.Variable(3, name="x")
    a = cp.Parameter(3, name="a", value=np.ones(3))
    first = cp.Problem(cp.Minimize(cp.sum_squares(x) + a @ x), [x >= -1])
    b = cp.Parameter(3, name="b", value=-np.ones(3))
    second = cp.Problem(cp.Minimize(cp.sum_squares(x) - b @ x), [x <= 2])
    one = FastQp(first, layout=("test-layout",))
    other = FastQp(second, layout=("test-layout",))
    assert other._prog is not one._prog
    np.testing.assert_allclose(other.value(x, other.solve()), 0.5 * b.value, atol=1e-9)
    for i in range(fastqp.LAYOUT_CACHE_SIZE + 2):
        FastQp(first, layout=("test-layout", i))
    assert len(fastqp._CompiledLayout._stored) == fastqp.LAYOUT_CACHE_SIZE


def test_a_problem_that_shares_some_leaves_with_a_stored_layout_maps_the_others_by_name():
    """A problem keeping the stored problem's variable x and Parameter a, with a new Parameter b and a new variable
    y of the stored names, solves as its own compilation; a problem whose names repeat is not stored."""
    x, y = cp.Variable(2, name="x"), cp.Variable(2, name="y")
    a, b = cp.Parameter(2, name="a", value=np.array([1.0, 2.0])), cp.Parameter(2, name="b", value=np.ones(2))
    FastQp(cp.Problem(cp.Minimize(cp.sum_squares(x) + cp.sum_squares(y) + a @ x + b @ y), [x >= -9, y >= -9]),
           layout=("partial",))
    y_new, b_new = cp.Variable(2, name="y"), cp.Parameter(2, name="b", value=np.array([30.0, 40.0]))
    second = cp.Problem(cp.Minimize(cp.sum_squares(x) + cp.sum_squares(y_new) + a @ x + b_new @ y_new),
                        [x >= -9, y_new >= -9])
    fast = FastQp(second, layout=("partial",))
    assert fast._prog is fastqp._CompiledLayout._stored[("partial",)].prog
    solution = fast.solve()
    np.testing.assert_allclose(fast.value(x, solution), -a.value / 2, atol=1e-9)
    np.testing.assert_allclose(fast.value(y_new, solution), np.maximum(-b_new.value / 2, -9.0), atol=1e-9)
    twins = cp.Problem(cp.Minimize(cp.sum_squares(x) + cp.Parameter(2, name="b", value=np.ones(2)) @ x
                                   + cp.Parameter(2, name="b", value=np.ones(2)) @ x))
    FastQp(twins, layout=("repeated names",))
    assert ("repeated names",) not in fastqp._CompiledLayout._stored


def test_a_multi_start_controller_shares_one_reduction_and_steps_as_with_a_fresh_fast_path_per_start(model):
    """reversal_starts = 2: the five starts share the reduced QP (twins), each with its own DAQP model; the closed
    loop, before and after a re-target, equals that of a controller whose starts each reduce their own QP."""
    kwargs = {"param": "V", "q_I": 200.0, "r": 0.3, "convexify": "tangent", "reversal_starts": 2}
    shared, own = dmc.DoeMpc(model, **kwargs), dmc.DoeMpc(model, **kwargs)
    fasts = [backend.fast for backend in shared._starts_of(True)]  # the cathode's output limits never bind
    assert len(fasts) == 5 and all(f._reduction is fasts[0]._reduction for f in fasts)
    assert len({id(f._model) for f in fasts}) == 5

    def fresh_starts():
        own._daqp = {True: [DaqpBackend(own._compiled_free) for _ in range(5)]}

    fresh_starts()
    for volume in (None, 0.011):
        if volume is not None:
            shared.retarget(model.with_parameters(V=volume))
            own.retarget(model.with_parameters(V=volume))
            fresh_starts()
        runs = [dmc.run_closed_loop(model, ctrl, n_steps=60) for ctrl in (shared, own)]
        assert runs[0].u_cmd.tobytes() == runs[1].u_cmd.tobytes()
    backends = shared._starts_of(True)
    assert all(b.fast._reduction is backends[0].fast._reduction for b in backends) and set(shared._daqp) == {True}
