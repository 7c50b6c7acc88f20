"""The optimal-design-of-experiments MPC: one convex QP per step (paper eqs. 17-23, extended to MIMO and P > 1).

The step objective (17) ``q_R |Y_ref - Y_R|^2 + r |dU|^2 - q_I |Y_I|^2`` has a concave information term. Two
ways make it one convex QP ``dU' H dU + g' dU`` (``convexify``, docs/method.md):

* ``"tangent"`` (default): the concave term is replaced by its tangent at the shifted previous plan (a majoriser);
  ``H = q_R Phi_R' Phi_R + r I`` is constant and positive definite for any ``r >= 0``, the information is in ``g``.
* ``"fold"`` (the paper's eq. 21): negative weights on the sensitivity rows of ``Q`` fold it into
  ``H = Phi' Q Phi + r I``, positive definite only for ``r > r_min``.

DCP has no concave quadratic, so ``H`` enters cvxpy through its Cholesky factor (``sum_squares(L' dU)``);
everything that changes per step (``g``, the previous command, the free output response, the bounds, and, when
``H`` changes, ``L'`` and the output response ``Phi_R``) is a :class:`cvxpy.Parameter`. The problem is compiled
once and is DPP; a step only sets values. Every plan is checked against the hard limits by
:func:`~doe_mpc_cvx.control.safety.limit_violation`, whatever the solver says.

Several parameters: the information term is ``q_I tr(W M_pred(dU))`` with ``M_pred`` the predicted
Fisher-information matrix of the horizon (relative, noise-whitened: ``theta_i theta_j sum psi_i' Sigma^-1 psi_j``)
and ``W`` the weight of the optimality criterion (:func:`criterion_weight`), its gradient at
``M0 = prior I + M_so_far + M_pred(previous plan)`` (its linearisation, so every step stays one convex QP).

The soft output limits cost ``rho * sum(s) + SLACK_CURVATURE * rho * sum_squares(s)`` for the slack ``s`` (scaled
units). The L1 term is the exact penalty: no step that can keep the limits uses slack, and such steps are unchanged
by the small quadratic term (its gradient vanishes at ``s = 0``). A step that needs slack pays the marginal price
``rho (1 + 2e-6 s)`` instead of ``rho``, i.e. under 0.02 % more for ``s < 100`` kPa. The quadratic term makes the
Hessian in ``(dU, s)`` positive definite, so a dense active-set solver needs no proximal iterations (measured:
DAQP's median iterations per step fall from 3 to 1 and the fast path's median solve time roughly halves).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import cvxpy as cp
import numpy as np

from ..errors import (
    ControllerError,
    HessianNotPositiveDefiniteError,
    IllConditionedHessianWarning,
    IllConditionedQpError,
    NotDppError,
)
from ..maths.sensitivity import (
    AugmentedModel,
    DiscreteSensitivityModel,
    Predictions,
    condense,
    discretise,
    discretise_matrices,
    noise_whitener,
    sample_time,
)
from ..models import Limits, LinearGreyBoxModel, StateSpace
from ..models.greybox import NonlinearModel
from .fastqp import FastQp
from .safety import LimitGuard
from .session import ExperimentSession, Observer, PlanFrom, Retune

if TYPE_CHECKING:
    from .estimator import KalmanFilter

__all__ = ["BACKENDS", "CONVEXIFY", "CRITERIA", "HESSIAN_COND_WARN", "QP_COND_MAX", "DoeMpc", "Limits", "MpcStep",
           "QpData", "RMinFactor", "criterion_weight"]

#: ``r = "auto"`` gives ``R_AUTO_FACTOR * r_min + R_AUTO_FLOOR * lambda_max(q_R Phi_R' Phi_R)``, so the Hessian's
#: smallest eigenvalue is at least 0.1 % of ``r_min`` plus 1e-6 of the tracking term's largest one.
R_AUTO_FACTOR = 1.001
R_AUTO_FLOOR = 1e-6
#: Distance (QP units, ``y_scale``) of the output bounds of a channel without output limits from its operating point:
#: far beyond any signal, finite for the solvers.
NO_OUTPUT_LIMIT = 1e6
#: Fast-path statuses after which the step is re-solved by the cvxpy backend (:meth:`DoeMpc._solve_backend`).
FAST_PATH_RETRY = ("solver_error: cycling",)
#: Curvature of the slack cost relative to its exact L1 penalty ``rho`` (see the module docstring).
SLACK_CURVATURE = 1e-6
#: Clarabel's settings in the cvxpy backend. At its default tolerances (1e-8) the c study's QP (``r`` just above
#: ``r_min``, Hessian condition number about 1e5, a flat objective along its weakest directions) is solved to a few
#: mA only; a duality gap of 1e-12 absolute or 1e-13 relative gives its moves to 1e-7 A, for about 10 % more
#: solve time (measured over the paper's states). On the V study (larger objective) a few steps then stop at the
#: floating-point floor and are reported ``optimal_inaccurate`` (moves still within 1e-10 A of DAQP's); a
#: ``tol_feas`` below 1e-10 makes Clarabel fail.
CLARABEL_OPTIONS = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-13, "tol_feas": 1e-10, "max_iter": 400}
SOLVED = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
#: Exceptions of a solver call that end the step as a counted failure (the fallback move is applied and the
#: exception's type and text become the step's status) instead of ending the experiment: the solver's own error
#: and the numerical errors a solver binding raises (``ArithmeticError``, ``ValueError`` and numpy's
#: ``LinAlgError``). Anything else (``TypeError``, ``AttributeError``, ...) is a programming error and propagates.
SOLVER_EXCEPTIONS = (cp.error.SolverError, ArithmeticError, ValueError)
#: :class:`~doe_mpc_cvx.errors.IllConditionedHessianWarning` is emitted when ``cond(H)`` exceeds this at
#: construction. Measured on the paper's V controller (``r = r_min (1 + eps)``, N = 30, 80 closed-loop steps): the
#: DAQP and Clarabel moves still agree to 1e-6 A at ``cond = 1e13`` (the rate limits are active), but ``lambda_min``
#: is computed only to about ``1e-16 cond`` relative, so above 1e10 the positive-definiteness margin that ``r``
#: states is known to worse than 1e-6 and, a few decades on, the Cholesky factor of ``H`` fails.
HESSIAN_COND_WARN = 1e10
#: A controller is refused (:class:`~doe_mpc_cvx.errors.IllConditionedQpError`) when the ratio between the largest
#: and the smallest curvature of its QP (the Hessian's eigenvalues and the slacks' ``SLACK_CURVATURE rho``) exceeds
#: this: measured on the cathode's c design, DAQP returned plans of 15 kA under an optimal status from 1e14 on (q_I
#: 3e11) and Clarabel reported the bounded QP unbounded; at 2e13 (q_I 1e10) every step still solved.
QP_COND_MAX = 1e14
Convexify = Literal["fold", "tangent"]
#: How the concave information term becomes one convex QP per step: ``"fold"`` (the paper: folded into ``H``, which
#: needs ``r > r_min``) or ``"tangent"`` (replaced by its tangent at the shifted previous plan, a majoriser; any
#: ``r >= 0``).
CONVEXIFY: tuple[str, ...] = ("fold", "tangent")
#: cvxpy solvers whose per-solve time budget :class:`DoeMpc` can set (``time_limit_s``), and the option's name.
TIME_LIMIT_OPTION = {"CLARABEL": "time_limit"}
Criterion = Literal["trace", "D", "A", "E"]
CRITERIA: tuple[str, ...] = ("trace", "D", "A", "E")
#: Solve paths of :class:`DoeMpc`: ``"cvxpy"`` calls ``problem.solve(solver=...)``; ``"daqp"`` solves the same
#: compiled problem through :class:`~doe_mpc_cvx.control.fastqp.FastQp` (about 100x faster on the paper's controller, 7x
#: on the D-, A-, E-criteria and nonlinear models whose Hessian factor and output response are Parameters; equal
#: moves to 1e-6).
BACKENDS = ("cvxpy", "daqp")


@dataclass(frozen=True)
class RMinFactor:
    """Input-increment penalty as a multiple of ``r_min``: ``r = factor * r_min + R_AUTO_FLOOR * lambda_max``.

    ``r = "auto"`` is ``RMinFactor(R_AUTO_FACTOR)``. The floor keeps ``H`` positive definite when ``r_min = 0``
    (``q_I = 0``), so any ``factor > 1`` gives a convex QP.
    """

    factor: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.factor) and self.factor > 1.0):
            raise ControllerError(f"r_min_factor = {self.factor!r} must be a number above 1 (r must exceed r_min)")


@dataclass(frozen=True)
class MpcStep:
    """The outcome of one QP solve: the planned increments (flat, step-major), the command and the solver's word.

    ``r`` and ``r_min`` are the input penalty and its lower bound of this step (they change with ``W``).
    """

    du_plan: np.ndarray
    u_cmd: np.ndarray
    ok: bool
    status: str
    slack_max: float
    solve_time_s: float
    r: float = float("nan")
    r_min: float = float("nan")


@dataclass(frozen=True)
class QpData:
    """The folded QP of one step in its own units, for inspection and independent re-solves.

    ``min dU' H dU + g' dU + rho (1's + SLACK_CURVATURE s's)`` s.t. ``|dU| <= du_max``,
    ``u_min <= u_prev + T dU <= u_max``, ``y_lo - s <= y_free + Phi_R dU <= y_hi + s``, ``s >= 0``, with
    ``g = 2 (q_R Phi_R' (y_free - y_ref) - w_I Phi_I' (F_I x + offset_I))``. Tracking rows are in ``y_scale`` units;
    the information rows ``Phi_I, F_I, offset_I`` are the relative, noise-whitened sensitivities weighted by
    ``W^(1/2)`` per step, so that ``w_I |Phi_I dU + ..|^2 = q_I tr(W M_pred)``.

    With ``tangent`` (``convexify="tangent"``) the concave ``-w_I |z(dU)|^2``, ``z = Phi_I dU + F_I x + offset_I``, is
    replaced by its tangent at a plan ``dU_0``: ``H`` holds only the tracking term and ``r I``, and ``g`` gains
    ``-2 w_I Phi_I' Phi_I dU_0`` (:meth:`linear_term` with ``plan``).
    """

    H: np.ndarray
    Phi_R: np.ndarray
    F_R: np.ndarray
    Phi_I: np.ndarray
    F_I: np.ndarray
    offset_I: np.ndarray
    T: np.ndarray
    q_R: float
    w_I: float
    r: float
    rho: float
    W: np.ndarray
    tangent: bool = False

    def linear_term(self, state: np.ndarray, y_ref_dev: np.ndarray, plan: np.ndarray | None = None) -> np.ndarray:
        """``g`` for an augmented state and a reference (deviation, scaled units) over the horizon; with
        :attr:`tangent`, the information term is linearised at the increments ``plan`` (default zeros)."""
        e_r = self.F_R @ state - y_ref_dev
        psi = self.F_I @ state + self.offset_I
        if self.tangent and plan is not None:
            psi = psi + self.Phi_I @ plan
        return 2.0 * (self.q_R * self.Phi_R.T @ e_r - self.w_I * self.Phi_I.T @ psi)

    def objective(self, plan: np.ndarray, state: np.ndarray, y_ref_dev: np.ndarray) -> float:
        """The true (unconvexified) step objective (paper eq. 17) of the increments ``plan``, slack excluded:
        ``q_R |e_R|^2 + r |dU|^2 - w_I |z|^2``; the tangent method's iterations never increase it."""
        e_r = self.F_R @ state + self.Phi_R @ plan - y_ref_dev
        z = self.F_I @ state + self.offset_I + self.Phi_I @ plan
        return float(self.q_R * e_r @ e_r + self.r * plan @ plan - self.w_I * z @ z)


def criterion_weight(criterion: str, fim: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The weight ``W`` of the linearised criterion at the (relative) information ``fim``: ``diag(weights)``
    (trace), ``M^-1`` (D), ``M^-2 / tr(M^-1)`` (A), ``v v' / lambda_min`` (E)."""
    if criterion == "trace":
        return np.diag(np.ones(fim.shape[0]) if weights is None else weights)
    lam, vec = np.linalg.eigh(fim)
    if lam[0] <= 0:
        raise ControllerError(f"the information matrix is singular (smallest eigenvalue {lam[0]:.3g}); "
                              "use a positive prior for the D-, A- and E-criteria")
    if criterion == "D":
        return (vec / lam) @ vec.T
    if criterion == "A":
        return (vec / lam**2) @ vec.T / np.sum(1.0 / lam)
    return np.outer(vec[:, 0], vec[:, 0]) / lam[0]


@dataclass(frozen=True)
class _Rows:
    """Tracking and (unweighted) information rows of the condensed predictions, in QP units."""

    Phi_R: np.ndarray
    F_R: np.ndarray
    Phi_Z: np.ndarray  # (N, P, p, nu): relative, whitened sensitivities per step, parameter and output
    F_Z: np.ndarray  # (N, P, p, nx)
    off_Z: np.ndarray  # (N, P, p)
    tracking: np.ndarray  # q_R Phi_R' Phi_R


class DoeMpc:
    """DOE MPC for one or several parameters of a (MIMO, possibly nonlinear) grey-box model (eqs. 17-22).

    The paper's single-parameter SISO controller is ``DoeMpc(model, param="V", q_R, q_I, r="auto",
    convexify="fold")``; the default ``convexify="tangent"`` reaches more information at the same tracking
    (docs/method.md).

    Parameters
    ----------
    model
        The controller's model at the current parameter guess.
    param
        Parameter name(s) whose information is maximised; default all of the model's.
    q_R
        Weight of the squared tracking error, per (y_scale unit)^2 (kPa^2 for the cathode).
    q_I
        Weight of the information term ``tr(W M_pred)`` (eq. 17; :func:`criterion_weight` gives ``W``). Its scale
        depends on the method: on the cathode's V the tangent method reaches +104 % at q_I = 30 and +158 % at
        1e3, the fold +98 % at 1e4 (see the README's rule of thumb).
    r
        Under ``convexify="tangent"``: a plain move penalty per (input unit)^2, any number ``>= 0``
        (``"auto"``: 0). Under ``convexify="fold"``: ``R = r I`` with ``"auto"`` (just above ``r_min``, see
        :data:`R_AUTO_FACTOR`), a
        multiple of ``r_min`` (:class:`RMinFactor`) or a number that must exceed
        ``r_min = max(0, -lambda_min(Phi' Q Phi))``. ``"spectral"``: the smallest ``R >= 0`` with the same margin
        in every direction, ``R = sum over the concave eigendirections v_i of Phi' Q Phi of
        R_AUTO_FACTOR |lambda_i| v_i v_i'`` plus the floor: a scalar ``r`` set by the most concave direction (one
        parameter's) over-damps every other (another parameter's); ``ctrl.r`` then reports the largest eigenvalue
        of ``R``. With a changing ``W`` a number is a floor: at a step where it does not exceed ``r_min`` the
        automatic value is used (reported in the step).
    horizon
        Prediction and control horizon N (paper: 50).
    sigma
        Output noise: a standard deviation (all outputs), one per output, or the covariance, in output units;
        default one ``y_scale`` unit per output (1 kPa for the cathode).
    limits
        Bench limits; default the model's ``default_limits()``.
    solver
        Any cvxpy QP solver name; Clarabel by default (with :data:`CLARABEL_OPTIONS`). Used by ``backend="cvxpy"``
        only: another solver with the default backend is refused.
    backend
        ``"daqp"`` (default: the compiled problem's matrices and Parameter maps extracted once, solved by a
        warm-started DAQP model, about 0.1 ms a step on the paper's controller; see :mod:`doe_mpc_cvx.control.fastqp`)
        or ``"cvxpy"`` (``problem.solve`` with ``solver``, about 10 ms a step: the reference the tests compare the
        fast path with). Both solve the one cvxpy problem in :attr:`problem`, for every criterion and model, to
        the same moves within 1e-6. The fast path hands each step's Parameter values to DAQP directly, skipping
        cvxpy's checks; the Parameters themselves then keep their construction values.
    slack_penalty
        Exact L1 penalty ``rho`` per scaled output unit of output-limit violation and prediction step (plus the
        small quadratic term :data:`SLACK_CURVATURE` ``* rho * s**2``, see the module docstring).
    y_scale
        Output units per QP unit, per output; default the model's ``output_scale`` (1000 Pa: kPa).
    dt
        Sample time (s); default the model's own (``model.info.sample_time_s``: 0.1 s for the cathode, 1 s for
        the quadruple tank); a model without one needs it.
    criterion
        ``"trace"`` (the paper's for one parameter), ``"D"``, ``"A"`` or ``"E"``.
    weights
        Per-parameter weights of the trace criterion (default ones).
    time_limit_s
        Wall-clock budget of one solve in seconds (default none): a step that exceeds it ends with status
        ``user_limit`` and applies the fallback move (:meth:`fallback`). Passed to DAQP (``backend="daqp"``) or to
        Clarabel (``backend="cvxpy"``; other cvxpy solvers are refused).
    prior
        Prior relative information added to ``M0`` for D, A, E: a number ``s`` means ``s I`` (1: each parameter
        known to +-100 % before the experiment, which keeps ``M0`` invertible at the start), or a (P, P) matrix,
        e.g. the information of the nominal experiment the design replaces, which linearises the criterion
        around the experiment's expected final information rather than its first samples.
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
        at the previous solution; the true step objective (:meth:`QpData.objective`) never increases over them.
    reversal_starts
        Tangent method only (default 0): also linearise at ``2 k`` plans that run at the rate limit and reverse
        once, at ``k`` times spread over the horizon (up then down and down then up), and keep the admissible
        solution with the lowest true step objective, slack cost included (a multi-start convex-concave
        procedure). The tangent at the shifted previous plan keeps the previous plan's reversal times; these let a
        step move a reversal, at ``2 k + 1`` QP solves per step.
    """

    def __init__(
        self,
        model: LinearGreyBoxModel,
        param: str | Sequence[str] | None = None,
        q_R: float = 1.0,
        q_I: float = 0.0,
        r: float | Literal["auto", "spectral"] | RMinFactor = "auto",
        horizon: int = 50,
        sigma: float | Sequence[float] | np.ndarray | None = None,
        limits: Limits | None = None,
        solver: str = "CLARABEL",
        slack_penalty: float = 1e4,
        y_scale: float | Sequence[float] | None = None,
        dt: float | None = None,
        criterion: Criterion = "trace",
        weights: Sequence[float] | None = None,
        prior: float | np.ndarray = 1.0,
        backend: Literal["cvxpy", "daqp"] = "daqp",
        time_limit_s: float | None = None,
        convexify: Convexify = "tangent",
        iterations: int = 1,
        reversal_starts: int = 0,
    ) -> None:
        if not (np.isfinite(q_R) and q_R >= 0 and np.isfinite(q_I) and q_I >= 0):
            raise ControllerError(f"weights q_R = {q_R}, q_I = {q_I} must be finite and >= 0")
        if q_R == 0 and q_I == 0:
            raise ControllerError("q_R and q_I are both 0: the QP has no objective; set q_R > 0")
        if not isinstance(horizon, int | np.integer) or horizon < 1:
            raise ControllerError(f"horizon = {horizon!r} must be an integer >= 1")
        if solver.upper() not in cp.installed_solvers():
            raise ControllerError(f"solver {solver!r} is not installed; installed: {', '.join(cp.installed_solvers())}")
        if criterion not in CRITERIA:
            raise ControllerError(f"criterion = {criterion!r}: use one of {', '.join(CRITERIA)}")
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
                                  "price per kPa of output-limit violation; default 1e4)")
        if backend == "daqp" and solver.upper() != cp.CLARABEL:
            raise ControllerError(f"solver = {solver!r} is used by backend 'cvxpy' only (the default backend 'daqp' "
                                  f"solves with DAQP): pass backend='cvxpy' as well to solve with {solver}")
        if time_limit_s is not None and not (np.isfinite(time_limit_s) and time_limit_s > 0):
            raise ControllerError(f"time_limit_s = {time_limit_s!r} must be a positive number of seconds or None")
        if time_limit_s is not None and backend == "cvxpy" and solver.upper() not in TIME_LIMIT_OPTION:
            raise ControllerError(f"time_limit_s needs backend 'daqp' or solver {', '.join(TIME_LIMIT_OPTION)}; "
                                  f"solver {solver!r} has no time budget here: drop time_limit_s or change solver")
        self.time_limit_s = time_limit_s
        self.fast_path_retries = 0
        self.model = model
        self.param = param
        self.params: tuple[str, ...] = tuple(model.param_names) if param is None else (
            (param,) if isinstance(param, str) else tuple(param))
        self.q_R = float(q_R)
        self.q_I = float(q_I)
        self.horizon = int(horizon)
        self.solver = solver.upper()
        self.backend = backend
        self.dt = sample_time(model, dt)
        self.criterion = criterion
        self.convexify: Convexify = convexify
        self.iterations = int(iterations)
        self.nonlinear = isinstance(model, NonlinearModel) and model.is_nonlinear
        self.disc: DiscreteSensitivityModel = discretise(model, self.params, dt)
        self.n_inputs, self.n_outputs = self.disc.n_inputs, self.disc.n_outputs
        p = self.n_outputs
        self.limits = limits or _default_limits(model, self.n_inputs, p)
        self.y_scale = _per_output(y_scale if y_scale is not None else getattr(model, "output_scale", 1.0), p,
                                   "y_scale")
        self.sigma = self.y_scale if sigma is None else sigma
        if np.ndim(self.sigma) == 0 and not (np.isfinite(self.sigma) and self.sigma > 0):
            raise ControllerError(f"sigma = {self.sigma!r} must be a positive noise standard deviation")
        self._whiten = noise_whitener(self.sigma, p)
        self.prior = _prior_matrix(prior, len(self.params), criterion)
        self.trace_weights = None if weights is None else np.asarray(weights, dtype=float)
        if self.trace_weights is not None and (self.trace_weights.shape != (len(self.params),)
                                               or np.any(self.trace_weights < 0)):
            raise ControllerError(f"weights = {weights!r}: give one weight >= 0 per parameter {self.params}")
        # W changes with the information (D, A, E); H with W under the fold, and with the linearisation (nonlinear)
        self.weight_varies = criterion != "trace"
        self.varying = self.nonlinear or (self.weight_varies and convexify == "fold")
        self.y_point = self.disc.y0
        self._set_predictions(self.disc)
        # initial W at the steady operating point, no information so far and a zero plan
        self.weight = self._weight(np.zeros(self.augmented.A.shape[0]), None, np.zeros(self.n_vars))
        phi_i, _, _ = self._weighted_rows(self.weight)
        self.r_min, folded, lam_max = self._r_min(phi_i)
        self._r_given = r
        self.r = self._choose_r(r, lam_max)
        self._set_hessian(folded, self.r)
        self._check_conditioning(float(slack_penalty))
        if self.hessian_condition > HESSIAN_COND_WARN:
            warnings.warn(IllConditionedHessianWarning(self.hessian_condition, HESSIAN_COND_WARN, self.r,
                                                       self.r_min), stacklevel=2)
        self.qp = self._qp_data(float(slack_penalty))
        self._build_problem()
        self._reversal_plans = self._bang_bang_plans(int(reversal_starts))
        self._guard = LimitGuard(self.limits, self.n_inputs, self.dt)
        self._fast = FastQp(self.problem, time_limit_s=time_limit_s) if backend == "daqp" else None
        # one warm-started DAQP model per reversal start: each start's active set stays close to its last one
        self._fast_starts = [FastQp(self.problem, time_limit_s=time_limit_s) for _ in self._reversal_plans
                             ] if self._fast is not None else []

    def _bang_bang_plans(self, count: int) -> list[np.ndarray]:
        """``2 count`` plans at the rate limit that reverse once, at ``count`` times spread over the horizon (up then
        down, and down then up; every input alike): the tangent method's extra linearisation points."""
        _, _, du_dt_max = self.limits.inputs(self.n_inputs)
        steps = np.arange(self.horizon)[:, None]
        plans = []
        for switch in np.linspace(0, self.horizon, count, endpoint=False).round().astype(int):
            up_then_down = np.where(steps < switch, 1.0, -1.0) * du_dt_max * self.dt
            plans += [up_then_down.ravel(), -up_then_down.ravel()]
        return plans

    # --- predictions and the folded Hessian -------------------------------------------------------------------
    @property
    def n_vars(self) -> int:
        """Number of decision increments ``N m``."""
        return self.horizon * self.n_inputs

    @property
    def hessian_condition(self) -> float:
        """Condition number ``lambda_max(H) / lambda_min(H)`` of the current QP Hessian (2-norm)."""
        lam = self.hessian_eigenvalues
        return float(lam[-1] / lam[0])

    def _set_predictions(self, disc: DiscreteSensitivityModel) -> None:
        self.disc = disc
        self.augmented = AugmentedModel.from_discrete(disc)
        self.predictions: Predictions = condense(self.augmented, self.horizon)
        pred, p, n_p, n = self.predictions, self.n_outputs, len(self.params), self.horizon
        scale = np.tile(1.0 / self.y_scale, n)[:, None]
        phi_r, f_r = pred.Phi[pred.rows(0)] * scale, pred.F[pred.rows(0)] * scale
        info = np.concatenate([pred.rows(1 + i).reshape(n, p) for i in range(n_p)], axis=1).ravel()
        # relative (theta_i) and whitened (S^-1 per output) sensitivities, shaped (N, P, p, ..)
        def rows(mat: np.ndarray) -> np.ndarray:
            blocks = mat[info].reshape(n, n_p, p, *mat.shape[1:])
            theta = disc.theta.reshape(1, n_p, 1, *([1] * (mat.ndim - 1)))
            return np.einsum("ab,kib...->kia...", self._whiten, blocks) * theta

        self._rows = _Rows(Phi_R=phi_r, F_R=f_r, Phi_Z=rows(pred.Phi), F_Z=rows(pred.F), off_Z=rows(pred.offset),
                           tracking=self.q_R * phi_r.T @ phi_r)

    def predicted_information(self, state: np.ndarray, plan: np.ndarray) -> np.ndarray:
        """Relative FIM ``M_pred`` of the horizon for the augmented ``state`` and increments ``plan`` (N m)."""
        z = self._rows.F_Z @ state + self._rows.Phi_Z @ plan + self._rows.off_Z
        return np.einsum("kio,kjo->ij", z, z)

    def information_increment(self, psi: np.ndarray) -> np.ndarray:
        """Relative FIM of one sample with total sensitivities ``psi`` (P, p) (one term of eq. 5)."""
        z = self._whiten @ (np.asarray(psi).reshape(len(self.params), self.n_outputs) * self.disc.theta[:, None]).T
        return z.T @ z

    def _weight(self, state: np.ndarray, information: np.ndarray | None, plan: np.ndarray) -> np.ndarray:
        if self.criterion == "trace":
            return criterion_weight("trace", np.eye(len(self.params)), self.trace_weights)
        fim = self.prior + self.predicted_information(state, plan)
        if information is not None:
            fim = fim + information
        return criterion_weight(self.criterion, fim)

    def _weighted_rows(self, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        lam, vec = np.linalg.eigh(weight)
        root = (vec * np.sqrt(np.clip(lam, 0.0, None))) @ vec.T
        rows = self._rows

        def flat(blocks: np.ndarray) -> np.ndarray:
            weighted = np.einsum("ij,kjo...->kio...", root, blocks)
            return weighted.reshape(-1, *blocks.shape[3:])

        return flat(rows.Phi_Z), flat(rows.F_Z), flat(rows.off_Z)

    def _r_min(self, phi_i: np.ndarray) -> tuple[float, np.ndarray, float]:
        """The paper's bound ``r_min`` for the weighted information rows ``phi_i``, the folded ``Phi' Q Phi`` and
        ``lambda_max`` of the tracking term (of the folded matrix where ``q_R = 0``)."""
        tracking = self._rows.tracking
        with np.errstate(over="ignore", invalid="ignore"):
            folded = tracking - self.q_I * phi_i.T @ phi_i
        if not np.all(np.isfinite(folded)):
            raise ControllerError(f"q_I = {self.q_I:.6g} times the squared sensitivities overflows double precision: "
                                  "lower q_I (the information weight per kPa^2 of relative sensitivity; the paper's "
                                  "designs use 0.06 for c and 2.5e4 for V) or rescale y_scale and sigma")
        lam = np.linalg.eigvalsh(folded)
        lam_max_tracking = float(np.linalg.eigvalsh(tracking)[-1]) if self.q_R > 0 else float(abs(lam).max())
        if lam_max_tracking == 0.0:
            raise ControllerError("the model's output does not respond to the input within the horizon (every "
                                  "predicted output increment is 0): check the model's parameters and time constants "
                                  f"against dt = {self.dt:g} s and horizon = {self.horizon}")
        return max(0.0, float(-lam[0])), folded, lam_max_tracking

    def _choose_r(self, r: float | str | RMinFactor, lam_max: float) -> float:
        self._floor = R_AUTO_FLOOR * lam_max
        if self.convexify == "tangent":
            return self._tangent_r(r)
        if isinstance(r, bool) or (not isinstance(r, str | RMinFactor) and not np.isfinite(r)):
            raise ControllerError(f"r = {r!r} must be a finite number above r_min = {self.r_min:.6g}, 'auto', "
                                  "'spectral' or an r_min factor")
        if isinstance(r, str):
            if r not in ("auto", "spectral"):
                raise ControllerError(f"r = {r!r}: use 'auto', 'spectral' or a number above r_min = {self.r_min:.6g}")
            r = RMinFactor(R_AUTO_FACTOR)
        if isinstance(r, RMinFactor):
            return r.factor * self.r_min + self._floor
        if r <= self.r_min:
            raise HessianNotPositiveDefiniteError(float(r), self.r_min)
        return float(r)

    def _tangent_r(self, r: float | str | RMinFactor) -> float:
        """``r`` of the tangent method: a free move penalty ``>= 0`` ('auto': none, only the floor)."""
        if r == "auto":
            return 0.0
        if isinstance(r, str | RMinFactor | bool) or not (np.isfinite(r) and r >= 0):
            raise ControllerError(f"r = {r!r}: with convexify='tangent' r is a plain move penalty, a finite number "
                                  ">= 0 or 'auto' (0); r_min factors and 'spectral' belong to convexify='fold'")
        return float(r)

    def _set_hessian(self, folded: np.ndarray, r: float) -> None:
        """``H`` of the QP: the folded ``Phi' Q Phi + r I`` (paper eq. 21), or under the tangent method the tracking
        term plus ``r I`` and the floor (the information term is then linear, in ``g``)."""
        if self.convexify == "tangent":
            self.hessian = self._rows.tracking + (r + self._floor) * np.eye(self.n_vars)
        elif self._r_given == "spectral":  # R compensates each concave direction of the folded Hessian by itself
            lam, vec = np.linalg.eigh(folded)
            margin = np.where(lam < 0, (R_AUTO_FACTOR - 1.0) * -lam, lam) + self._floor
            self.hessian = (vec * margin) @ vec.T
        else:
            self.hessian = folded + r * np.eye(self.n_vars)
        self.hessian_eigenvalues = np.linalg.eigvalsh(self.hessian)
        if self.hessian_eigenvalues[0] <= 0:
            raise HessianNotPositiveDefiniteError(r, self.r_min)

    def _check_conditioning(self, rho: float) -> None:
        """Refuse a QP whose data span more decades than double precision can solve meaningfully.

        The solver sees the moves with Hessian ``H`` and the output slacks with curvature ``SLACK_CURVATURE rho``;
        above :data:`QP_COND_MAX` between the largest and smallest of these the solvers' answers are noise (measured:
        DAQP cycles or returns plans far outside the limits with an optimal status, Clarabel reports unbounded).
        """
        slack = SLACK_CURVATURE * rho
        lam = self.hessian_eigenvalues
        with np.errstate(over="ignore"):
            condition = max(lam[-1], slack) / min(lam[0], slack)
        if condition > QP_COND_MAX:
            raise IllConditionedQpError(condition, QP_COND_MAX, self.q_I, self.r, rho, float(lam[-1]))

    def _qp_data(self, rho: float) -> QpData:
        phi_i, f_i, off_i = self._weighted_rows(self.weight)
        return QpData(
            tangent=self.convexify == "tangent",
            H=self.hessian, Phi_R=self._rows.Phi_R, F_R=self._rows.F_R, Phi_I=phi_i, F_I=f_i, offset_I=off_i,
            T=np.kron(np.tril(np.ones((self.horizon, self.horizon))), np.eye(self.n_inputs)), q_R=self.q_R,
            w_I=self.q_I, r=self.r, rho=rho, W=self.weight,
        )

    # --- the cvxpy problem, compiled once -----------------------------------------------------------------
    def _build_problem(self) -> None:
        n, m, p, nu = self.horizon, self.n_inputs, self.n_outputs, self.n_vars
        qp, lim = self.qp, self.limits
        u_min, u_max, du_dt_max = lim.inputs(m)
        repeat = np.kron(np.ones((n, 1)), np.eye(m))  # one value per input -> every step
        self.du = cp.Variable(nu, name="du")
        self.slack = cp.Variable(n * p, nonneg=True, name="slack")
        self.g = cp.Parameter(nu, name="g")
        self.u_prev = cp.Parameter(m, name="u_prev")
        self.y_free = cp.Parameter(n * p, name="y_free")
        self.u_lo = cp.Parameter(m, value=u_min, name="u_min")
        self.u_hi = cp.Parameter(m, value=u_max, name="u_max")
        self.du_hi = cp.Parameter(m, nonneg=True, value=du_dt_max * self.dt, name="du_max")
        self.y_lo = cp.Parameter(n * p, name="y_lo")
        self.y_hi = cp.Parameter(n * p, name="y_hi")
        factor = np.linalg.cholesky(qp.H).T
        if self.varying:  # H changes with W (and with the linearisation): its factor is a parameter
            self.hessian_factor = cp.Parameter((nu, nu), name="hessian_factor", value=factor)
            factor = self.hessian_factor
        phi_r: np.ndarray | cp.Parameter = qp.Phi_R
        if self.nonlinear:
            self.output_response = cp.Parameter(qp.Phi_R.shape, name="Phi_R", value=qp.Phi_R)
            phi_r = self.output_response
        slack_cost = qp.rho * (cp.sum(self.slack) + SLACK_CURVATURE * cp.sum_squares(self.slack))
        objective = cp.sum_squares(factor @ self.du) + self.g @ self.du + slack_cost
        u_cmd = repeat @ self.u_prev + qp.T @ self.du
        y_pred = self.y_free + phi_r @ self.du
        constraints = [
            cp.abs(self.du) <= repeat @ self.du_hi,
            u_cmd >= repeat @ self.u_lo,
            u_cmd <= repeat @ self.u_hi,
            y_pred >= self.y_lo - self.slack,
            y_pred <= self.y_hi + self.slack,
        ]
        self.problem = cp.Problem(cp.Minimize(objective), constraints)
        # this step's Parameter values by id: set on the Parameters for cvxpy, handed unchecked to the fast path
        self._step_values: dict[int, np.ndarray] = {}
        self._parameters = {param.id: param for param in self.problem.parameters()}
        if not self.problem.is_dpp():
            raise NotDppError("the DOE MPC problem is not DPP: it would be recompiled at every step")
        self._set_output_bounds()

    def _set_output_bounds(self) -> None:
        y_min, y_max = self.limits.outputs(self.n_outputs)  # no output limit: NO_OUTPUT_LIMIT QP units away
        lo = np.clip((y_min - self.y_point) / self.y_scale, -NO_OUTPUT_LIMIT, None)
        hi = np.clip((y_max - self.y_point) / self.y_scale, None, NO_OUTPUT_LIMIT)
        self.y_lo.value = np.tile(lo, self.horizon)
        self.y_hi.value = np.tile(hi, self.horizon)

    # --- per step ---------------------------------------------------------------------------------------------
    def linearise(self, x: np.ndarray, u: np.ndarray, xi: np.ndarray, psi: np.ndarray) -> None:
        """Successive linearisation: the model and its sensitivity model at the measured state ``x``, the last input
        ``u`` and the state sensitivities ``xi`` (P, n), with current total output sensitivities ``psi`` (P, p).

        Afterwards the augmented state is ``[x_k - x_{k-1}, xi_k - xi_{k-1}, 0, 0]`` (velocity form of eq. 18:
        outputs and sensitivities are predicted from their current values).
        """
        if not self.nonlinear:
            raise ControllerError("linearise() is for nonlinear models; a linear model's predictions are fixed")
        index = [self.model.param_names.index(name) for name in self.params]
        full_xi = np.zeros((len(self.model.param_names), np.size(x)))
        full_xi[index] = xi
        ss, d = self.model.linearise(np.asarray(x, float), np.atleast_1d(np.asarray(u, float)), full_xi)
        sub = StateSpace(A=d.A[index], B=d.B[index], C=d.C[index])
        y, _ = self.model.output(np.asarray(x, float))
        self.y_point = y
        self._set_predictions(discretise_matrices(ss, sub, self.params, self.dt, psi0=psi, theta=self.disc.theta,
                                                  u0=np.atleast_1d(u), y0=y))
        self._set_output_bounds()

    def reference_deviation(self, y_ref: np.ndarray) -> np.ndarray:
        """Absolute reference over the horizon (output units, (N,) or (N, p)) to scaled deviations, flat."""
        ref = np.asarray(y_ref, dtype=float).reshape(self.horizon, self.n_outputs)
        return ((ref - self.y_point) / self.y_scale).ravel()

    def solve(
        self, state: np.ndarray, u_prev: float | np.ndarray, y_ref: np.ndarray,
        information: np.ndarray | None = None, plan: np.ndarray | None = None,
    ) -> MpcStep:
        """Solve the QP (22) for augmented state ``[dx, dxi, y~, psi~]`` (eq. 18), previous command and reference.

        Parameters
        ----------
        state
            Augmented state of eq. (18) in model units (see :meth:`AugmentedModel.state`).
        u_prev
            The previous commanded input (absolute), to which the rate and amplitude limits refer.
        y_ref
            Absolute output reference for steps ``k+1 .. k+N``, shape (N,) or (N, p).
        information
            Relative FIM collected so far (P, P), for the D-, A- and E-criteria (sum of
            :meth:`information_increment`); default none.
        plan
            The previous plan shifted by one step (N m), where the criterion is linearised; default zeros.
        """
        u_prev = np.atleast_1d(np.asarray(u_prev, dtype=float))
        plan = np.zeros(self.n_vars) if plan is None else np.asarray(plan, dtype=float)
        if self.varying or self.weight_varies:
            self._update_step_data(state, information, plan)
        ref = self.reference_deviation(y_ref)
        self._step_values[self.u_prev.id] = u_prev
        self._step_values[self.y_free.id] = self.qp.F_R @ state
        start = time.perf_counter()
        best: tuple[float, str, np.ndarray, np.ndarray | None] | None = None
        failure = ""
        slots = [self._fast, *self._fast_starts] if self._fast is not None else [None] * (1 + len(self._reversal_plans))
        for start_plan, fast in zip([plan, *self._reversal_plans], slots, strict=True):
            status, du, slack = self._iterate(state, ref, start_plan, fast)
            if status in SOLVED and du is not None:
                # the solver's word is not trusted: the plan itself is checked against the hard limits
                violation = self._guard.check(du, u_prev)
                if violation is not None:
                    status = f"{violation} (solver status {status})"
            if status not in SOLVED or du is None:
                failure = failure or status
                continue
            value = self.qp.objective(du, state, ref) + self._slack_cost(slack) if self._reversal_plans else 0.0
            if best is None or value < best[0]:
                best = (value, status, du, slack)
        elapsed = time.perf_counter() - start
        if best is None:
            return MpcStep(np.full(self.n_vars, np.nan), np.full(self.n_inputs, np.nan), False, failure,
                           float("nan"), elapsed, self.r, self.r_min)
        _, status, du, slack = best
        return MpcStep(
            du_plan=np.array(du),
            u_cmd=u_prev + du[: self.n_inputs],
            ok=True,
            status=status,
            slack_max=float(np.max(slack)) if slack is not None else 0.0,
            solve_time_s=elapsed,
            r=self.r,
            r_min=self.r_min,
        )

    def _solve_backend(self, fast: FastQp | None) -> tuple[str, np.ndarray | None, np.ndarray | None]:
        """One solve on the chosen backend; a fast-path step whose DAQP working set cycled (seen at a degenerate
        cold start, e.g. the first step of a q_I = 0 controller with every rate limit active) is re-solved by the
        cvxpy backend, counted in :attr:`fast_path_retries`."""
        if fast is None:
            return self._solve_cvxpy()
        status, du, slack = self._solve_fast(fast)
        if status in FAST_PATH_RETRY:
            self.fast_path_retries += 1
            return self._solve_cvxpy()
        return status, du, slack

    def _iterate(self, state: np.ndarray, ref: np.ndarray, plan: np.ndarray, fast: FastQp | None
                 ) -> tuple[str, np.ndarray | None, np.ndarray | None]:
        """Solve the step's QP (on ``fast``, or cvxpy where None); under the tangent method re-linearise
        ``iterations`` times from ``plan``."""
        status, du, slack = "", plan, None
        for _ in range(self.iterations):
            self._step_values[self.g.id] = self.qp.linear_term(state, ref, du)
            try:
                status, du, slack = self._solve_backend(fast)
            except SOLVER_EXCEPTIONS as exc:
                status, du, slack = f"solver_error: {type(exc).__name__}: {exc}".splitlines()[0], None, None
            if status not in SOLVED or du is None:
                break
        return status, du, slack

    def _slack_cost(self, slack: np.ndarray | None) -> float:
        """The soft output limits' cost of a solution's slack (the module docstring's exact L1 penalty)."""
        if slack is None:
            return 0.0
        return float(self.qp.rho * (np.sum(slack) + SLACK_CURVATURE * slack @ slack))

    def _solve_cvxpy(self) -> tuple[str, np.ndarray | None, np.ndarray | None]:
        for param_id, value in self._step_values.items():
            self._parameters[param_id].value = value
        options = CLARABEL_OPTIONS if self.solver == cp.CLARABEL else {}
        if self.time_limit_s is not None:
            options = {**options, TIME_LIMIT_OPTION[self.solver]: self.time_limit_s}
        with warnings.catch_warnings():  # "solution may be inaccurate": the status says so, step by step
            warnings.simplefilter("ignore", UserWarning)
            self.problem.solve(solver=self.solver, warm_start=True, **options)
        return str(self.problem.status), self.du.value, self.slack.value

    def _solve_fast(self, fast: FastQp) -> tuple[str, np.ndarray | None, np.ndarray | None]:
        solution = fast.solve(self._step_values)
        if not solution.ok:
            return solution.status, None, None
        return solution.status, fast.value(self.du, solution), fast.value(self.slack, solution)

    def _update_step_data(self, state: np.ndarray, information: np.ndarray | None, plan: np.ndarray) -> None:
        """New ``W`` at ``M0`` (D, A, E), then, where ``H`` varies, ``r_min``, ``r`` and ``H`` (and its factor and
        ``Phi_R`` in the problem)."""
        if self.weight_varies:
            self.weight = self._weight(state, information, plan)
        if self.varying:
            phi_i, _, _ = self._weighted_rows(self.weight)
            self.r_min, folded, lam_max = self._r_min(phi_i)
            self._floor = R_AUTO_FLOOR * lam_max
            if self.convexify == "fold":
                given = self._r_given
                factor = given.factor if isinstance(given, RMinFactor) else R_AUTO_FACTOR
                automatic = factor * self.r_min + self._floor
                self.r = float(given) if isinstance(given, int | float) and given > self.r_min else automatic
            self._set_hessian(folded, self.r)
        self.qp = self._qp_data(self.qp.rho)
        if self.varying:
            self._step_values[self.hessian_factor.id] = np.linalg.cholesky(self.hessian).T
        if self.nonlinear:
            self._step_values[self.output_response.id] = self.qp.Phi_R

    def start(self, reference: np.ndarray | None = None, n_steps: int | None = None,
              retune: Retune | None = None, observer: Observer | KalmanFilter = "auto",
              measurement_noise: float | np.ndarray | None = None, plan_from: PlanFrom = "applied"
              ) -> ExperimentSession:
        """Start an online experiment: an :class:`~doe_mpc_cvx.control.session.ExperimentSession` to step once per
        sample.

        ``u = session.step(y_measured, x_measured=None, u_applied=None)`` returns the next absolute command within
        the hard limits; ``session.information`` is the information so far; ``session.result()`` the
        :class:`~doe_mpc_cvx.control.result.ClosedLoopResult` (see :mod:`doe_mpc_cvx.control.session` for a bench loop).
        ``reference``: absolute outputs for samples ``1 .. n_steps`` and the horizon beyond (default, the cathode
        only: its benchmark's response); ``n_steps``: default the reference's length; ``retune``: the adaptive hook
        of :func:`~doe_mpc_cvx.control.closed_loop.run_closed_loop`; ``observer`` and ``measurement_noise``: how the
        state is obtained when the bench measures only the outputs (a Kalman filter by default when the outputs do not
        determine the state) and ``plan_from`` (commands rate-limited from the input the bench held, default): see
        :class:`~doe_mpc_cvx.control.session.ExperimentSession`.
        """
        return ExperimentSession(self, reference, n_steps=n_steps, retune=retune, observer=observer,
                                 measurement_noise=measurement_noise, plan_from=plan_from)

    def fallback(self, previous_plan: np.ndarray, u_prev: float | np.ndarray) -> np.ndarray:
        """The shifted previous plan, clipped to the rate and amplitude limits, for a step whose solve failed."""
        m = self.n_inputs
        u_min, u_max, du_dt_max = self.limits.inputs(m)
        plan = np.append(np.nan_to_num(previous_plan[m:]), np.zeros(m))
        du_max = du_dt_max * self.dt
        first = np.clip(plan[:m], -du_max, du_max)
        u_prev = np.atleast_1d(u_prev)
        plan[:m] = np.clip(u_prev + first, u_min, u_max) - u_prev
        return plan


def _prior_matrix(prior: float | np.ndarray, n_params: int, criterion: str) -> np.ndarray:
    arr = np.asarray(prior, dtype=float)
    matrix = arr * np.eye(n_params) if arr.ndim == 0 else arr
    if matrix.shape != (n_params, n_params) or not np.all(np.isfinite(matrix)) or not np.allclose(matrix, matrix.T):
        raise ControllerError(f"prior must be a number or a symmetric {n_params}x{n_params} matrix (got {arr.shape})")
    lam = np.linalg.eigvalsh(matrix)
    if lam[0] < 0 or (criterion != "trace" and lam[0] <= 0):
        raise ControllerError(f"prior has smallest eigenvalue {lam[0]:.3g}: it must be positive definite for the "
                              "D-, A- and E-criteria (and positive semidefinite)")
    return matrix


def _default_limits(model: LinearGreyBoxModel, m: int, p: int) -> Limits:
    default = getattr(model, "default_limits", None)
    return default() if default is not None else Limits.unbounded(m, p)


def _per_output(value: float | Sequence[float] | np.ndarray, p: int, name: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.size == 1:
        arr = np.full(p, arr[0])
    if arr.shape != (p,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ControllerError(f"{name} = {value!r} must be one positive number or one per output ({p})")
    return arr
