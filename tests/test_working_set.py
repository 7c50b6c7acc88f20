"""The KKT confirmation of a guessed working set (control/working_set.py) against independent solvers.

Random strictly convex QPs in DAQP's form (bounds on z, then rows) are solved by cvxpy + Clarabel; the optimal
working set is read from DAQP's multipliers. The confirmation must return the optimum for that working set and refuse
every other guess that differs in one constraint (a non-degenerate QP has exactly one optimal working set).
"""

from __future__ import annotations

import cvxpy as cp
import daqp
import numpy as np
import pytest

import doe_mpc_cvx as dmc
from doe_mpc_cvx.control import fastqp
from doe_mpc_cvx.control.backends import CLARABEL_OPTIONS
from doe_mpc_cvx.control.working_set import confirmed_optimum

N, ROWS = 8, 6
INF = 1e30


def random_qp(seed: int) -> tuple[np.ndarray, ...]:
    """H positive definite, f pulling z outside a box, rows with finite upper and lower bounds (some absent)."""
    rng = np.random.default_rng(seed)
    L = rng.standard_normal((N, N))
    H = L @ L.T + 0.5 * np.eye(N)
    f = 3.0 * rng.standard_normal(N)
    A = rng.standard_normal((ROWS, N))
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    lower = np.concatenate((-np.ones(N), -rng.uniform(0.2, 1.0, ROWS)))
    upper = np.concatenate((np.ones(N), rng.uniform(0.2, 1.0, ROWS)))
    lower[N] = -INF  # a row bounded on one side only
    return H, f, A, lower, upper


def clarabel_optimum(H, f, A, lower, upper) -> np.ndarray:
    z = cp.Variable(N)
    finite_lower = lower[N:] > -INF
    constraints = [z >= lower[:N], z <= upper[:N], A @ z <= upper[N:], A[finite_lower] @ z >= lower[N:][finite_lower]]
    cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, H) + f @ z), constraints).solve(solver=cp.CLARABEL,
                                                                                 **CLARABEL_OPTIONS)
    return np.asarray(z.value)


def optimal_working_set(H, f, A, lower, upper) -> np.ndarray:
    _, _, exitflag, info = daqp.solve(H, f, A, upper, lower)
    assert exitflag == 1
    return np.sign(info["lam"]).astype(np.intc)


@pytest.mark.parametrize("seed", range(6))
def test_the_optimal_working_set_is_confirmed_with_the_optimum_and_every_one_constraint_change_refused(seed):
    qp = random_qp(seed)
    working_set = optimal_working_set(*qp)
    assert 0 < np.count_nonzero(working_set) < N  # some bounds or rows active, not a vertex: a real test
    z = confirmed_optimum(*qp, working_set, 1e-9)
    assert z is not None
    np.testing.assert_allclose(z, clarabel_optimum(*qp), atol=1e-7)
    for i in range(working_set.size):
        for side in (-1, 0, 1):
            if side != working_set[i] and (side == 0 or abs(qp[3 + (side > 0)][i]) < INF):
                guess = working_set.copy()
                guess[i] = side
                assert confirmed_optimum(*qp, guess, 1e-9) is None, (i, side)


@pytest.mark.parametrize("where", ["f", "H", "bound"])
def test_a_nan_in_the_data_is_never_confirmed(where):
    """NaN compares false both ways: every check is written so that it fails, not passes, on NaN."""
    H, f, A, lower, upper = random_qp(1)
    working_set = optimal_working_set(H, f, A, lower, upper)
    free = np.flatnonzero(working_set[:N] == 0)[0]
    {"f": f, "H": H[free], "bound": upper}[where][free] = np.nan
    assert confirmed_optimum(H, f, A, lower, upper, working_set, 1e-9) is None


def test_more_active_rows_than_free_variables_or_dependent_rows_are_refused():
    H, f, A, lower, upper = random_qp(0)
    everything = np.ones(N + ROWS, dtype=np.intc)
    assert confirmed_optimum(H, f, A, lower, upper, everything, 1e-9) is None
    A_twice = np.vstack((A[:1], A[:1], A[2:]))  # two equal rows, both active
    guess = np.zeros(N + ROWS, dtype=np.intc)
    guess[N:N + 2] = 1
    assert confirmed_optimum(H, f, A_twice, lower, upper, guess, 1e-9) is None


class Recording:
    """Forwards to a controller and keeps each solve's arguments and whether its working set was confirmed."""

    def __init__(self, ctrl: dmc.DoeMpc, confirmed: list[bool]) -> None:
        self.ctrl, self.confirmed = ctrl, confirmed
        self.solves: list[tuple[list, dict, dmc.MpcStep, bool]] = []

    def __getattr__(self, name: str) -> object:
        return getattr(self.ctrl, name)

    def solve(self, *args: object, **kwargs: object) -> dmc.MpcStep:
        before = len(self.confirmed)
        step = self.ctrl.solve(*args, **kwargs)
        was_confirmed = len(self.confirmed) > before and self.confirmed[-1]
        copied = {key: np.copy(value) if isinstance(value, np.ndarray) else value for key, value in kwargs.items()}
        self.solves.append(([np.copy(a) for a in args], copied, step, was_confirmed))
        return step


def test_d_optimal_steps_are_mostly_confirmed_and_equal_cvxpy_at_each_confirmed_step(monkeypatch):
    """The fast path's D-optimal steps whose working set was confirmed without DAQP give cvxpy's moves."""
    confirmed: list[bool] = []
    original = fastqp.confirmed_optimum

    def spy(*args):
        z = original(*args)
        confirmed.append(z is not None)
        return z

    monkeypatch.setattr(fastqp, "confirmed_optimum", spy)
    model = dmc.CathodeModel()
    kwargs = {"param": ["c", "V"], "criterion": "D", "q_I": 5e6, "r": "spectral", "horizon": 15, "convexify": "fold"}
    fast = Recording(dmc.DoeMpc(model, backend="daqp", **kwargs), confirmed)
    result = dmc.run_closed_loop(model, fast, n_steps=40)
    assert result.solver_failures == 0
    assert sum(flag for *_, flag in fast.solves) > len(fast.solves) / 2
    reference = dmc.DoeMpc(model, backend="cvxpy", **kwargs)
    for args, kwargs, step, was_confirmed in fast.solves:
        if was_confirmed:
            expected = reference.solve(*args, **kwargs)
            assert step.ok and expected.ok
            np.testing.assert_allclose(step.du_plan, expected.du_plan, atol=1e-6)
