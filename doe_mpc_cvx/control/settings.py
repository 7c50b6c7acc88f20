"""The options of a :class:`~doe_mpc_cvx.control.controller.DoeMpc` that do not depend on its model: their defaults,
their meaning and their checks, in one place.

A :class:`ControllerSettings` refuses an option with a :class:`~doe_mpc_cvx.errors.ControllerError` that says what
to change; the options that need the model (``param``, ``sigma``, ``y_scale``, ``weights``, ``prior``, ``r``
against ``r_min``) are checked where the controller is built.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import cache
from numbers import Real
from typing import Any, Literal

import numpy as np

from ..errors import ControllerError
from .criteria import Criterion, lookup
from .penalty import PenaltyChoice

__all__ = ["BACKENDS", "CONVEXIFY", "DEFAULTS", "OPTIONS", "TIME_LIMIT_OPTION", "ControllerSettings", "Convexify"]

Convexify = Literal["fold", "tangent"]
#: How the concave information term becomes one convex QP per step (:class:`ControllerSettings` ``convexify``).
CONVEXIFY: tuple[str, ...] = ("fold", "tangent")
#: Solve paths (``backend``): ``"cvxpy"`` (:class:`~doe_mpc_cvx.control.backends.CvxpyBackend`) and ``"daqp"``
#: (:class:`~doe_mpc_cvx.control.backends.DaqpBackend`); docs/performance.md compares their step times.
BACKENDS = ("cvxpy", "daqp")
#: cvxpy solvers whose per-solve time budget a controller can set (``time_limit_s``), and the option's name.
TIME_LIMIT_OPTION = {"CLARABEL": "time_limit"}


@cache
def installed_solvers() -> tuple[str, ...]:
    """cvxpy's installed solvers, found once per process (cvxpy looks for each solver's package at every call)."""
    import cvxpy as cp  # lazy: cvxpy, only when settings are made (the study schemas read DEFAULTS without it)

    return tuple(cp.installed_solvers())


@dataclass(frozen=True)
class ControllerSettings:
    """The model-independent options of :class:`~doe_mpc_cvx.control.controller.DoeMpc`, checked when made (also by
    :func:`dataclasses.replace`) and normalised: ``solver`` upper-case, numbers as ``float`` and ``int``.

    Parameters
    ----------
    q_R
        Weight of the squared tracking error, per (y_scale unit)^2 (kPa^2 for the cathode).
    q_I
        Weight of the information term ``tr(W M_pred)`` (eq. 17;
        :func:`~doe_mpc_cvx.control.criteria.criterion_weight` gives ``W``). Its scale depends on the method
        (docs/method.md, "Choosing q_I").
    r
        Under ``convexify="tangent"``: a plain move penalty per (input unit)^2, any number ``>= 0``
        (``"auto"``: 0). Under ``convexify="fold"``: ``R = r I`` with ``"auto"`` (just above ``r_min``, see
        :data:`~doe_mpc_cvx.control.penalty.R_AUTO_FACTOR`), a multiple of ``r_min``
        (:class:`~doe_mpc_cvx.control.penalty.RMinFactor`) or a number that must exceed
        ``r_min = max(0, -lambda_min(Phi' Q Phi))``. ``"spectral"``: the smallest ``R >= 0`` with the same margin
        in every direction, ``R = sum over the concave eigendirections v_i of Phi' Q Phi of
        R_AUTO_FACTOR |lambda_i| v_i v_i'`` plus the floor: a scalar ``r`` set by the most concave direction (one
        parameter's) over-damps every other (another parameter's); ``ctrl.r`` then reports the largest eigenvalue
        of ``R``. With a changing ``W`` a number is a floor: at a step where it does not exceed ``r_min`` the
        automatic value is used (reported in the step).
    horizon
        Prediction and control horizon N (paper: 50).
    solver
        Any cvxpy QP solver name; Clarabel by default (with
        :data:`~doe_mpc_cvx.control.backends.CLARABEL_OPTIONS`). Used by ``backend="cvxpy"`` only: another solver
        with the default backend is refused.
    slack_penalty
        Exact L1 penalty ``rho`` per scaled output unit of output-limit violation and prediction step (plus the
        small quadratic term :data:`~doe_mpc_cvx.control.qp.SLACK_CURVATURE` ``* rho * s**2``, see
        :mod:`doe_mpc_cvx.control.qp`).
    criterion
        ``"trace"`` (the paper's for one parameter), ``"D"``, ``"A"`` or ``"E"`` (:mod:`doe_mpc_cvx.control.criteria`).
    backend
        ``"daqp"`` (default: the compiled problem's matrices and Parameter maps extracted once, solved by a
        warm-started DAQP model; see :mod:`doe_mpc_cvx.control.fastqp`) or ``"cvxpy"`` (``problem.solve`` with
        ``solver``: the reference the tests compare the fast path with). Both solve the one cvxpy problem in
        :attr:`~doe_mpc_cvx.control.controller.DoeMpc.problem`, for every criterion and model, to the same moves
        within 1e-6. The fast path stores each step's Parameter values without cvxpy's checks; either way the
        Parameters of that problem hold the values of the last solve.
    time_limit_s
        Wall-clock budget of one solve in seconds (default none): a step that exceeds it ends with status
        ``user_limit`` and applies the fallback move (:meth:`~doe_mpc_cvx.control.controller.DoeMpc.fallback`).
        Passed to DAQP (``backend="daqp"``) or to Clarabel (``backend="cvxpy"``; other cvxpy solvers are refused).
    convexify
        ``"tangent"`` (default) or ``"fold"`` (the paper's eq. 21: the concave information term is folded into
        ``H``, which is convex only for ``r > r_min``; ``r_min`` grows with ``q_I``). ``"tangent"``: the concave part
        ``-q_I |Y_I|^2`` is replaced by its tangent at the shifted previous plan (a majoriser, since a concave
        function lies below its tangents), so ``H = q_R Phi_R' Phi_R + r I`` holds only the tracking term, is
        constant, and every QP is convex for any ``r >= 0``; the information enters the linear term ``g``. ``r`` is
        then a free move penalty (``"auto"``: 0). For D, A, E the criterion's weight ``W`` is linearised at the
        same plan as under the fold.
    iterations
        Tangent method only: re-linearisations per step (default 1). Each re-solves the QP with the tangent taken
        at the previous solution; the true step objective (:meth:`~doe_mpc_cvx.control.qp.QpData.objective`) never
        increases over them.
    reversal_starts
        Tangent method only (default 0): also linearise at ``2 k`` plans that run at the rate limit and reverse
        once, at ``k`` times spread over the horizon (up then down and down then up), and keep the admissible
        solution with the lowest true step objective, slack cost included (a multi-start convex-concave
        procedure). The tangent at the shifted previous plan keeps the previous plan's reversal times; these let a
        step move a reversal, at ``2 k + 1`` QP solves per step.
    pulse_starts
        Tangent method only (default none): rise times ``T`` (the model's time unit, at least one sample) of more
        starts kept the same way: for each, a pulse at the rate limit from the first step, up for ``T`` and down
        again for ``T`` to the previous command (and its mirror), two QP solves more per step. Where the tangent at
        a steady plan is flat (the information of a transient has zero slope there), a pulse lets a step begin an
        excitation. Both kinds of start need finite rate limits.
    """

    q_R: float = 1.0
    q_I: float = 0.0
    r: PenaltyChoice = "auto"
    horizon: int = 50
    solver: str = "CLARABEL"
    slack_penalty: float = 1e4
    criterion: Criterion = "trace"
    backend: Literal["cvxpy", "daqp"] = "daqp"
    time_limit_s: float | None = None
    convexify: Convexify = "tangent"
    iterations: int = 1
    reversal_starts: int = 0
    pulse_starts: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        """Refuse the first bad option with a :class:`~doe_mpc_cvx.errors.ControllerError`, then normalise."""
        q_R, q_I, horizon, solver, backend = self.q_R, self.q_I, self.horizon, self.solver, self.backend
        convexify, iterations, reversal_starts = self.convexify, self.iterations, self.reversal_starts
        slack_penalty, time_limit_s = self.slack_penalty, self.time_limit_s
        if not (np.isfinite(q_R) and q_R >= 0 and np.isfinite(q_I) and q_I >= 0):
            raise ControllerError(f"weights q_R = {q_R}, q_I = {q_I} must be finite and >= 0")
        if q_R == 0 and q_I == 0:
            raise ControllerError("q_R and q_I are both 0: the QP has no objective; set q_R > 0")
        if not isinstance(horizon, int | np.integer) or horizon < 1:
            raise ControllerError(f"horizon = {horizon!r} must be an integer >= 1")
        if solver.upper() not in installed_solvers():
            raise ControllerError(f"solver {solver!r} is not installed; installed: {', '.join(installed_solvers())}")
        lookup(self.criterion)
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
        try:
            pulse_starts = tuple(float(t) for t in np.atleast_1d(np.asarray(self.pulse_starts, dtype=float)))
        except (TypeError, ValueError):
            pulse_starts = (float("nan"),)
        if not all(np.isfinite(t) and t > 0 for t in pulse_starts):
            raise ControllerError(f"pulse_starts = {self.pulse_starts!r} must be positive rise times (the model's "
                                  "time unit)")
        if convexify == "fold" and (reversal_starts or pulse_starts):
            raise ControllerError(f"{'reversal_starts' if reversal_starts else 'pulse_starts'} needs "
                                  "convexify='tangent': the folded QP does not depend on where it is linearised")
        if isinstance(slack_penalty, bool) or not (np.isfinite(slack_penalty) and slack_penalty > 0):
            raise ControllerError(f"slack_penalty = {slack_penalty!r} must be a positive finite number (the exact L1 "
                                  "price per y_scale unit of output-limit violation, kPa for the cathode; default 1e4)")
        if backend == "daqp" and solver.upper() != "CLARABEL":
            raise ControllerError(f"solver = {solver!r} is used by backend 'cvxpy' only (the default backend 'daqp' "
                                  f"solves with DAQP): pass backend='cvxpy' as well to solve with {solver}")
        if time_limit_s is not None and (isinstance(time_limit_s, bool | str) or not isinstance(time_limit_s, Real)
                                         or not (np.isfinite(time_limit_s) and time_limit_s > 0)):
            raise ControllerError(f"time_limit_s = {time_limit_s!r} must be a positive number of seconds or None")
        if time_limit_s is not None and backend == "cvxpy" and solver.upper() not in TIME_LIMIT_OPTION:
            raise ControllerError(f"time_limit_s needs backend 'daqp' or solver {', '.join(TIME_LIMIT_OPTION)}; "
                                  f"solver {solver!r} has no time budget here: drop time_limit_s or change solver")
        for name, value in (("q_R", float(q_R)), ("q_I", float(q_I)), ("horizon", int(horizon)),
                            ("solver", solver.upper()), ("slack_penalty", float(slack_penalty)),
                            ("iterations", int(iterations)), ("reversal_starts", int(reversal_starts)),
                            ("pulse_starts", pulse_starts)):
            object.__setattr__(self, name, value)  # frozen: normalised once, here


#: The default of each :class:`ControllerSettings` option, by name, in their order (read without cvxpy).
DEFAULTS: dict[str, Any] = {field.name: field.default for field in fields(ControllerSettings)}
#: The names of the :class:`ControllerSettings` options.
OPTIONS: tuple[str, ...] = tuple(DEFAULTS)
