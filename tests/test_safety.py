"""Hard limits as a guarantee: the plan check that does not trust the solver, and the property that nothing is ever
commanded outside the limits, whatever the weights."""

import numpy as np
import pytest
from faults import assert_within_limits

import doe_mpc_cvx as dmc
from doe_mpc_cvx.control.safety import LIMIT_RTOL, LimitGuard

LIMITS = dmc.Limits(u_min=0.0, u_max=350.0, du_dt_max=10.0)


def plan_violation(plan: np.ndarray, u_prev: np.ndarray, limits: dmc.Limits, dt: float) -> str | None:
    """The guard's check of a plan, as a controller runs it after every solve."""
    return LimitGuard(limits, u_prev.size, dt).check(plan, u_prev)


def test_a_plan_within_the_limits_and_round_off_beyond_them_pass():
    plan = np.array([1.0, -1.0, 1.0 + 0.5 * LIMIT_RTOL, 0.0])
    assert plan_violation(plan, np.array([349.0]), LIMITS, 0.1) is None
    assert plan_violation(np.full(5, -1.0), np.array([5.0]), LIMITS, 0.1) is None


@pytest.mark.parametrize("plan,u_prev,match", [
    ([0.5, 1.0 + 1e-6, 0.0], 100.0, r"rate limit of input 1 at plan step 1 \(move 1, allowed \|move\| <= 1\)"),
    ([15199.6, 0.0], 50.0, "rate limit of input 1 at plan step 0"),
    ([1.0, 1.0, 1.0], 348.5, r"amplitude limit of input 1 at plan step 2 \(command 351.5, allowed 0 <= u <= 350\)"),
    ([-1.0, -1.0], 0.5, "amplitude limit of input 1 at plan step 1"),
    ([0.0, np.nan], 50.0, "not finite"),
    ([0.0, np.inf], 50.0, "not finite"),
])
def test_a_plan_outside_the_limits_is_named_with_its_worst_violation(plan, u_prev, match):
    message = plan_violation(np.array(plan), np.array([u_prev]), LIMITS, 0.1)
    assert message is not None
    assert __import__("re").search(match, message), message


def test_every_input_of_a_mimo_plan_is_checked():
    limits = dmc.Limits(u_min=(0.0, -1.0), u_max=(10.0, 1.0), du_dt_max=(1.0, 100.0), y_min=0.0, y_max=1.0)
    plan = np.array([0.1, 0.5, 0.1, 0.6])  # step-major: input 2 reaches 1.1 > 1 at step 1
    assert "amplitude limit of input 2 at plan step 1" in plan_violation(plan, np.array([5.0, 0.0]), limits, 1.0)


def test_the_reported_high_weight_case_is_refused_at_construction(model):
    """q_I = 1e12 on c: DAQP cycled and then returned 15 kA plans as optimal, Clarabel said unbounded."""
    with pytest.raises(dmc.IllConditionedQpError, match=r"numerically meaningless.*lower q_I \(now 1e\+12\)"):
        dmc.DoeMpc(model, param="c", q_I=1e12, backend="daqp", convexify="fold")


@pytest.mark.parametrize("seed", range(6))
def test_nothing_is_commanded_outside_the_limits_for_random_weights(model, seed):
    """Property: for weights up to q_I 1e13 (log-uniform), either convexification and both backends, a controller is
    either refused with a ControllerError or every one of its commands keeps the rate and amplitude limits; every
    step whose plan broke them is a counted failure."""
    rng = np.random.default_rng(seed)
    param = ("c", "V")[seed % 2]
    q_I = 10.0 ** rng.uniform(-2.0, 13.0)
    q_R = 10.0 ** rng.uniform(-2.0, 2.0)
    convexify = ("fold", "tangent")[(seed // 2) % 2]
    r = "auto" if convexify == "fold" else 10.0 ** rng.uniform(-3.0, 3.0)
    disturbance = dmc.InputStep(t=2.0, amplitude=float(rng.uniform(-80.0, 80.0)))
    for backend in ("daqp", "cvxpy"):
        try:
            ctrl = dmc.DoeMpc(model, param=param, q_R=q_R, q_I=q_I, r=r, horizon=20, backend=backend,
                              convexify=convexify)
        except dmc.ControllerError:
            continue
        res = dmc.run_closed_loop(model, ctrl, disturbance=disturbance, n_steps=60)
        assert_within_limits(res, 50.0)
        assert res.solver_failures == sum(not dmc.StepStatus.parse(s).ok for s in res.status)


def test_commands_keep_the_limits_exactly_not_only_to_round_off():
    """The quadruple tank's D design plans pump voltages at u_min = 0.5 V to the solver's round-off (one plan gave
    0.49999999999999845 V): the commands themselves never leave [u_min, u_max], nor move more than the rate."""
    tank = dmc.quadruple_tank()
    ref = np.tile(tank.operating_point().y0 + np.array([1.0, -0.5]), (150, 1))
    ctrl = dmc.DoeMpc(tank, horizon=20, q_I=300.0, r="spectral", criterion="D", convexify="fold")
    res = dmc.run_closed_loop(tank, ctrl, reference=ref, n_steps=150)
    u_min, u_max, du_dt_max = tank.default_limits().inputs(2)
    assert np.any(res.u_cmd == u_min)  # the design works at the lower limit, so the test is not trivial
    assert np.all(res.u_cmd >= u_min) and np.all(res.u_cmd <= u_max)
    moves = np.diff(np.vstack([tank.operating_point().u0, res.u_cmd]), axis=0)
    assert np.all(np.abs(moves) <= du_dt_max * ctrl.dt * (1.0 + 1e-12))
