"""Fault injection for the solver call of :class:`~doe_mpc_cvx.control.controller.DoeMpc` (both backends), shared
by the tests."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
import pytest

from doe_mpc_cvx.control.backends import CvxpyBackend, DaqpBackend
from doe_mpc_cvx.control.closed_loop import ClosedLoopResult
from doe_mpc_cvx.control.controller import DoeMpc
from doe_mpc_cvx.control.status import StepStatus

#: The faults, and the status prefix each one leaves in the step.
FAULTS = {
    "value_error": "solver_error: ValueError",
    "arithmetic_error": "solver_error: ZeroDivisionError",
    "solver_error": "solver_error: SolverError",
    "infeasible": "infeasible",
    "nan": "limit_violation",
    "out_of_limits": "limit_violation",
    "timeout": "user_limit",
}


@dataclass
class FaultInjector:
    """Replaces ``CvxpyBackend.solve`` and ``DaqpBackend.solve`` and ``solve_step``: at each call a seeded draw
    decides whether the real solve runs or one of :data:`FAULTS` happens instead (a raise, an infeasible or
    user_limit status as the solver reports it, NaN moves with an optimal status, or an optimal status for moves
    of 15 kA, far beyond the rate and amplitude limits, as a cycling active-set solver once returned)."""

    rate: float
    seed: int = 0
    injected: list[str] = field(default_factory=list)
    calls: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def wrap(self, solve: Callable[..., tuple]) -> Callable[..., tuple]:
        def faulty(backend: CvxpyBackend | DaqpBackend, *step: object) -> tuple:
            self.calls += 1
            if self._rng.random() >= self.rate:
                return solve(backend, *step)
            kind = str(self._rng.choice(list(FAULTS)))
            self.injected.append(kind)
            n_du, n_slack = backend.compiled.du.size, backend.compiled.slack.size
            if kind == "value_error":
                raise ValueError("injected: binding rejected the data")
            if kind == "arithmetic_error":
                raise ZeroDivisionError("injected: division by zero in the binding")
            if kind == "solver_error":
                raise cp.error.SolverError("injected: the solver crashed")
            if kind == "infeasible":
                return StepStatus("infeasible"), None, None
            if kind == "timeout":
                return StepStatus("user_limit"), None, None
            if kind == "out_of_limits":
                return StepStatus("optimal"), np.full(n_du, 15_000.0), np.zeros(n_slack)
            return StepStatus("optimal"), np.full(n_du, np.nan), np.zeros(n_slack)

        return faulty

    def install(self, monkeypatch: pytest.MonkeyPatch) -> FaultInjector:
        """Wrap both backends' solves; every step solves the QP with the soft output limits (one solve per step: a
        failed solve of the QP without them would be solved again with them, absorbing the fault)."""
        monkeypatch.setattr(CvxpyBackend, "solve", self.wrap(CvxpyBackend.solve))
        monkeypatch.setattr(DaqpBackend, "solve", self.wrap(DaqpBackend.solve))
        monkeypatch.setattr(DaqpBackend, "solve_step", self.wrap(DaqpBackend.solve_step))
        monkeypatch.setattr(DoeMpc, "_outputs_free", lambda ctrl, u_prev: False)
        return self


def assert_within_limits(res: ClosedLoopResult, u0: float) -> None:
    """Commanded and applied inputs within amplitude and rate limits at every step (SISO result from ``u0``)."""
    lim, tol = res.limits, 1e-6
    rate = np.abs(np.diff(np.concatenate([[u0], res.u_cmd])))
    assert np.all(np.isfinite(res.u_cmd)) and np.all(np.isfinite(res.u))
    assert rate.max() <= lim.du_dt_max * res.dt + tol
    assert res.u_cmd.min() >= lim.u_min - tol and res.u_cmd.max() <= lim.u_max + tol
    assert res.u.min() >= lim.u_min - tol and res.u.max() <= lim.u_max + tol
