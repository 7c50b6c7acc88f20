"""The condensed QP of one DOE MPC step: its rows, its data (:class:`QpData`) and its cvxpy statement, in one place.

The step objective (paper eq. 17) is ``q_R |Y_ref - Y_R|^2 + r |dU|^2 - q_I |Y_I|^2`` plus the soft output limits'
cost ``rho (sum(s) + SLACK_CURVATURE sum_squares(s))``. :class:`QpData` states it numerically (the linear term, the
true objective, the slack cost); :func:`compile_problem` states the same QP once in cvxpy, with everything that
changes per step a :class:`cvxpy.Parameter`. A new cost term is added to both here.

The slack's L1 term is the exact penalty: no step that can keep the limits uses slack, and such steps are unchanged
by the small quadratic term (its gradient vanishes at ``s = 0``). A step that needs slack pays the marginal price
``rho (1 + 2e-6 s)`` instead of ``rho``, i.e. under 0.02 % more for ``s < 100`` kPa. The quadratic term makes the
Hessian in ``(dU, s)`` positive definite, so a dense active-set solver needs no proximal iterations.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import cvxpy as cp
import numpy as np

from ..maths.sensitivity import Predictions

__all__ = ["NO_OUTPUT_LIMIT", "SLACK_CURVATURE", "CompiledQp", "PredictionRows", "QpData", "compile_problem"]

#: Curvature of the slack cost relative to its exact L1 penalty ``rho`` (see the module docstring).
SLACK_CURVATURE = 1e-6
#: Distance (QP units, ``y_scale``) of the output bounds of a channel without output limits from its operating point:
#: far beyond any signal, finite for the solvers.
NO_OUTPUT_LIMIT = 1e6


@dataclass(frozen=True)
class PredictionRows:
    """Tracking and (unweighted) information rows of the condensed predictions, in QP units."""

    Phi_R: np.ndarray
    F_R: np.ndarray
    Phi_Z: np.ndarray  # (N, P, p, nu): relative, whitened sensitivities per step, parameter and output
    F_Z: np.ndarray  # (N, P, p, nx)
    off_Z: np.ndarray  # (N, P, p)
    tracking: np.ndarray  # q_R Phi_R' Phi_R

    @classmethod
    def from_predictions(cls, pred: Predictions, n_params: int, n_outputs: int, horizon: int, y_scale: np.ndarray,
                         whiten: np.ndarray, theta: np.ndarray, q_R: float) -> PredictionRows:
        """The rows of condensed predictions: outputs scaled by ``y_scale``, sensitivities relative (``theta``) and
        noise-whitened (``whiten``, per output)."""
        p, n_p, n = n_outputs, n_params, horizon
        scale = np.tile(1.0 / y_scale, n)[:, None]
        phi_r, f_r = pred.Phi[pred.rows(0)] * scale, pred.F[pred.rows(0)] * scale
        info = np.concatenate([pred.rows(1 + i).reshape(n, p) for i in range(n_p)], axis=1).ravel()

        def rows(mat: np.ndarray) -> np.ndarray:  # shaped (N, P, p, ..)
            blocks = mat[info].reshape(n, n_p, p, *mat.shape[1:])
            th = theta.reshape(1, n_p, 1, *([1] * (mat.ndim - 1)))
            return np.einsum("ab,kib...->kia...", whiten, blocks) * th

        with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused, in words, by r_min
            tracking = q_R * phi_r.T @ phi_r
        return cls(Phi_R=phi_r, F_R=f_r, Phi_Z=rows(pred.Phi), F_Z=rows(pred.F), off_Z=rows(pred.offset),
                   tracking=tracking)

    @cached_property
    def output_reach(self) -> np.ndarray:
        """``[G+, G-]``, the positive and negative parts of ``G = Phi_R T^-1``, the outputs' response to the
        commands relative to the previous one (``Phi_R dU = G (u - u_prev)``, ``T`` the cumulation of
        :class:`QpData`): over commands within ``[lo, hi]`` (per step and input) the predicted outputs rise by at
        most ``[G+, G-] @ [hi; lo]`` and fall by at most ``[G+, G-] @ [lo; hi]`` (the screen of the soft output
        limits, :meth:`DoeMpc._outputs_free <doe_mpc_cvx.control.controller.DoeMpc._outputs_free>`)."""
        m = self.Phi_R.shape[1] // self.off_Z.shape[0]
        g = self.Phi_R.copy()
        g[:, :-m] -= self.Phi_R[:, m:]  # T^-1 differences consecutive commands
        return np.hstack([np.maximum(g, 0.0), np.minimum(g, 0.0)])

    @cached_property
    def tracking_lambda_max(self) -> float:
        """The largest eigenvalue of :attr:`tracking` (the scale of ``r``'s floor), computed once per set of rows
        (a linear model's rows are those of the whole experiment); NaN where the term is not finite, which
        :func:`~doe_mpc_cvx.control.penalty.r_min` then refuses with its overflow error."""
        if not np.all(np.isfinite(self.tracking)):
            return float("nan")
        return float(np.linalg.eigvalsh(self.tracking)[-1])

    def predicted_information(self, state: np.ndarray, plan: np.ndarray) -> np.ndarray:
        """Relative FIM ``M_pred`` of the horizon for the augmented ``state`` and increments ``plan``."""
        z = self.F_Z @ state + self.Phi_Z @ plan + self.off_Z
        return np.einsum("kio,kjo->ij", z, z)

    def weighted(self, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The information rows ``Phi_I, F_I, offset_I`` weighted by ``W^(1/2)`` per step, flat, so that
        ``|Phi_I dU + F_I x + offset_I|^2 = tr(W M_pred)``."""
        lam, vec = np.linalg.eigh(weight)
        root = (vec * np.sqrt(np.clip(lam, 0.0, None))) @ vec.T

        def flat(blocks: np.ndarray) -> np.ndarray:  # root times each step's (P, p ...) block, one batched matmul
            weighted = root @ blocks.reshape(*blocks.shape[:2], -1)
            return weighted.reshape(-1, *blocks.shape[3:])

        return flat(self.Phi_Z), flat(self.F_Z), flat(self.off_Z)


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
    tangent: bool = False

    @classmethod
    def build(cls, rows: PredictionRows, weighted: tuple[np.ndarray, np.ndarray, np.ndarray], hessian: np.ndarray,
              n_inputs: int, horizon: int, q_R: float, q_I: float, r: float, rho: float, tangent: bool) -> QpData:
        """The step's QP from the prediction rows and their weighted information rows (:meth:`PredictionRows.weighted`
        at the criterion's weight)."""
        phi_i, f_i, off_i = weighted
        return cls(tangent=tangent, H=hessian, Phi_R=rows.Phi_R, F_R=rows.F_R, Phi_I=phi_i, F_I=f_i, offset_I=off_i,
                   T=_cumulation(horizon, n_inputs), q_R=q_R, w_I=q_I, r=r, rho=rho)

    def linear_term(self, state: np.ndarray, y_ref_dev: np.ndarray, plan: np.ndarray | None = None) -> np.ndarray:
        """``g`` for an augmented state and a reference (deviation, scaled units) over the horizon; with
        :attr:`tangent`, the information term is linearised at the increments ``plan`` (default zeros)."""
        e_r = self.F_R @ state - y_ref_dev
        psi = self.F_I @ state + self.offset_I
        if self.tangent and plan is not None:
            psi = psi + self.Phi_I @ plan
        tracking_t, information_t = self._gradient_rows
        return 2.0 * (tracking_t @ e_r - information_t @ psi)

    def step_maps(self, n_inputs: int) -> dict[str, np.ndarray]:
        """The step's Parameter values ``g``, ``y_free`` and ``u_prev`` as matrices of the step input
        ``[1; state; u_prev; e_R; plan (tangent only)]``, ``e_R = F_R state - y_ref_dev`` the free tracking error
        (``g`` is :meth:`linear_term`, in the same order of operations), from which the fast path maps a step into
        DAQP's data (:class:`~doe_mpc_cvx.control.fastqp.StepMap`)."""
        n_x, n_y, n_u, n_m = self.F_R.shape[1], self.F_R.shape[0], self.T.shape[0], n_inputs
        tracking_t, information_t = self._gradient_rows
        g = [-2.0 * information_t @ self.offset_I[:, None], -2.0 * information_t @ self.F_I, np.zeros((n_u, n_m)),
             2.0 * tracking_t]
        y_free = [np.zeros((n_y, 1)), self.F_R, np.zeros((n_y, n_m + n_y))]
        u_prev = [np.zeros((n_m, 1 + n_x)), np.eye(n_m), np.zeros((n_m, n_y))]
        if self.tangent:
            g.append(-2.0 * information_t @ self.Phi_I)
            y_free.append(np.zeros((n_y, n_u)))
            u_prev.append(np.zeros((n_m, n_u)))
        return {"g": np.hstack(g), "y_free": np.hstack(y_free), "u_prev": np.hstack(u_prev)}

    @cached_property
    def _gradient_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """``q_R Phi_R'`` and ``w_I Phi_I'`` of :meth:`linear_term`, formed once per QP (the same products)."""
        return self.q_R * self.Phi_R.T, self.w_I * self.Phi_I.T

    def objective(self, plan: np.ndarray, state: np.ndarray, y_ref_dev: np.ndarray) -> float:
        """The true (unconvexified) step objective (paper eq. 17) of the increments ``plan``, slack excluded:
        ``q_R |e_R|^2 + r |dU|^2 - w_I |z|^2``; the tangent method's iterations never increase it."""
        e_r = self.F_R @ state + self.Phi_R @ plan - y_ref_dev
        z = self.F_I @ state + self.offset_I + self.Phi_I @ plan
        return float(self.q_R * e_r @ e_r + self.r * plan @ plan - self.w_I * z @ z)

    def slack_cost(self, slack: np.ndarray | None) -> float:
        """The soft output limits' cost of a solution's slack (the module docstring's exact L1 penalty)."""
        if slack is None:
            return 0.0
        return float(self.rho * (np.sum(slack) + SLACK_CURVATURE * slack @ slack))


@lru_cache(maxsize=8)
def _cumulation(horizon: int, n_inputs: int) -> np.ndarray:
    """``T`` of :class:`QpData`: the commands ``u_prev + T dU`` over the horizon (read-only, shared)."""
    cumulation = np.kron(np.tril(np.ones((horizon, horizon))), np.eye(n_inputs))
    cumulation.flags.writeable = False
    return cumulation


@dataclass(frozen=True)
class CompiledQp:
    """The step's QP stated once in cvxpy: the problem, its two variables and its Parameters by name (``g``,
    ``u_prev``, ``y_free``, ``u_min``, ``u_max``, ``du_max``, ``y_lo``, ``y_hi``, the Hessian factor
    ``hessian_factor`` and the output response ``Phi_R``).

    ``model_constant`` names the Parameters that depend on the model but not on the step (the Hessian factor and
    the output response where they do not change per step): the fast path folds them into its constant data
    (:class:`~doe_mpc_cvx.control.fastqp.FastQp` ``frozen``), and new values of them (a controller re-targeted to
    new parameter values) need only its :meth:`~doe_mpc_cvx.control.fastqp.FastQp.retarget`, not a new cvxpy
    compilation. ``layout`` names the problem's structure (what its expressions and constants depend on: the
    horizon, the numbers of inputs and outputs, the slack cost): problems of one layout differ only in Parameter
    values, so the fast path compiles each layout once (:class:`~doe_mpc_cvx.control.fastqp.FastQp` ``layout``).
    """

    problem: cp.Problem
    du: cp.Variable
    slack: cp.Variable | None
    parameters: dict[str, cp.Parameter]
    model_constant: tuple[str, ...]
    layout: tuple


def compile_problem(qp: QpData, horizon: int, n_inputs: int, n_outputs: int, u_min: np.ndarray, u_max: np.ndarray,
                    du_max: np.ndarray, hessian_varies: bool, response_varies: bool,
                    output_limits: bool = True) -> CompiledQp:
    """The DPP cvxpy problem of :class:`QpData`. DCP has no concave quadratic, so ``H`` enters through its Cholesky
    factor (``sum_squares(L' dU)``). The factor and ``Phi_R`` are Parameters: they change per step where
    ``hessian_varies`` and ``response_varies`` (a nonlinear model, re-linearised every step), else only with the
    model (:attr:`CompiledQp.model_constant`).

    Without ``output_limits`` the problem has neither the soft output limits nor their slack (``slack`` None): the
    same optimum at a step where no admissible plan reaches the output limits (the slack is then 0), in a QP of
    half the variables and rows."""
    n, m, p = horizon, n_inputs, n_outputs
    nu = n * m
    repeat = np.kron(np.ones((n, 1)), np.eye(m))  # one value per input -> every step
    du = cp.Variable(nu, name="du")
    par = {
        "g": cp.Parameter(nu, name="g"),
        "u_prev": cp.Parameter(m, name="u_prev"),
        "u_min": cp.Parameter(m, value=u_min, name="u_min"),
        "u_max": cp.Parameter(m, value=u_max, name="u_max"),
        "du_max": cp.Parameter(m, nonneg=True, value=du_max, name="du_max"),
    }
    factor = par["hessian_factor"] = cp.Parameter((nu, nu), name="hessian_factor", value=np.linalg.cholesky(qp.H).T)
    objective = cp.sum_squares(factor @ du) + par["g"] @ du
    u_cmd = repeat @ par["u_prev"] + qp.T @ du
    constraints = [
        cp.abs(du) <= repeat @ par["du_max"],
        u_cmd >= repeat @ par["u_min"],
        u_cmd <= repeat @ par["u_max"],
    ]
    slack = None
    if output_limits:
        slack = cp.Variable(n * p, nonneg=True, name="slack")
        par |= {name: cp.Parameter(n * p, name=name) for name in ("y_free", "y_lo", "y_hi")}
        phi_r = par["Phi_R"] = cp.Parameter(qp.Phi_R.shape, name="Phi_R", value=qp.Phi_R)
        objective = objective + qp.rho * (cp.sum(slack) + SLACK_CURVATURE * cp.sum_squares(slack))
        y_pred = par["y_free"] + phi_r @ du
        constraints += [y_pred >= par["y_lo"] - slack, y_pred <= par["y_hi"] + slack]
    model_constant = tuple(name for name, varies in (("hessian_factor", hessian_varies), ("Phi_R", response_varies))
                           if not varies and name in par)
    layout = ("compile_problem", n, m, p, float(qp.rho), SLACK_CURVATURE, output_limits)
    return CompiledQp(cp.Problem(cp.Minimize(objective), constraints), du, slack, par, model_constant, layout)
