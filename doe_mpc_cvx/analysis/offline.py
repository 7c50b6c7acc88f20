"""The offline optimum: the best experiment over the whole horizon, by a sequence of convex QPs (majorise-minimise).

Problem
-------
Over the whole experiment of ``N`` samples, in the units and weights of
:class:`~doe_mpc_cvx.control.controller.DoeMpc` (tracking rows in ``y_scale`` units, information rows the relative,
noise-whitened sensitivities ``theta_i S^-1 psi_i`` with ``S S' = Sigma``, by default one ``y_scale`` unit):

    J(u) = q_R sum_k |(y_k - ref_k) / y_scale|^2 + r sum_k |u_k - u_{k-1}|^2
           - q_I sum_k sum_i w_i |theta_i S^-1 psi_ik|^2,                                              (O1)

with ``u_{-1} = u0`` the steady operating point, ``w_i`` the trace criterion's weights (ones by default) and the
information term ``q_I tr(W M)`` of eq. (17) summed over the whole experiment. The bench limits (eq. 23) are hard
constraints: ``u_min <= u_k + d_k <= u_max`` for the applied input, ``|u_k - u_{k-1}| <= du_dt_max dt`` for the
command and, unlike the online design's soft limits, ``y_min <= y_k <= y_max`` for every output limit given. ``d``
is a disturbance known in advance (an oracle): the result is a reference, not something an online controller can
achieve.

Method
------
For a linear model, outputs and sensitivities are affine in the input (the ZOH dynamics of eqs. 7a-7d), so the
tracking and move terms of (O1) are convex and the information term is concave. Its tangent at the iterate ``u^j``
(``z = theta S^-1 psi`` stacked over samples and parameters)

    -q_I |z(u)|^2 <= -q_I |z(u^j)|^2 - 2 q_I z(u^j)' (z(u) - z(u^j))                                   (O2)

majorises ``J``: with it in place of the concave term the QP's minimiser ``u^{j+1}`` has ``J(u^{j+1}) <= J(u^j)``
(the convex-concave procedure). The iteration stops when ``J`` improves by less than ``tol`` relative and is run
from several starts (the benchmark, triangle waves at the rate limit, whatever the caller adds); the best fixed
point is kept. A start need not be admissible (the first QP's solution is). The fixed points are local: with
little move penalty the optimal inputs are bang-bang in the rate and the switching pattern depends on the start; a
path of larger move penalties first (``r_homotopy``) tends to lead to better ones.

Sparse formulation: the states ``x`` and sensitivity states ``xi_i`` of every sample are variables, the exact ZOH
dynamics equality constraints (eqs. 7a, 7c) and the outputs and sensitivities linear maps of them (7b, 7d): ``N (m
+ n (1 + P))`` variables in a banded structure instead of the condensed form's dense ``N x N`` Hessian. States are
scaled by their excursion over a ramp across the input range. The tangent's coefficients and the weights are cvxpy
Parameters, so the problem (DPP, checked) is compiled once for every iteration, start and weight of a front. The
limits are tightened by :data:`LIMIT_MARGIN` of their range (a one-sided output limit: of one ``y_scale`` unit), so
that the interior-point solution, projected exactly on the input limits, keeps every limit.

Epsilon-constraint form
-----------------------
A front is also traced with the tracking as a constraint instead of a weight:

    minimise r sum_k |u_k - u_{k-1}|^2 - q_I sum_k sum_i w_i |z_ik|^2
    subject to sum_k |(y_k - ref_k) / y_scale|^2 <= N p eps^2 and the limits of (O1),                  (O3)

the most information at a tracking RMSE (over all ``p`` outputs, ``y_scale`` units) of at most ``eps``. The same
tangent (O2) makes every step convex, so the iteration is again monotone (with ``r = 0``, in the information). The
budget is a Parameter, so one compilation serves every ``eps`` of a front; a start need not satisfy it. A fixed
point of (O1) with tracking ``T`` is one of (O3) at ``N p eps^2 = T`` with the same ``q_I`` and ``r`` (its
budget's multiplier is ``q_R``).

D-optimal design
----------------
For several parameters the D-criterion replaces the information term by ``q_I log det M(u)``, ``M = sum_k z_k
z_k'`` (P x P). It is not concave in ``u`` and its tangent is no majoriser; an outer iteration fixes ``W_j =
M(u^j)^{-1}`` and runs (O2) of the trace criterion ``q_I tr(W_j M(u))`` to its fixed point ``u^{j+1}``. Since

    d/du log det M(u) = tr(M(u)^{-1} dM/du),                                                           (O4)

a fixed point of the outer iteration is a stationary point of the D-criterion. The outer iteration need not be
monotone: the iterate with the best exact criterion is kept, and it stops when that improves by less than ``tol``.

The reported Fisher information is recomputed from the applied input with the exact sensitivity model
(:func:`~doe_mpc_cvx.maths.sensitivity.fisher_information`), never taken from the QP.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from ..control.closed_loop import InputStep, benchmark_reference
from ..control.result import Channels
from ..errors import ControllerError, NotDppError, SignalError
from ..maths.sensitivity import DiscreteSensitivityModel, discretise, fisher_information, noise_whitener, sample_time
from ..maths.signals import hold_last, polarization_curve
from ..models import CathodeModel, Limits, LinearGreyBoxModel

if TYPE_CHECKING:
    import cvxpy as cp

__all__ = [
    "LIMIT_MARGIN",
    "START_REVERSALS",
    "MajoriserQp",
    "OfflineDesign",
    "OfflineProblem",
    "d_optimal",
    "default_starts",
    "interpolate_front",
    "offline_front",
    "offline_optimum",
    "pareto_envelope",
    "triangle_wave",
]

#: Every limit of the QP is tightened by this fraction of its range (rate: of the largest step), so that the
#: solver's feasibility tolerance (about 1e-8 relative) never makes the returned input violate a limit.
LIMIT_MARGIN = 1e-7
#: Clarabel's settings for the offline QPs: tight enough that the majorise-minimise iteration is monotone to
#: round-off (a loose solve can move ``J`` up by its own tolerance).
OFFLINE_CLARABEL = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "max_iter": 200}
#: A rise of ``J`` by this much (relative) is the solver's round-off at a fixed point, not a failed step.
ROUNDOFF = 1e-9
#: The next tries after Clarabel stopped short of those (``InsufficientProgress`` or ``NumericalError`` on a
#: degenerate step of (O3), a linear program when ``r = 0`` and the budget is inactive): looser, taking the last
#: iterate, then also without equilibration. :func:`majorise_minimise` takes such a solution only if it keeps every
#: limit and the budget and does not raise ``J``.
_RELAXED = {"tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8, "tol_feas": 1e-9, "max_iter": 400, "accept_unknown": True}
RELAXED_CLARABEL = (_RELAXED, {**_RELAXED, "equilibrate_enable": False})
#: Default reversals of the triangle-wave starts of :func:`default_starts` (one reversal never won a front point).
START_REVERSALS = (2, 3, 4, 5, 6)


@dataclass(frozen=True)
class OfflineProblem:
    """The data of (O1): model, reference, limits, disturbance and scales, resolved for ``n_steps`` samples.

    Build it with :meth:`build`; :class:`MajoriserQp` compiles its QP and :meth:`evaluate` gives the exact terms of
    (O1) for an input.
    """

    disc: DiscreteSensitivityModel
    reference: np.ndarray  # (N, p) absolute reference of y_1 .. y_N
    limits: Limits
    disturbance: np.ndarray  # (N, m) known input disturbance d
    y_scale: np.ndarray  # (p,)
    whitener: np.ndarray  # (p, p) S^-1
    weights: np.ndarray  # (P,) trace-criterion weights
    dt: float

    @classmethod
    def build(
        cls, model: LinearGreyBoxModel, param: str | Sequence[str], *, reference: np.ndarray | None = None,
        n_steps: int | None = None, limits: Limits | None = None, sigma: float | Sequence[float] | None = None,
        y_scale: float | Sequence[float] | None = None, dt: float | None = None,
        disturbance: InputStep | np.ndarray | None = None, weights: Sequence[float] | None = None,
    ) -> OfflineProblem:
        """The problem of :func:`offline_optimum` with its defaults resolved and its shapes checked.

        Parameters
        ----------
        model, param
            As in :func:`offline_optimum`.
        reference
            Absolute output reference of samples ``1 .. N``, (N,) or (N, p); default (one output): the benchmark's
            pressure response.
        n_steps
            Experiment length (default the reference's; a shorter reference holds its last value).
        limits, sigma, y_scale, dt
            As in :class:`~doe_mpc_cvx.control.controller.DoeMpc`: default the model's limits, one ``y_scale``
            unit of noise, the model's ``output_scale`` and sample time.
        disturbance
            An :class:`~doe_mpc_cvx.control.closed_loop.InputStep` (or an (N, m) array) added to the command, known
            in advance; the applied input ``u_cmd + d`` must stay within the amplitude limits.
        weights
            Per-parameter weights of the trace criterion (default ones); not with the D-criterion, which is
            invariant to them.
        """
        step = sample_time(model, dt)
        disc = discretise(model, param, step)
        m, p, n_par = disc.n_inputs, disc.n_outputs, len(disc.params)
        if reference is None:
            if p != 1:
                raise SignalError(f"the model has {p} outputs: give a reference of shape (N, {p})")
            reference = benchmark_reference(model, step)
        ref = np.asarray(reference, dtype=float)
        ref = ref.reshape(-1, 1) if ref.ndim == 1 and p == 1 else ref
        if ref.ndim != 2 or ref.shape[1] != p or not np.all(np.isfinite(ref)):
            raise SignalError(f"reference has shape {np.shape(reference)}; expected finite (N,) or (N, {p})")
        n = ref.shape[0] if n_steps is None else int(n_steps)
        if n < 2:
            raise SignalError(f"n_steps = {n_steps} must be at least 2 samples")
        from ..control.controller import (  # lazy: the controller module loads cvxpy; only when a design is solved
            _default_limits,
            _per_output,
        )

        lim = limits or _default_limits(model, m, p)
        scale = _per_output(getattr(model, "output_scale", 1.0) if y_scale is None else y_scale, p, "y_scale")
        whitener = noise_whitener(scale if sigma is None else sigma, p)
        w = np.ones(n_par) if weights is None else np.asarray(weights, dtype=float)
        if w.shape != (n_par,) or np.any(w < 0) or not np.all(np.isfinite(w)):
            raise ControllerError(f"weights = {weights!r}: give one finite weight >= 0 per parameter {disc.params}")
        if disturbance is None:
            d = np.zeros((n, m))
        elif isinstance(disturbance, InputStep):
            d = np.repeat(disturbance.values(n, step)[:, None], m, axis=1)
        else:
            d = np.asarray(disturbance, dtype=float).reshape(n, m)
        return cls(disc, hold_last(ref, n), lim, d, scale, whitener, w, step)

    @property
    def n_steps(self) -> int:
        return self.reference.shape[0]

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``u_min, u_max`` (per input) and the largest step ``du_dt_max dt`` of the command."""
        u_min, u_max, rate = self.limits.inputs(self.disc.n_inputs)
        return u_min, u_max, rate * self.dt

    def respond(self, u_applied: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact outputs (N, p) and relative whitened sensitivities ``z`` (N, P, p) of an applied input."""
        y, psi = self.disc.simulate(np.asarray(u_applied, dtype=float).reshape(self.n_steps, -1))
        return y, np.einsum("ab,kib->kia", self.whitener, psi) * self.disc.theta[None, :, None]

    def evaluate(self, u_cmd: np.ndarray, weight: np.ndarray | None = None) -> tuple[float, float, float]:
        """The three terms of (O1) for a command: tracking, moves and information ``sum w |z|^2``, unweighted;
        with a (P, P) ``weight`` matrix ``W`` the information is ``tr(W M)`` (the inner criterion of (O4))."""
        u_cmd = np.asarray(u_cmd, dtype=float).reshape(self.n_steps, -1)
        y, z = self.respond(u_cmd + self.disturbance)
        tracking = float(np.sum(((y - self.reference) / self.y_scale) ** 2))
        moves = float(np.sum(np.diff(np.vstack([self.disc.u0, u_cmd]), axis=0) ** 2))
        if weight is None:
            info = float(np.einsum("i,kio,kio->", self.weights, z, z))
        else:
            info = float(np.einsum("ij,kio,kjo->", weight, z, z))
        return tracking, moves, info

    def information_matrix(self, u_cmd: np.ndarray) -> np.ndarray:
        """The exact relative, whitened information ``M = sum_k z_k z_k'`` (P, P) of a command."""
        _, z = self.respond(np.asarray(u_cmd, dtype=float).reshape(self.n_steps, -1) + self.disturbance)
        return np.einsum("kio,kjo->ij", z, z)

    def rmse(self, u_cmd: np.ndarray) -> float:
        """The tracking RMSE of a command over all outputs, in ``y_scale`` units (the measure of (O3))."""
        tracking, _, _ = self.evaluate(u_cmd)
        return float(np.sqrt(tracking / self.reference.size))

    def project(self, u_cmd: np.ndarray) -> np.ndarray:
        """The command clipped, sample by sample, to the rate limit and to the amplitude limits of ``u + d``.

        A no-op for an admissible command; for the QP's solution it removes the solver's round-off.
        """
        u_min, u_max, step = self.input_bounds()
        out = np.asarray(u_cmd, dtype=float).reshape(self.n_steps, -1).copy()
        previous = self.disc.u0.astype(float)
        for k in range(self.n_steps):
            out[k] = np.minimum(np.maximum(out[k], previous - step), previous + step)
            out[k] = np.minimum(np.maximum(out[k], u_min - self.disturbance[k]), u_max - self.disturbance[k])
            previous = out[k]
        return out

    def violation(self, u_cmd: np.ndarray) -> dict[str, float]:
        """Largest violation of each limit by a command (0 where it holds): ``amplitude``, ``rate`` (input units)
        and ``output`` (output units, exact response)."""
        u_min, u_max, step = self.input_bounds()
        u_cmd = np.asarray(u_cmd, dtype=float).reshape(self.n_steps, -1)
        applied = u_cmd + self.disturbance
        moves = np.abs(np.diff(np.vstack([self.disc.u0, u_cmd]), axis=0))
        y, _ = self.respond(applied)
        y_min, y_max = self.limits.outputs(self.disc.n_outputs)
        return {
            "amplitude": float(max(0.0, (u_min - applied).max(), (applied - u_max).max())),
            "rate": float(max(0.0, (moves - step).max())),
            "output": float(max(0.0, (y_min - y).max(), (y - y_max).max())),
        }


class MajoriserQp:
    """The convex QP of one majorise-minimise step of (O1), sparse in states, compiled once (module docstring).

    ``minimise q_R |(y - ref) / y_scale|^2 + r |Delta u|^2 + c' z`` subject to the ZOH dynamics and the hard
    limits, with ``c = -2 q_I w z(u^j)`` the tangent (O2) at the current iterate. With ``epsilon`` it also has the
    budget of (O3), ``|(y - ref) / y_scale|^2 <= budget`` (a Parameter; the form (O3) sets ``q_R = 0``); without,
    it is exactly the QP of (O1).
    """

    def __init__(self, problem: OfflineProblem, epsilon: bool = False) -> None:
        import cvxpy as cp  # lazy: a second of import; reading a cached front or envelope needs no QP

        self.problem = problem
        self.epsilon = epsilon
        self.relaxed = False  # whether the last solve needed RELAXED_CLARABEL
        self._tracking_qp: MajoriserQp | None = None
        disc, n = problem.disc, problem.n_steps
        ns, m, p, n_par = disc.n_states, disc.n_inputs, disc.n_outputs, len(disc.params)
        x_scale, xi_scale = _state_scales(problem)
        u0 = disc.u0
        u_min, u_max, step = problem.input_bounds()
        y_min, y_max = problem.limits.outputs(p)
        u_pad = LIMIT_MARGIN * (u_max - u_min)
        y_span = y_max - y_min  # inf where an output has a limit on one side only, or none
        y_pad = LIMIT_MARGIN * np.where(np.isfinite(y_span), y_span, problem.y_scale)
        self.u = cp.Variable((n, m), name="u_cmd")
        self.x = cp.Variable((n, ns), name="x")  # scaled states x_1 .. x_N
        self.xi = [cp.Variable((n, ns), name=f"xi_{name}") for name in disc.params]
        self.q_R = cp.Parameter(nonneg=True, name="q_R", value=1.0)
        self.r = cp.Parameter(nonneg=True, name="r", value=0.0)
        self.tangent = [cp.Parameter((n, p), name=f"tangent_{name}", value=np.zeros((n, p))) for name in disc.params]
        u_dev = self.u + (problem.disturbance - u0)  # applied deviation
        a_hat = disc.Ad * x_scale[None, :] / x_scale[:, None]
        b_hat = disc.Bd / x_scale[:, None]
        constraints = [self.x[0] == u_dev[0] @ b_hat.T,
                       self.x[1:] == self.x[:-1] @ a_hat.T + u_dev[1:] @ b_hat.T]
        z_rows = []
        for i in range(n_par):
            s = xi_scale[i]
            a_th = disc.Ad_th[i] * x_scale[None, :] / s[:, None]
            a_xi = disc.Ad * s[None, :] / s[:, None]
            b_th = disc.Bd_th[i] / s[:, None]
            xi = self.xi[i]
            constraints += [xi[0] == u_dev[0] @ b_th.T,
                            xi[1:] == self.x[:-1] @ a_th.T + xi[:-1] @ a_xi.T + u_dev[1:] @ b_th.T]
            gain = problem.whitener * disc.theta[i]
            z_x = gain @ disc.C_th[i] * x_scale[None, :]
            z_xi = gain @ disc.C * s[None, :]
            z_i = gain @ disc.psi0[i] + self.x @ z_x.T + xi @ z_xi.T  # z_i (N, p), eq. (7d)
            z_rows.append(z_i + u_dev @ (gain @ disc.D_th[i]).T if np.any(disc.D_th[i]) else z_i)  # feedthrough
        self.z = z_rows
        y_dev = self.x @ (disc.C * x_scale[None, :]).T  # y - y0, eq. (7b)
        if np.any(disc.D):
            y_dev = y_dev + u_dev @ disc.D.T  # the sample sees the input held before it
        error = (y_dev - (problem.reference - disc.y0)) / problem.y_scale[None, :]
        moves = cp.vstack([self.u[:1] - u0[None, :], self.u[1:] - self.u[:-1]])
        constraints += [
            self.u + problem.disturbance >= u_min + u_pad, self.u + problem.disturbance <= u_max - u_pad,
            cp.abs(moves) <= step * (1.0 - LIMIT_MARGIN),
            *_output_limits(y_dev, y_min - disc.y0 + y_pad, y_max - disc.y0 - y_pad),
        ]
        self.budget = cp.Parameter(nonneg=True, name="budget", value=1.0) if epsilon else None
        if self.budget is not None:
            constraints.append(cp.sum_squares(error) <= self.budget)
        linear = sum(cp.sum(cp.multiply(c, z)) for c, z in zip(self.tangent, z_rows, strict=True))
        objective = self.q_R * cp.sum_squares(error) + self.r * cp.sum_squares(moves) + linear
        self.qp = cp.Problem(cp.Minimize(objective), constraints)
        if not self.qp.is_dpp():
            raise NotDppError("the offline QP is not DPP: it would be recompiled at every iteration")

    def solve(self, q_R: float, r: float, tangent: np.ndarray, max_rmse: float | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """Minimise the QP for the tangent coefficients ``tangent`` (N, P, p), within the RMSE budget ``max_rmse``
        (``y_scale`` units; only for an ``epsilon`` QP, and required there); the command (N, m) and the QP's own
        prediction of ``z`` (N, P, p).

        The budget is tightened by :data:`LIMIT_MARGIN`, like the limits, so the exact RMSE of the returned
        command stays below ``max_rmse``. An infeasible budget raises ControllerError with the smallest reachable
        RMSE (:meth:`smallest_rmse`).
        """
        import cvxpy as cp  # lazy: see __init__

        if self.epsilon != (max_rmse is not None):
            raise ControllerError("max_rmse is the budget of the epsilon form: give it to (only to) a "
                                  "MajoriserQp(problem, epsilon=True)")
        self.q_R.value = float(q_R)
        self.r.value = float(r)
        if self.budget is not None and max_rmse is not None:
            self.budget.value = self.problem.reference.size * (max_rmse * (1.0 - LIMIT_MARGIN)) ** 2
        for i, par in enumerate(self.tangent):
            par.value = tangent[:, i]
        with warnings.catch_warnings():  # "solution may be inaccurate": J is recomputed exactly and must decrease
            warnings.simplefilter("ignore", UserWarning)
            for attempt, settings in enumerate((OFFLINE_CLARABEL, *RELAXED_CLARABEL)):
                self.relaxed = attempt > 0
                try:
                    self.qp.solve(solver=cp.CLARABEL, **settings)
                    break
                except cp.error.SolverError as exc:
                    if attempt == len(RELAXED_CLARABEL):
                        raise ControllerError(f"Clarabel failed on the offline QP, also at relaxed settings: "
                                              f"{exc}") from exc
        if self.epsilon and self.qp.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            smallest = self.smallest_rmse()
            raise ControllerError(f"max_rmse = {max_rmse:g} is not reachable: the tracking RMSE (y_scale units) "
                                  f"of an admissible input is at least {smallest:.6g} (the pure tracking optimum); "
                                  f"give max_rmse > {smallest:.6g}")
        if self.qp.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self.u.value is None:
            raise ControllerError(f"the offline QP ended with status {self.qp.status}: the limits may leave no "
                                  "admissible input (check limits.y_min/y_max against the operating point)")
        z = np.stack([np.asarray(zi.value) for zi in self.z], axis=1)
        return np.asarray(self.u.value), z

    def smallest_rmse(self) -> float:
        """The smallest tracking RMSE (``y_scale`` units) of an admissible input: the pure tracking optimum of
        (O1) (``q_I = r = 0``), the lower end of the budgets (O3) can be given. Compiles a QP without the budget
        the first time."""
        if self._tracking_qp is None:
            self._tracking_qp = MajoriserQp(self.problem)
        n, n_par, p = self.problem.n_steps, len(self.problem.disc.params), self.problem.disc.n_outputs
        u_cmd, _ = self._tracking_qp.solve(1.0, 0.0, np.zeros((n, n_par, p)))
        return self.problem.rmse(self.problem.project(u_cmd))


@dataclass(frozen=True)
class OfflineDesign:
    """The offline optimum of (O1) found by majorise-minimise from the best of several starts.

    Attributes
    ----------
    u, u_cmd
        Applied input ``u_cmd + d`` (within every limit) and the command, (N, m), or (N,) for one input.
    fisher
        Exact Fisher information of ``u`` (:func:`~doe_mpc_cvx.maths.sensitivity.fisher_information`, sigma = 1 output
        unit, as ``ClosedLoopResult.fisher``); several parameters: ``sum_i w_i theta_i^2 FIM_ii``.
    fim
        The exact (absolute) Fisher-information matrix (P, P) of ``u`` at sigma = 1 output unit.
    predicted_fim, relative_fim
        The relative, whitened information ``M = sum_k z_k z_k'`` predicted by the last QP, and the same recomputed
        exactly from ``u`` (the matrix of the D-criterion and of :attr:`logdet`).
    y
        Exact outputs (N, p) of ``u``.
    tracking_rmse, tracking_rmse_scaled
        Tracking RMSE per output in output units, and over all outputs in ``y_scale`` units.
    objective
        ``J`` of (O1) or (O3) after each iteration of the best start (non-increasing); for the D-criterion ``J_D``
        (information term ``q_I log det M``) of each outer iterate.
    start, iterations, converged
        The start that gave the best fixed point, the QPs solved from it (every stage, every inner iteration of D)
        and whether its iteration stopped by ``tol`` rather than at ``max_iter``.
    max_rmse, criterion
        The budget of (O3) (None for (O1)); ``"trace"`` or ``"D"``.
    starts
        Final ``J`` of every start tried.
    """

    param: tuple[str, ...]
    u: np.ndarray
    u_cmd: np.ndarray
    fisher: float
    fim: np.ndarray
    predicted_fim: np.ndarray
    relative_fim: np.ndarray
    y: np.ndarray
    tracking_rmse: np.ndarray
    tracking_rmse_scaled: float
    objective: tuple[float, ...]
    start: str
    iterations: int
    converged: bool
    max_rmse: float | None = None
    criterion: str = "trace"
    starts: Mapping[str, float] = field(default_factory=dict)

    @property
    def logdet(self) -> float:
        """``log det`` of the exact relative FIM :attr:`relative_fim` (the D-criterion; ``-inf`` if singular), as
        the several-parameter studies report it."""
        sign, value = np.linalg.slogdet(self.relative_fim)
        return float(value) if sign > 0 else -np.inf


def majorise_minimise(
    qp: MajoriserQp, start_cmd: np.ndarray, q_R: float, q_I: float, r: float, tol: float = 1e-7,
    max_iter: int = 200, *, max_rmse: float | None = None, weight: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, list[float], bool]:
    """Iterate (O2) from a command ``start_cmd`` (N, m) until ``J`` improves by less than ``tol`` relative.

    ``max_rmse`` makes it the form (O3) (``qp`` must be an epsilon QP; pass ``q_R = 0``); ``weight`` a (P, P)
    matrix ``W`` of the trace criterion ``tr(W M)`` (the inner iteration of (O4)) instead of the problem's
    per-parameter weights. Returns the last command, the QP's predicted ``z`` for it, ``J`` after each iteration
    and whether ``tol`` (not ``max_iter``) stopped it. With ``q_I = 0`` the first QP is already the optimum.
    """
    problem = qp.problem
    u_cmd = np.asarray(start_cmd, dtype=float).reshape(problem.n_steps, -1)
    _, z = problem.respond(u_cmd + problem.disturbance)
    history: list[float] = []
    converged = False
    for _ in range(max_iter):
        if weight is None:
            tangent = -2.0 * q_I * problem.weights[None, :, None] * z
        else:
            tangent = -2.0 * q_I * np.einsum("ij,kjo->kio", weight, z)
        candidate, z_next = qp.solve(q_R, r, tangent, max_rmse)
        candidate = problem.project(candidate)
        tracking, moves, info = problem.evaluate(candidate, weight)
        j = q_R * tracking + r * moves - q_I * info
        # a relaxed solve counts only if it keeps the output limits and the budget (the projection keeps the rest)
        rejected = qp.relaxed and not ((max_rmse is None or tracking <= problem.reference.size * max_rmse**2)
                                       and problem.violation(candidate)["output"] == 0.0)
        if rejected and not history:
            raise ControllerError("the first offline QP was solved only inaccurately, and its solution violates "
                                  "a limit or the budget: try another start")
        if history and (rejected or j - history[-1] > max(tol, ROUNDOFF) * max(abs(history[-1]), 1e-300)):
            break  # an inaccurate solve: keep the last iterate, not certified as a fixed point
        u_cmd, z_pred = candidate, z_next
        _, z = problem.respond(u_cmd + problem.disturbance)
        history.append(j)
        if q_I == 0 or (len(history) > 1 and history[-2] - history[-1] <= tol * max(abs(history[-1]), 1e-300)):
            converged = True
            break
    return u_cmd, z_pred, history, converged


def d_optimal(
    qp: MajoriserQp, start_cmd: np.ndarray, q_R: float, q_I: float, r: float, tol: float = 1e-7,
    max_iter: int = 200, *, max_rmse: float | None = None,
) -> tuple[np.ndarray, np.ndarray, list[float], bool, int]:
    """The outer iteration of (O4) from a command ``start_cmd``: ``W_j = M(u^j)^{-1}``, then
    :func:`majorise_minimise` of ``tr(W_j M)`` (same ``tol``, ``max_iter``, ``max_rmse``) from ``u^j``.

    ``J_D = q_R tracking + r moves - q_I log det M`` is evaluated exactly at every outer iterate; the best one is
    kept and the iteration stops when it improves ``J_D`` by less than ``tol`` (relative, at least absolute), or
    after ``max_iter`` outer iterations. Returns the best command, its QP's ``z``, ``J_D`` of every accepted
    iterate (decreasing), whether ``tol`` stopped it, and the QPs solved.
    """
    problem = qp.problem
    u_cmd = np.asarray(start_cmd, dtype=float).reshape(problem.n_steps, -1)
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    history: list[float] = []
    solves, converged = 0, False
    m = problem.information_matrix(u_cmd)
    for _ in range(max_iter):
        # W_j = M^-1, regularised by 1e-12 tr(M) / P: a start with (nearly) singular information still gives weights
        ridge = 1e-12 * max(float(np.trace(m)), 1e-300) / m.shape[0]
        u_cmd, z_pred, inner, _ = majorise_minimise(qp, u_cmd, q_R, q_I, r, tol, max_iter, max_rmse=max_rmse,
                                                    weight=np.linalg.inv(m + ridge * np.eye(m.shape[0])))
        solves += len(inner)
        tracking, moves, _ = problem.evaluate(u_cmd)
        m = problem.information_matrix(u_cmd)
        sign, logdet = np.linalg.slogdet(m)
        j_d = q_R * tracking + r * moves - q_I * (logdet if sign > 0 else -np.inf)
        converged = best is not None and not best[0] - j_d > tol * max(abs(best[0]), 1.0)
        if best is None or j_d < best[0]:
            best = (j_d, u_cmd, z_pred)
            history.append(j_d)
        if converged:
            break
    assert best is not None
    return best[1], best[2], history, converged, solves


def triangle_wave(n_steps: int, u0: float, limits: Limits, reversals: int, dt: float) -> np.ndarray:
    """A triangle at the rate limit from ``u0``: up to ``hi``, down to ``u_min``, ... with ``reversals`` turns.

    ``hi`` is chosen so that the ``reversals + 1`` legs fill the experiment (``(hi - u0) + reversals (hi - u_min)
    = n_steps r``), at most ``u_max``; after the last leg the input holds.
    """
    u_min, u_max = float(np.min(limits.u_min)), float(np.max(limits.u_max))
    step = float(np.min(limits.du_dt_max)) * dt
    hi = min(u_max, (n_steps * step + u0 + reversals * u_min) / (reversals + 1))
    hi = max(hi, u0)
    targets = [hi if j % 2 == 0 else u_min for j in range(reversals + 1)]
    out = np.empty(n_steps)
    level, leg = float(u0), 0
    for k in range(n_steps):
        if leg < len(targets) and abs(targets[leg] - level) <= 1e-12:
            leg += 1
        if leg < len(targets):
            level += float(np.clip(targets[leg] - level, -step, step))
        out[k] = level
    return out


def default_starts(model: LinearGreyBoxModel, n_steps: int, limits: Limits, dt: float | None = None,
                   reversals: Sequence[int] = START_REVERSALS,
                   benchmark: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The benchmark (cut or held to ``n_steps``) and triangle waves (:func:`triangle_wave`) as named starts;
    ``dt`` defaults to the model's sample time.

    For several inputs every input follows the same shape from its own ``u0`` and limits. ``benchmark`` defaults
    to the polarization curve (:func:`~doe_mpc_cvx.maths.signals.polarization_curve`) for the cathode, none otherwise.
    """
    dt = sample_time(model, dt)
    u0 = np.atleast_1d(model.operating_point().u0).astype(float)
    starts: dict[str, np.ndarray] = {}
    if benchmark is None and isinstance(model, CathodeModel):
        benchmark = polarization_curve(model, dt=dt)
    if benchmark is not None:
        starts["benchmark"] = hold_last(np.asarray(benchmark, dtype=float).reshape(-1, u0.size), n_steps)
    for k in reversals:
        wave = [triangle_wave(n_steps, float(u), Limits(lo, hi, rate), k, dt)
                for u, lo, hi, rate in zip(u0, *limits.inputs(u0.size), strict=True)]
        starts[f"triangle_{k}"] = np.stack(wave, axis=1)
    return starts


def offline_optimum(
    model: LinearGreyBoxModel,
    param: str | Sequence[str],
    q_R: float | None = None,
    q_I: float = 1.0,
    r: float = 0.0,
    *,
    max_rmse: float | None = None,
    criterion: str = "trace",
    starts: Mapping[str, np.ndarray] | None = None,
    r_homotopy: Sequence[float] = (),
    tol: float = 1e-7,
    max_iter: int = 200,
    qp: MajoriserQp | None = None,
    **experiment: Any,
) -> OfflineDesign:
    """The best experiment over the whole horizon for (O1) or (O3): the best fixed point of majorise-minimise from
    several starts, with exact information and tracking.

    The weighted form (O1) takes ``q_R``; the epsilon-constraint form (O3) takes ``max_rmse`` and refuses ``q_R``
    (it has no role there), so a call says which form it means.

    Parameters
    ----------
    model
        A linear grey-box model at the parameter values where the information is evaluated (a nonlinear one is
        refused: its outputs are not affine in the input).
    param
        Parameter name(s) whose (relative) information enters the criterion.
    q_R, q_I, r
        The weights of :class:`~doe_mpc_cvx.control.controller.DoeMpc`: tracking per (y_scale unit)^2 (weighted form
        only), information, and the move penalty per (input unit)^2, absolute (any ``r >= 0``). In (O3) only ``r /
        q_I`` matters.
    max_rmse
        The budget of (O3): tracking RMSE over all outputs in ``y_scale`` units (the measure of
        :attr:`OfflineDesign.tracking_rmse_scaled`), kept exactly; below the smallest reachable RMSE
        (:meth:`MajoriserQp.smallest_rmse`) a ControllerError.
    criterion
        ``"trace"``: ``sum_i w_i |z_i|^2`` (eq. 17's ``tr(W M)`` with diagonal ``W``); ``"D"``: ``log det M``, by the
        outer iteration of (O4).
    starts
        Named start commands (N,) or (N, m) (e.g. an online design's applied input minus ``d``); default
        :func:`default_starts`. They replace the default: add to it with ``{**default_starts(...), **extra}``. They
        need not be admissible, nor within the budget of (O3).
    r_homotopy
        Move penalties (units of ``r``) to pass through before ``r``: from every start the iteration runs with
        ``r_homotopy[0]``, from its fixed point with the next, ..., last with ``r``. It tends to reach a better fixed
        point of the problem's own ``r`` (module docstring), not guaranteed.
    tol, max_iter
        Stop when ``J`` improves by less than ``tol`` relative, or after ``max_iter`` QPs per start and stage (D:
        per inner iteration, and ``max_iter`` outer iterations); :attr:`OfflineDesign.converged` tells which.
    qp
        A compiled :class:`MajoriserQp` of the same problem, to reuse over a front: ``epsilon=True`` for (O3).
    **experiment
        The experiment, when ``qp`` is not given: the keywords of :meth:`OfflineProblem.build` (``reference``,
        ``n_steps``, ``limits``, ``sigma``, ``y_scale``, ``dt``, ``disturbance``, ``weights``).
    """
    if getattr(model, "is_nonlinear", False):
        raise ControllerError("offline_optimum needs a linear model: a nonlinear model's outputs are not affine "
                              "in the input; linearise it at its operating point first")
    epsilon = max_rmse is not None
    if epsilon and q_R is not None:
        raise ControllerError("q_R has no role with max_rmse: the tracking is the constraint of the epsilon form "
                              "(O3); leave q_R out, or leave out max_rmse for the weighted form (O1)")
    if not epsilon and q_R is None:
        raise ControllerError("give q_R (the weighted form O1) or max_rmse (the epsilon-constraint form O3)")
    q_track = 0.0 if q_R is None else q_R
    for name, value in (("q_R", q_track), ("q_I", q_I), ("r", r), *(("r_homotopy", v) for v in r_homotopy)):
        if not (np.isfinite(value) and value >= 0):
            raise ControllerError(f"{name} = {value!r} must be a finite number >= 0")
    if max_rmse is not None and not (np.isfinite(max_rmse) and max_rmse > 0):
        raise ControllerError(f"max_rmse = {max_rmse!r} must be a finite RMSE > 0 (y_scale units)")
    if q_track == 0 and q_I == 0 and r == 0:
        raise ControllerError(f"{'q_I and r are' if epsilon else 'q_R, q_I and r are all'} 0: the offline problem "
                              "has no objective")
    if criterion not in ("trace", "D"):
        raise ControllerError(f"criterion = {criterion!r}: the offline optimum offers 'trace' and 'D'")
    if criterion == "D" and experiment.get("weights") is not None:
        raise ControllerError("weights belong to the trace criterion; the D-criterion is invariant to them")
    if qp is None:
        qp = MajoriserQp(OfflineProblem.build(model, param, **experiment), epsilon=epsilon)
    elif experiment:
        raise ControllerError(f"{', '.join(sorted(experiment))}: the experiment is the one qp was built for; give "
                              "these to OfflineProblem.build, or leave out qp")
    elif qp.epsilon != epsilon:
        raise ControllerError(f"qp is {'an epsilon' if qp.epsilon else 'a weighted'} QP: build "
                              f"MajoriserQp(problem, epsilon={epsilon}) for {'max_rmse' if epsilon else 'q_R'}")
    problem = qp.problem
    named = dict(starts) if starts is not None else default_starts(model, problem.n_steps, problem.limits,
                                                                    problem.dt)
    if not named:
        raise SignalError("starts is empty: give at least one named start input")
    best: tuple[float, str, np.ndarray, np.ndarray, list[float], bool, int] | None = None
    finals: dict[str, float] = {}
    for name, start in named.items():
        u_cmd = hold_last(np.asarray(start, dtype=float).reshape(-1, problem.disc.n_inputs), problem.n_steps)
        solves = 0
        for r_stage in (*r_homotopy, r):  # the move-penalty path, then the problem's own r
            if criterion == "D":
                u_cmd, z_pred, history, converged, n_qp = d_optimal(qp, u_cmd, q_track, q_I, r_stage, tol,
                                                                    max_iter, max_rmse=max_rmse)
            else:
                u_cmd, z_pred, history, converged = majorise_minimise(qp, u_cmd, q_track, q_I, r_stage, tol,
                                                                      max_iter, max_rmse=max_rmse)
                n_qp = len(history)
            solves += n_qp
        finals[name] = history[-1]
        if best is None or history[-1] < best[0]:
            best = (history[-1], name, u_cmd, z_pred, history, converged, solves)
    assert best is not None
    _, name, u_cmd, z_pred, history, converged, solves = best
    params = problem.disc.params
    applied = u_cmd + problem.disturbance
    u_out = applied[:, 0] if applied.shape[1] == 1 else applied
    fim = np.atleast_2d(fisher_information(model, u_out, list(params), 1.0, dt=problem.dt))
    theta = problem.disc.theta
    fisher = float(fim[0, 0]) if len(params) == 1 else float(np.sum(problem.weights * theta**2 * np.diag(fim)))
    y, z = problem.respond(applied)
    err = y - problem.reference
    return OfflineDesign(
        param=params, u=u_out, u_cmd=u_cmd[:, 0] if u_cmd.shape[1] == 1 else u_cmd, fisher=fisher, fim=fim,
        predicted_fim=np.einsum("kio,kjo->ij", z_pred, z_pred), relative_fim=np.einsum("kio,kjo->ij", z, z), y=y,
        tracking_rmse=np.sqrt(np.mean(err**2, axis=0)),
        tracking_rmse_scaled=float(np.sqrt(np.mean((err / problem.y_scale) ** 2))),
        objective=tuple(history), start=name, iterations=solves, converged=converged, max_rmse=max_rmse,
        criterion=criterion, starts=finals,
    )


def offline_front(
    model: LinearGreyBoxModel,
    param: str,
    q_R: float | None = None,
    q_I: float | Sequence[float] = 1.0,
    r: float | Sequence[float] = 0.0,
    *,
    max_rmse: Sequence[float] | None = None,
    benchmark: np.ndarray | None = None,
    continuation: bool = True,
    **options: object,
) -> pd.DataFrame:
    """Offline optima over a grid (one compiled QP for all), one row per point.

    The weighted form (O1), ``q_R`` given: the grid ``q_I x r``. The epsilon form (O3), ``max_rmse`` given (a
    sequence of budgets, ``y_scale`` units): the grid ``max_rmse x r`` at one ``q_I``, every budget a value of the
    compiled QP's Parameter.

    Columns ``param, q_I, r``, ``tracking_rmse_<unit>`` (over all outputs in ``y / output_scale``, named as the
    slack column of :meth:`~doe_mpc_cvx.control.result.ClosedLoopResult.to_frame`: ``tracking_rmse_kpa`` for the
    cathode), ``fisher``, ``fisher_benchmark``, ``fisher_gain_pct`` (against ``benchmark`` under the same
    disturbance, clipped to the amplitude limits), ``start``, ``iterations``, ``converged`` and ``max_rmse`` (NaN
    in the weighted form). ``benchmark`` defaults to the cathode's polarization curve; any other model needs one
    that carries information about ``param``. With ``continuation`` the best input of the previous point (``q_I``
    or ``max_rmse`` outer, ``r`` inner) is an extra start of the next (in (O3) it lies within every larger
    budget). ``options`` are the other keywords of :func:`offline_optimum`.
    """
    if benchmark is None and not isinstance(model, CathodeModel):
        raise SignalError(f"offline_front compares with a benchmark experiment: give benchmark= (an input sequence "
                          f"for this {type(model).__name__}; only the cathode has a default, its polarization curve)")
    epsilon = max_rmse is not None
    q_I_grid = [float(q) for q in np.atleast_1d(q_I)]
    if epsilon and len(q_I_grid) != 1:
        raise ControllerError("with max_rmse the grid is max_rmse x r at one q_I: give a single q_I")
    build_keys = ("reference", "n_steps", "limits", "sigma", "y_scale", "dt", "disturbance", "weights")
    problem = OfflineProblem.build(model, param, **{k: options.pop(k) for k in build_keys if k in options})
    qp = MajoriserQp(problem, epsilon=epsilon)
    m = problem.disc.n_inputs
    bench = hold_last(np.asarray(polarization_curve(model, dt=problem.dt) if benchmark is None else benchmark,
                                   dtype=float).reshape(-1, m), problem.n_steps)
    u_min, u_max, _ = problem.input_bounds()
    bench_applied = np.clip(bench + problem.disturbance, u_min, u_max)
    fisher_bench = float(fisher_information(model, bench_applied[:, 0] if m == 1 else bench_applied, param, 1.0,
                                            dt=problem.dt))
    if not fisher_bench > 0:
        raise SignalError(f"the benchmark gives no information about {param} (Fisher information {fisher_bench:g}), "
                          "so no gain can be relative to it: give a benchmark= that excites the parameter")
    channels = Channels.of(model, m, problem.disc.n_outputs, problem.disc.params)
    base = dict(options.pop("starts", None) or default_starts(model, problem.n_steps, problem.limits, problem.dt))
    outer = [(q_I_grid[0], float(eps)) for eps in max_rmse] if max_rmse is not None else [
        (q, None) for q in q_I_grid]
    rows = []
    previous: np.ndarray | None = None
    for q_i, eps in outer:
        for r_j in np.atleast_1d(r):
            starts = base if previous is None or not continuation else {**base, "previous": previous}
            design = offline_optimum(model, param, q_R, q_i, float(r_j), max_rmse=eps, starts=starts, qp=qp,
                                     **options)  # type: ignore[arg-type]
            previous = design.u_cmd
            rmse = np.sqrt(np.mean(((design.y - problem.reference) / channels.output_scale) ** 2))
            rows.append({"param": param, "q_I": q_i, "r": float(r_j),
                         f"tracking_rmse_{channels.display_unit}": float(rmse), "fisher": design.fisher,
                         "fisher_benchmark": fisher_bench,
                         "fisher_gain_pct": 100.0 * (design.fisher / fisher_bench - 1.0),
                         "start": design.start, "iterations": design.iterations, "converged": design.converged,
                         "max_rmse": np.nan if eps is None else eps})
    return pd.DataFrame(rows)


def pareto_envelope(rmse: Sequence[float], gain: Sequence[float], column: str = "tracking_rmse_kpa"
                    ) -> pd.DataFrame:
    """The upper envelope of (tracking RMSE, gain) points: those no other point beats on both (lower or equal RMSE
    and higher gain), sorted by RMSE; columns ``column`` (the RMSE's, named after its unit as in
    :func:`offline_front`) and ``fisher_gain_pct``."""
    points = pd.DataFrame({column: np.asarray(rmse, float), "fisher_gain_pct": np.asarray(gain, float)})
    points = points.dropna().sort_values([column, "fisher_gain_pct"], ascending=[True, False])
    keep, best = [], -np.inf
    for index, gain_k in zip(points.index, points["fisher_gain_pct"], strict=True):
        if gain_k > best:
            keep.append(index)
            best = gain_k
    return points.loc[keep].reset_index(drop=True)


def interpolate_front(front: pd.DataFrame, rmse: float | Sequence[float], column: str = "tracking_rmse_kpa"
                      ) -> np.ndarray:
    """The envelope's gain at the given RMSE(s) (its column ``column``), linear between its points; NaN outside
    its RMSE range."""
    x = front[column].to_numpy()
    y = front["fisher_gain_pct"].to_numpy()
    at = np.atleast_1d(np.asarray(rmse, dtype=float))
    return np.where((at >= x[0]) & (at <= x[-1]), np.interp(at, x, y), np.nan)


def _state_scales(problem: OfflineProblem) -> tuple[np.ndarray, np.ndarray]:
    """Largest excursion of each state and sensitivity state (eqs. 7a, 7c) over a ramp across the input range and
    back (floored where a state does not move), so that the QP's variables are of order one."""
    disc = problem.disc
    u_min, u_max, step = problem.input_bounds()
    k = np.arange(1, problem.n_steps + 1)[:, None]
    up = np.clip(disc.u0 + step * k, u_min, u_max)
    down = np.clip(u_max - step * k, u_min, u_max)
    x = np.zeros(disc.n_states)
    xi = np.zeros((len(disc.params), disc.n_states))
    x_big, xi_big = np.zeros_like(x), np.zeros_like(xi)
    for uk in np.vstack([up, down])[: problem.n_steps] - disc.u0:
        xi = disc.Ad_th @ x + xi @ disc.Ad.T + disc.Bd_th @ uk
        x = disc.Ad @ x + disc.Bd @ uk
        x_big = np.maximum(x_big, np.abs(x))
        xi_big = np.maximum(xi_big, np.abs(xi))
    floor_x = max(x_big.max(), 1e-300)
    floor_xi = max(xi_big.max(), 1e-300)
    return (np.where(x_big > 1e-12 * floor_x, x_big, floor_x), np.where(xi_big > 1e-12 * floor_xi, xi_big, floor_xi))


def _output_limits(y_dev: cp.Expression, lower: np.ndarray, upper: np.ndarray) -> list[cp.Constraint]:
    """``lower <= y_dev <= upper`` (per output) on the outputs whose bound is finite: all of them, a selection of
    them, or none on a side where no output has a limit."""
    constraints = []
    for bound, below in ((lower, False), (upper, True)):
        finite = np.isfinite(bound)
        if not finite.any():
            continue
        rows, values = (y_dev, bound) if finite.all() else (y_dev[:, np.flatnonzero(finite)], bound[finite])
        constraints.append(rows <= values if below else rows >= values)
    return constraints
