"""The options of a :class:`~doe_mpc_cvx.control.controller.DoeMpc` that do not depend on its model, checked once.

:meth:`ControllerSettings.checked` refuses an option with a :class:`~doe_mpc_cvx.errors.ControllerError` that says
what to change; the options that need the model (``param``, ``sigma``, ``y_scale``, ``weights``, ``prior``, ``r``
against ``r_min``) are checked where the controller is built.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from numbers import Real
from typing import Literal

import cvxpy as cp
import numpy as np

from ..errors import ControllerError
from .backends import BACKENDS, TIME_LIMIT_OPTION
from .criteria import lookup
from .penalty import PenaltyChoice

__all__ = ["CONVEXIFY", "ControllerSettings", "Convexify"]

Convexify = Literal["fold", "tangent"]
#: How the concave information term becomes one convex QP per step: ``"fold"`` (the paper: folded into ``H``, which
#: needs ``r > r_min``) or ``"tangent"`` (replaced by its tangent at the shifted previous plan, a majoriser; any
#: ``r >= 0``).
CONVEXIFY: tuple[str, ...] = ("fold", "tangent")


@cache
def installed_solvers() -> tuple[str, ...]:
    """cvxpy's installed solvers, found once per process (cvxpy looks for each solver's package at every call)."""
    return tuple(cp.installed_solvers())


@dataclass(frozen=True)
class ControllerSettings:
    """The model-independent options of :class:`~doe_mpc_cvx.control.controller.DoeMpc` (its docstring says what
    each means), normalised: ``solver`` upper-case, numbers as ``float`` and ``int``."""

    q_R: float
    q_I: float
    r: PenaltyChoice
    horizon: int
    solver: str
    slack_penalty: float
    criterion: str
    backend: Literal["cvxpy", "daqp"]
    time_limit_s: float | None
    convexify: Convexify
    iterations: int
    reversal_starts: int

    @classmethod
    def checked(cls, *, q_R: float, q_I: float, r: PenaltyChoice, horizon: int, solver: str, slack_penalty: float,
                criterion: str, backend: str, time_limit_s: float | None, convexify: str, iterations: int,
                reversal_starts: int) -> ControllerSettings:
        """The settings, or a :class:`~doe_mpc_cvx.errors.ControllerError` naming the first bad option."""
        if not (np.isfinite(q_R) and q_R >= 0 and np.isfinite(q_I) and q_I >= 0):
            raise ControllerError(f"weights q_R = {q_R}, q_I = {q_I} must be finite and >= 0")
        if q_R == 0 and q_I == 0:
            raise ControllerError("q_R and q_I are both 0: the QP has no objective; set q_R > 0")
        if not isinstance(horizon, int | np.integer) or horizon < 1:
            raise ControllerError(f"horizon = {horizon!r} must be an integer >= 1")
        if solver.upper() not in installed_solvers():
            raise ControllerError(f"solver {solver!r} is not installed; installed: {', '.join(installed_solvers())}")
        lookup(criterion)
        if backend not in BACKENDS:
            raise ControllerError(f"backend = {backend!r}: use 'cvxpy' (problem.solve with solver=...) or 'daqp' "
                                  "(the fast path on the same compiled problem)")
        if convexify not in CONVEXIFY:
            raise ControllerError(f"convexify = {convexify!r}: use 'fold' (the paper's condition r > r_min) or "
                                  "'tangent' (the information term linearised at the previous plan, any r >= 0)")
        if not isinstance(iterations, int | np.integer) or isinstance(iterations, bool) or not 1 <= iterations <= 50:
            raise ControllerError(f"iterations = {iterations!r} must be an integer from 1 to 50 (re-linearisations "
                                  "of the information term per step)")
        if convexify == "fold" and iterations != 1:
            raise ControllerError("iterations > 1 needs convexify='tangent': the folded QP is solved exactly once")
        if (not isinstance(reversal_starts, int | np.integer) or isinstance(reversal_starts, bool)
                or not 0 <= reversal_starts <= horizon):
            raise ControllerError(f"reversal_starts = {reversal_starts!r} must be an integer from 0 to the horizon "
                                  f"({horizon})")
        if convexify == "fold" and reversal_starts:
            raise ControllerError("reversal_starts needs convexify='tangent': the folded QP does not depend on where "
                                  "it is linearised")
        if isinstance(slack_penalty, bool) or not (np.isfinite(slack_penalty) and slack_penalty > 0):
            raise ControllerError(f"slack_penalty = {slack_penalty!r} must be a positive finite number (the exact L1 "
                                  "price per y_scale unit of output-limit violation, kPa for the cathode; default 1e4)")
        if backend == "daqp" and solver.upper() != cp.CLARABEL:
            raise ControllerError(f"solver = {solver!r} is used by backend 'cvxpy' only (the default backend 'daqp' "
                                  f"solves with DAQP): pass backend='cvxpy' as well to solve with {solver}")
        if time_limit_s is not None and (isinstance(time_limit_s, bool | str) or not isinstance(time_limit_s, Real)
                                         or not (np.isfinite(time_limit_s) and time_limit_s > 0)):
            raise ControllerError(f"time_limit_s = {time_limit_s!r} must be a positive number of seconds or None")
        if time_limit_s is not None and backend == "cvxpy" and solver.upper() not in TIME_LIMIT_OPTION:
            raise ControllerError(f"time_limit_s needs backend 'daqp' or solver {', '.join(TIME_LIMIT_OPTION)}; "
                                  f"solver {solver!r} has no time budget here: drop time_limit_s or change solver")
        return cls(q_R=float(q_R), q_I=float(q_I), r=r, horizon=int(horizon), solver=solver.upper(),
                   slack_penalty=float(slack_penalty), criterion=criterion, backend=backend,  # type: ignore[arg-type]
                   time_limit_s=time_limit_s, convexify=convexify, iterations=int(iterations),  # type: ignore[arg-type]
                   reversal_starts=int(reversal_starts))
