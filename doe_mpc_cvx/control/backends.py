"""The two ways a controller solves its compiled QP: cvxpy's ``problem.solve`` and the DAQP fast path.

Both implement :class:`Backend`: ``solve(values)`` writes the step's Parameter values (by name, see
:class:`~doe_mpc_cvx.control.qp.CompiledQp`) into the problem's :class:`cvxpy.Parameter` objects and returns
``(status, du, slack)``. The cvxpy backend assigns them through ``Parameter.value`` (checked by cvxpy) and calls
``problem.solve``; the fast backend stores them unchecked (they are the controller's own arrays, of the right shape
and sign) and solves the same compiled problem with :class:`~doe_mpc_cvx.control.fastqp.FastQp`. Either way the
Parameters hold the values of the last solve.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Mapping
from functools import lru_cache
from typing import Protocol

import cvxpy as cp
import numpy as np

from .fastqp import FastQp, FastSolution, StepMap
from .qp import CompiledQp, QpData
from .settings import TIME_LIMIT_OPTION
from .status import StepStatus

__all__ = ["CLARABEL_OPTIONS", "Backend", "BackendSolution", "CvxpyBackend", "DaqpBackend", "write_values"]

#: Clarabel's settings in the cvxpy backend: tighter than its defaults (1e-8), which solve an ill-conditioned QP (``r``
#: just above ``r_min``, a flat objective along its weakest directions) to a few mA only; a ``tol_feas`` below 1e-10
#: makes Clarabel fail.
CLARABEL_OPTIONS = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-13, "tol_feas": 1e-10, "max_iter": 400}

#: ``(status, du, slack)`` of one solve; ``du`` and ``slack`` are None when the solver returned no solution.
BackendSolution = tuple[StepStatus, np.ndarray | None, np.ndarray | None]


class Backend(Protocol):
    """A solver of one compiled controller QP."""

    compiled: CompiledQp

    def solve(self, values: Mapping[str, np.ndarray]) -> BackendSolution:
        """Store the step's Parameter values (by Parameter name) in the problem's Parameters, then solve the QP at
        them."""

    def restart(self) -> None:
        """Forget the solver's state after a failed solve (the next solve starts cold)."""


class CvxpyBackend:
    """``problem.solve(solver=...)``, warm-started, with :data:`CLARABEL_OPTIONS` for Clarabel."""

    def __init__(self, compiled: CompiledQp, solver: str, time_limit_s: float | None = None) -> None:
        self.compiled = compiled
        self.solver = solver
        options = CLARABEL_OPTIONS if solver == cp.CLARABEL else {}
        if time_limit_s is not None:
            options = {**options, TIME_LIMIT_OPTION[solver]: time_limit_s}
        self._options = options

    def solve(self, values: Mapping[str, np.ndarray]) -> BackendSolution:
        parameters = self.compiled.parameters
        for name, value in values.items():
            parameters[name].value = value
        problem = self.compiled.problem
        with warnings.catch_warnings():  # "solution may be inaccurate": the status says so, step by step
            warnings.simplefilter("ignore", UserWarning)
            problem.solve(solver=self.solver, warm_start=True, **self._options)
        du = self.compiled.du.value  # a copy: the plan outlives the Variable's next value
        return StepStatus.parse(str(problem.status)), None if du is None else du.copy(), self.compiled.slack.value

    def restart(self) -> None:
        """cvxpy re-creates the solver's data from the problem at every solve: nothing to forget."""


class DaqpBackend:
    """The compiled problem's matrices and Parameter maps extracted once (:class:`~doe_mpc_cvx.control.fastqp.FastQp`)
    and solved by a warm-started DAQP model; the Parameter values bypass cvxpy's checks."""

    def __init__(self, compiled: CompiledQp, time_limit_s: float | None = None) -> None:
        self.compiled = compiled
        self.fast = FastQp(compiled.problem, time_limit_s=time_limit_s,
                           frozen=[compiled.parameters[name] for name in compiled.model_constant],
                           layout=compiled.layout)
        self._step_map: tuple[QpData | None, StepMap | None] = (None, None)  # solve_step's, for one QP
        self._last: tuple[FastSolution | None, np.ndarray | None] = (None, None)  # (at_active_bounds)

    def twin(self) -> DaqpBackend:
        """Another backend of the same compiled problem with its own DAQP model (:meth:`FastQp.twin`)."""
        other = copy.copy(self)
        other.fast = self.fast.twin()
        return other

    def solve(self, values: Mapping[str, np.ndarray]) -> BackendSolution:
        parameters = self.compiled.parameters  # a problem without output limits has no y_free, y_lo, y_hi, Phi_R
        given = {}  # the step's values by Parameter id, stored unchecked (write_values): always copied by the solve
        for name, value in values.items():
            if name in parameters:
                parameters[name].save_value(value)
                given[parameters[name].id] = value
        return self._solution(self.fast.solve(given))

    def solve_step(self, qp: QpData, x: np.ndarray) -> BackendSolution:
        """Solve ``qp`` at a step input ``x`` (:meth:`QpData.step_maps`) with the step's numbers mapped straight
        into DAQP's data (:meth:`FastQp.solve_mapped`; the map is made once per QP, whose ``H`` must be constant).
        The Parameters are not written: the controller writes them when they are read."""
        if self._step_map[0] is not qp:
            parameters = self.compiled.parameters
            maps = qp.step_maps(parameters["u_prev"].size)
            self._step_map = (qp, self.fast.step_map({parameters[name].id: matrix for name, matrix in maps.items()
                                                      if name in parameters}))
        return self._solution(self.fast.solve_mapped(self._step_map[1], x))

    def at_active_bounds(self, du: np.ndarray) -> BackendSolution | None:
        """The plan and slack of the last solve, whose plan ``du`` is, with DAQP's active simple bounds at their
        values (:meth:`FastQp.at_active_bounds`); None where ``du`` is not the last solve's plan."""
        solution, plan = self._last
        snapped = self.fast.at_active_bounds(solution) if plan is du else None
        return None if snapped is None else self._solution(snapped)

    def _solution(self, solution: FastSolution) -> BackendSolution:
        status = _parsed(solution.status)
        if not solution.ok:
            return status, None, None
        slack, du = self.compiled.slack, self.fast.value(self.compiled.du, solution)
        self._last = solution, du
        return status, du, None if slack is None else self.fast.value(slack, solution)

    def restart(self) -> None:
        """A new DAQP model (:meth:`FastQp.restart`): a failed solve may have left any working set in the old one."""
        self.fast.restart()


@lru_cache(maxsize=64)
def _parsed(text: str) -> StepStatus:
    """:meth:`StepStatus.parse` of a fast-path status (a few distinct texts, each parsed once)."""
    return StepStatus.parse(text)


def write_values(compiled: CompiledQp, values: Mapping[str, np.ndarray]) -> None:
    """The step's values into the problem's Parameters by cvxpy's own unchecked store (``.value =`` would check
    shape and sign: the fast path's values are the controller's own, of the right shape)."""
    parameters = compiled.parameters
    for name, value in values.items():
        parameters[name].save_value(value)
