"""The optimal-design-of-experiments MPC: one convex QP per step (paper eqs. 17-23).

The objective (21) ``(Y_ref - Y)' Q (Y_ref - Y) + dU' R dU`` with ``-q_I / sigma**2`` on the sensitivity rows of
``Q`` is folded into the single quadratic ``dU' H dU + g' dU`` with ``H = Phi' Q Phi + r I``. ``H`` is constant
for a controller, so it enters cvxpy through its Cholesky factor (``sum_squares(L' dU)``, DCP has no concave
quadratic), while everything that changes per step (``g``, the previous command, the free output response and
the bounds) is a :class:`cvxpy.Parameter`. The problem is compiled once and is DPP; a step only sets values.

Scaling inside the QP: outputs in ``y_scale`` units (kPa for the cathode, ``y_scale = 1000`` Pa) and relative
sensitivities ``theta * dy/dtheta`` in the same units; the weights ``q_R`` and ``q_I`` refer to those units, and
``q_I`` is divided by ``(sigma / y_scale)**2`` as in eq. (17).

The soft pressure limits cost ``rho * sum(s) + SLACK_CURVATURE * rho * sum_squares(s)`` for the slack ``s`` (scaled
units). The L1 term is the exact penalty: no step that can keep the limits uses slack, and such steps are unchanged
by the small quadratic term (its gradient vanishes at ``s = 0``). A step that needs slack pays the marginal price
``rho (1 + 2e-6 s)`` instead of ``rho``, i.e. under 0.02 % more for ``s < 100`` kPa. The quadratic term makes the
Hessian in ``(dU, s)`` positive definite, so a dense active-set solver needs no proximal iterations (measured:
DAQP's median iterations per step fall from 3 to 1 and the fast path's median solve time roughly halves).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import cvxpy as cp
import numpy as np

from .errors import ControllerError, HessianNotPositiveDefiniteError, NotDppError
from .fastqp import FastQp
from .models import LinearGreyBoxModel
from .sensitivity import DEFAULT_DT, AugmentedModel, Predictions, condense, discretise

#: ``r = "auto"`` gives ``R_AUTO_FACTOR * r_min + R_AUTO_FLOOR * lambda_max(q_R Phi_R' Phi_R)``, so the Hessian's
#: smallest eigenvalue is at least 1 % of ``r_min`` plus 1e-6 of the tracking term's largest one.
R_AUTO_FACTOR = 1.01
R_AUTO_FLOOR = 1e-6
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
#: Solve paths of :class:`DoeMpc`: ``"cvxpy"`` calls ``problem.solve(solver=...)``; ``"daqp"`` solves the same
#: compiled problem through :class:`~doe_mpc_cvx.fastqp.FastQp` (about 100x faster, equal moves to 1e-6).
BACKENDS = ("cvxpy", "daqp")


@dataclass(frozen=True)
class Limits:
    """Test-bench limits in absolute units (paper eq. 23 converted, DESIGN.md section 2).

    The current limits and the rate limit are hard constraints on the commanded current; the pressure limits are
    soft (slack with an exact L1 penalty), so that every step stays feasible after a disturbance.
    """

    u_min: float = 0.0
    u_max: float = 350.0
    du_dt_max: float = 10.0
    y_min: float = 101325.0
    y_max: float = 160000.0

    def __post_init__(self) -> None:
        if not self.u_min < self.u_max:
            raise ControllerError(f"limits.u_min = {self.u_min} must be below limits.u_max = {self.u_max}")
        if not self.y_min < self.y_max:
            raise ControllerError(f"limits.y_min = {self.y_min} must be below limits.y_max = {self.y_max}")
        if not self.du_dt_max > 0:
            raise ControllerError(f"limits.du_dt_max = {self.du_dt_max} must be positive (units per second)")


@dataclass(frozen=True)
class MpcStep:
    """The outcome of one QP solve: the planned increments and what the solver said."""

    du_plan: np.ndarray
    u_cmd: float
    ok: bool
    status: str
    slack_max: float
    solve_time_s: float


@dataclass(frozen=True)
class QpData:
    """The folded QP of one controller in its own units, for inspection and independent re-solves.

    ``min dU' H dU + g' dU + rho (1's + SLACK_CURVATURE s's)`` s.t. ``|dU| <= du_max``,
    ``u_min <= u_prev + T dU <= u_max``, ``y_lo - s <= y_free + Phi_R dU <= y_hi + s``, ``s >= 0``, with
    ``g = 2 (q_R Phi_R' (y_free - y_ref) - w Phi_I' psi_free)`` (all outputs scaled by ``y_scale``;
    ``w = q_I / (sigma / y_scale)**2``).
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

    def linear_term(self, state: np.ndarray, y_ref_dev: np.ndarray) -> np.ndarray:
        """``g`` for an augmented state and a reference (deviation, scaled units) over the horizon."""
        e_r = self.F_R @ state - y_ref_dev
        psi_free = self.F_I @ state + self.offset_I
        return 2.0 * (self.q_R * self.Phi_R.T @ e_r - self.w_I * self.Phi_I.T @ psi_free)


class DoeMpc:
    """DOE MPC for one parameter of a single-input single-output model (paper eqs. 17-22).

    Parameters
    ----------
    model
        The controller's model at the current parameter guess.
    param
        Parameter whose Fisher information is maximised (``"c"`` or ``"V"`` for the cathode).
    q_R
        Weight of the squared tracking error, per (y_scale unit)^2 (kPa^2 for the cathode).
    q_I
        Weight of the Fisher information of the relative sensitivity ``theta dy/dtheta`` (eq. 17).
    r
        Input-increment penalty ``R = r I``: ``"auto"`` (just above ``r_min``, see :data:`R_AUTO_FACTOR`) or a
        number that must exceed ``r_min = max(0, -lambda_min(Phi' Q Phi))``.
    horizon
        Prediction and control horizon N (paper: 50).
    sigma
        Output-noise standard deviation in output units (Pa): ``Q_I = q_I / sigma**2`` (eq. 17) in scaled units.
    limits
        Bench limits; see :class:`Limits`.
    solver
        Any cvxpy QP solver name; Clarabel by default (with :data:`CLARABEL_OPTIONS`). Used by ``backend="cvxpy"``.
    backend
        ``"cvxpy"`` (default: ``problem.solve`` with ``solver``) or ``"daqp"`` (the compiled problem's matrices
        and Parameter maps extracted once, solved by a warm-started DAQP model; see :mod:`doe_mpc_cvx.fastqp`).
        Both solve the one cvxpy problem in :attr:`problem`.
    slack_penalty
        Exact L1 penalty ``rho`` per scaled output unit of pressure-limit violation and prediction step (plus the
        small quadratic term :data:`SLACK_CURVATURE` ``* rho * s**2``, see the module docstring).
    y_scale
        Output units per QP unit (1000: pressure in kPa).
    """

    def __init__(
        self,
        model: LinearGreyBoxModel,
        param: str = "V",
        q_R: float = 1.0,
        q_I: float = 0.0,
        r: float | Literal["auto"] = "auto",
        horizon: int = 50,
        sigma: float = 1000.0,
        limits: Limits | None = None,
        solver: str = "CLARABEL",
        slack_penalty: float = 1e4,
        y_scale: float = 1000.0,
        dt: float = DEFAULT_DT,
        backend: Literal["cvxpy", "daqp"] = "cvxpy",
    ) -> None:
        if not (np.isfinite(q_R) and q_R >= 0 and np.isfinite(q_I) and q_I >= 0):
            raise ControllerError(f"weights q_R = {q_R}, q_I = {q_I} must be finite and >= 0")
        if q_R == 0 and q_I == 0:
            raise ControllerError("q_R and q_I are both 0: the QP has no objective; set q_R > 0")
        if not isinstance(horizon, int | np.integer) or horizon < 1:
            raise ControllerError(f"horizon = {horizon!r} must be an integer >= 1")
        if not (np.isfinite(sigma) and sigma > 0):
            raise ControllerError(f"sigma = {sigma!r} must be a positive noise standard deviation")
        if backend not in BACKENDS:
            raise ControllerError(f"backend = {backend!r}: use 'cvxpy' (problem.solve with solver=...) or 'daqp' "
                                  "(the fast path on the same compiled problem)")
        if solver.upper() not in cp.installed_solvers():
            raise ControllerError(f"solver {solver!r} is not installed; installed: {', '.join(cp.installed_solvers())}")
        self.model = model
        self.param = param
        self.q_R = float(q_R)
        self.q_I = float(q_I)
        self.horizon = int(horizon)
        self.sigma = float(sigma)
        self.limits = limits or Limits()
        self.solver = solver.upper()
        self.backend = backend
        self.dt = float(dt)
        self.y_scale = float(y_scale)
        self.disc = discretise(model, param, dt)
        if self.disc.n_inputs != 1 or self.disc.n_outputs != 1:
            raise ControllerError("DoeMpc handles one input and one output; the model has "
                                  f"{self.disc.n_inputs} inputs and {self.disc.n_outputs} outputs")
        self.augmented = AugmentedModel.from_discrete(self.disc)
        self.predictions: Predictions = condense(self.augmented, self.horizon)
        self.r_min, hessian_tracking, hessian_lambda_max = self._r_min()
        self.r = self._choose_r(r, hessian_lambda_max)
        self.hessian = hessian_tracking + self.r * np.eye(self.horizon)
        self.hessian_eigenvalues = np.linalg.eigvalsh(self.hessian)
        if self.hessian_eigenvalues[0] <= 0:
            raise HessianNotPositiveDefiniteError(self.r, self.r_min)
        self.qp = QpData(
            H=self.hessian,
            Phi_R=self._phi_r,
            F_R=self._f_r,
            Phi_I=self._phi_i,
            F_I=self._f_i,
            offset_I=self._offset_i,
            T=np.tril(np.ones((self.horizon, self.horizon))),
            q_R=self.q_R,
            w_I=self._w_i,
            r=self.r,
            rho=float(slack_penalty),
        )
        self._build_problem()
        self._fast = FastQp(self.problem) if backend == "daqp" else None

    # --- construction -----------------------------------------------------------------------------------------
    def _r_min(self) -> tuple[float, np.ndarray, float]:
        pred = self.predictions
        rel = self.disc.theta[0] / self.y_scale
        self._phi_r = pred.Phi[pred.rows(0)] / self.y_scale
        self._f_r = pred.F[pred.rows(0)] / self.y_scale
        self._phi_i = pred.Phi[pred.rows(1)] * rel
        self._f_i = pred.F[pred.rows(1)] * rel
        self._offset_i = pred.offset[pred.rows(1)] * rel
        self._w_i = self.q_I / (self.sigma / self.y_scale) ** 2
        tracking = self.q_R * self._phi_r.T @ self._phi_r
        folded = tracking - self._w_i * self._phi_i.T @ self._phi_i
        lam = np.linalg.eigvalsh(folded)
        lam_max_tracking = float(np.linalg.eigvalsh(tracking)[-1]) if self.q_R > 0 else float(abs(lam).max())
        return max(0.0, float(-lam[0])), folded, lam_max_tracking

    def _choose_r(self, r: float | str, lam_max: float) -> float:
        if isinstance(r, str):
            if r != "auto":
                raise ControllerError(f"r = {r!r}: use 'auto' or a number above r_min = {self.r_min:.6g}")
            return R_AUTO_FACTOR * self.r_min + R_AUTO_FLOOR * lam_max
        if not np.isfinite(r) or r <= self.r_min:
            raise HessianNotPositiveDefiniteError(float(r), self.r_min)
        return float(r)

    def _build_problem(self) -> None:
        n = self.horizon
        qp = self.qp
        lim = self.limits
        self.du = cp.Variable(n, name="du")
        self.slack = cp.Variable(n, nonneg=True, name="slack")
        self.g = cp.Parameter(n, name="g")
        self.u_prev = cp.Parameter(name="u_prev")
        self.y_free = cp.Parameter(n, name="y_free")
        self.u_lo = cp.Parameter(value=lim.u_min, name="u_min")
        self.u_hi = cp.Parameter(value=lim.u_max, name="u_max")
        self.du_hi = cp.Parameter(nonneg=True, value=lim.du_dt_max * self.dt, name="du_max")
        self.y_lo = cp.Parameter(n, name="y_lo")
        self.y_hi = cp.Parameter(n, name="y_hi")
        cholesky = np.linalg.cholesky(qp.H)
        slack_cost = qp.rho * (cp.sum(self.slack) + SLACK_CURVATURE * cp.sum_squares(self.slack))
        objective = cp.sum_squares(cholesky.T @ self.du) + self.g @ self.du + slack_cost
        u_cmd = self.u_prev + qp.T @ self.du
        y_pred = self.y_free + qp.Phi_R @ self.du
        constraints = [
            cp.abs(self.du) <= self.du_hi,
            u_cmd >= self.u_lo,
            u_cmd <= self.u_hi,
            y_pred >= self.y_lo - self.slack,
            y_pred <= self.y_hi + self.slack,
        ]
        self.problem = cp.Problem(cp.Minimize(objective), constraints)
        if not self.problem.is_dpp():
            raise NotDppError("the DOE MPC problem is not DPP: it would be recompiled at every step")
        y0 = self.disc.y0[0]
        self.y_lo.value = np.full(n, (lim.y_min - y0) / self.y_scale)
        self.y_hi.value = np.full(n, (lim.y_max - y0) / self.y_scale)

    # --- per step ---------------------------------------------------------------------------------------------
    def reference_deviation(self, y_ref: np.ndarray) -> np.ndarray:
        """Absolute reference over the horizon (output units) to scaled deviations from ``y0``."""
        return (np.asarray(y_ref, dtype=float).reshape(self.horizon) - self.disc.y0[0]) / self.y_scale

    def solve(self, state: np.ndarray, u_prev: float, y_ref: np.ndarray) -> MpcStep:
        """Solve the QP (22) for augmented state ``[dx, dxi, y~, psi~]`` (eq. 18), previous command and reference.

        Parameters
        ----------
        state
            Augmented state of eq. (18) in model units (see :meth:`AugmentedModel.state`).
        u_prev
            The previous commanded input (absolute), to which the rate and amplitude limits refer.
        y_ref
            Absolute output reference for steps ``k+1 .. k+N``.
        """
        ref = self.reference_deviation(y_ref)
        self.g.value = self.qp.linear_term(state, ref)
        self.u_prev.value = float(u_prev)
        self.y_free.value = self.qp.F_R @ state
        start = time.perf_counter()
        status, du, slack = self._solve_cvxpy() if self._fast is None else self._solve_fast(self._fast)
        elapsed = time.perf_counter() - start
        ok = status in SOLVED and du is not None and bool(np.all(np.isfinite(du)))
        if not ok:
            return MpcStep(np.full(self.horizon, np.nan), float("nan"), False, status, float("nan"), elapsed)
        return MpcStep(
            du_plan=np.array(du),
            u_cmd=float(u_prev + du[0]),
            ok=True,
            status=status,
            slack_max=float(np.max(slack)) if slack is not None else 0.0,
            solve_time_s=elapsed,
        )

    def _solve_cvxpy(self) -> tuple[str, np.ndarray | None, np.ndarray | None]:
        try:
            options = CLARABEL_OPTIONS if self.solver == cp.CLARABEL else {}
            self.problem.solve(solver=self.solver, warm_start=True, **options)
        except cp.error.SolverError as exc:
            return f"solver_error: {exc}".splitlines()[0], None, None
        return str(self.problem.status), self.du.value, self.slack.value

    def _solve_fast(self, fast: FastQp) -> tuple[str, np.ndarray | None, np.ndarray | None]:
        solution = fast.solve()
        if not solution.ok:
            return solution.status, None, None
        return solution.status, fast.value(self.du, solution), fast.value(self.slack, solution)

    def fallback(self, previous_plan: np.ndarray, u_prev: float) -> np.ndarray:
        """The shifted previous plan, clipped to the rate and amplitude limits, for a step whose solve failed."""
        lim = self.limits
        plan = np.append(np.nan_to_num(previous_plan[1:]), 0.0)
        du_max = lim.du_dt_max * self.dt
        plan[0] = np.clip(plan[0], -du_max, du_max)
        plan[0] = np.clip(u_prev + plan[0], lim.u_min, lim.u_max) - u_prev
        return plan
