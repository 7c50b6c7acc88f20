"""The optimal-design-of-experiments MPC: one convex QP per step (paper eqs. 17-23, extended to MIMO and P > 1).

The step objective (17) ``q_R |Y_ref - Y_R|^2 + r |dU|^2 - q_I |Y_I|^2`` has a concave information term. Two
ways make it one convex QP ``dU' H dU + g' dU`` (``convexify``, docs/method.md):

* ``"tangent"`` (default): the concave term is replaced by its tangent at the shifted previous plan (a majoriser);
  ``H = q_R Phi_R' Phi_R + r I`` is constant and positive definite for any ``r >= 0``, the information is in ``g``.
* ``"fold"`` (the paper's eq. 21): negative weights on the sensitivity rows of ``Q`` fold it into
  ``H = Phi' Q Phi + r I``, positive definite only for ``r > r_min``.

Several parameters: the information term is ``q_I tr(W M_pred(dU))``, ``M_pred`` the predicted Fisher information
of the horizon (relative, noise-whitened: ``theta_i theta_j sum psi_i' Sigma^-1 psi_j``) and ``W`` the criterion's
gradient (:mod:`~doe_mpc_cvx.control.criteria`) at ``M0 = prior I + M_so_far + M_pred(previous plan)``, so that
every step stays one convex QP. :class:`DoeMpc` puts together the pieces of this package (docs/architecture.md).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import replace
from functools import partial
from operator import attrgetter
from typing import TYPE_CHECKING, Any, NamedTuple

import cvxpy as cp
import numpy as np

from ..errors import (
    ControllerError,
    DoeMpcError,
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
from .backends import CLARABEL_OPTIONS, Backend, CvxpyBackend, DaqpBackend, write_values
from .criteria import CRITERIA, InformationCriterion, criterion_weight, lookup, prior_matrix
from .fastqp import DenseQp, FastQp
from .penalty import R_AUTO_FACTOR, R_AUTO_FLOOR, RMinFactor, choose_r, penalised_hessian, r_min
from .qp import NO_OUTPUT_LIMIT, SLACK_CURVATURE, CompiledQp, PredictionRows, QpData, compile_problem
from .safety import LimitGuard
from .session import ExperimentSession, Observer, PlanFrom, Retune
from .settings import BACKENDS, CONVEXIFY, OPTIONS, ControllerSettings
from .status import StepStatus

if TYPE_CHECKING:
    from .estimator import OutputDisturbanceFilter

__all__ = ["BACKENDS", "CLARABEL_OPTIONS", "CONVEXIFY", "CRITERIA", "HESSIAN_COND_WARN", "QP_COND_MAX",
           "R_AUTO_FACTOR", "R_AUTO_FLOOR", "SLACK_CURVATURE", "DoeMpc", "Limits", "MpcStep", "QpData",
           "RMinFactor", "StepStatus", "criterion_weight"]

#: The step status after which a fast-path step is re-solved by the cvxpy backend (:meth:`DoeMpc._iterate`).
FAST_PATH_RETRY = StepStatus("solver_error", "cycling")
#: How far inside the soft output limits (QP units, ``y_scale``) every admissible plan's predicted outputs must stay
#: for a step to be solved without them (:meth:`DoeMpc._outputs_free`): far above round-off.
OUTPUT_SCREEN_MARGIN = 1e-9
#: Exceptions of a solver call that end the step as a counted failure (the fallback move is applied and the
#: exception's type and text become the step's status detail) instead of ending the experiment: the solver's own
#: error and the numerical errors a solver binding raises (``ArithmeticError``, ``ValueError`` and numpy's
#: ``LinAlgError``). Anything else (``TypeError``, ``AttributeError``, ...) is a programming error and propagates, and
#: so is the package's own refusal (a :class:`~doe_mpc_cvx.errors.DoeMpcError`, such as a Parameter left without a
#: value), although :class:`~doe_mpc_cvx.errors.ControllerError` is also a ``ValueError``.
SOLVER_EXCEPTIONS = (cp.error.SolverError, ArithmeticError, ValueError)
#: :class:`~doe_mpc_cvx.errors.IllConditionedHessianWarning` is emitted when ``cond(H)`` exceeds this at
#: construction: ``lambda_min`` is computed only to about ``1e-16 cond`` relative, so above 1e10 the
#: positive-definiteness margin that ``r`` states is known to worse than 1e-6 (a few decades on, the Cholesky factor
#: of ``H`` fails), even where the solvers' moves still agree.
HESSIAN_COND_WARN = 1e10
#: A controller is refused (:class:`~doe_mpc_cvx.errors.IllConditionedQpError`) when the ratio between the largest
#: and the smallest curvature of its QP (the Hessian's eigenvalues and the slacks' ``SLACK_CURVATURE rho``) exceeds
#: this: beyond it DAQP returns plans far outside the limits under an optimal status and Clarabel reports the
#: bounded QP unbounded.
QP_COND_MAX = 1e14


class MpcStep(NamedTuple):
    """The outcome of one QP solve: the planned increments (flat, step-major), the command and the solver's word
    (immutable, a named tuple: made at every step).

    ``status`` is typed (``status.kind``, ``status.detail``; ``str(status)`` is the text a result records); ``ok``
    is ``status.ok``. ``slack_max`` is the plan's largest output-limit slack in the outputs' display units
    (``y / output_scale``: kPa for the cathode). ``r`` and ``r_min`` are the input penalty and its lower bound of
    this step (they change with ``W``).
    """

    du_plan: np.ndarray
    u_cmd: np.ndarray
    ok: bool
    status: StepStatus
    slack_max: float
    solve_time_s: float
    r: float = float("nan")
    r_min: float = float("nan")


class DoeMpc:
    """DOE MPC for one or several parameters of a (MIMO, possibly nonlinear) grey-box model (eqs. 17-22).

    The paper's single-parameter SISO controller is ``DoeMpc(model, param="V", q_R=..., q_I=..., r="auto",
    convexify="fold")``; the default ``convexify="tangent"`` reaches more information at the same tracking
    (docs/method.md).

    Parameters
    ----------
    model
        The controller's model at the current parameter guess.
    param
        Parameter name(s) whose information is maximised; default all of the model's.
    settings
        The model-independent options (:class:`~doe_mpc_cvx.control.settings.ControllerSettings`, which says what
        each means); default its defaults.
    sigma
        Output noise: a standard deviation (all outputs), one per output, or the covariance, in output units;
        default one ``y_scale`` unit per output (1 kPa for the cathode).
    limits
        Bench limits; default the model's ``default_limits()``.
    y_scale
        Output units per QP unit, per output; default the model's ``output_scale`` (1000 Pa: kPa).
    dt
        Sample time (s); default the model's own (``model.info.sample_time_s``: 0.1 s for the cathode, 1 s for
        the quadruple tank); a model without one needs it.
    weights
        Per-parameter weights of the trace criterion (default ones).
    prior
        Prior relative information added to ``M0`` for D, A, E: a number ``s`` means ``s I`` (1: each parameter
        known to +-100 % before the experiment, which keeps ``M0`` invertible at the start), or a (P, P) matrix,
        e.g. the information of the nominal experiment the design replaces, which linearises the criterion
        around the experiment's expected final information rather than its first samples.
    **options
        Any :class:`~doe_mpc_cvx.control.settings.ControllerSettings` option (``q_R=``, ``q_I=``, ``r=``,
        ``convexify=``, ...), replacing that of ``settings``. Each is also a read-only attribute (``ctrl.q_I``),
        except ``r``: :attr:`r` is the penalty the option chose.
    """

    def __init__(
        self,
        model: LinearGreyBoxModel,
        param: str | Sequence[str] | None = None,
        settings: ControllerSettings | None = None,
        *,
        sigma: float | Sequence[float] | np.ndarray | None = None,
        limits: Limits | None = None,
        y_scale: float | Sequence[float] | None = None,
        dt: float | None = None,
        weights: Sequence[float] | None = None,
        prior: float | np.ndarray = 1.0,
        **options: Any,
    ) -> None:
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise ControllerError(f"DoeMpc takes no option {', '.join(map(repr, unknown))}; its keywords are "
                                  f"{', '.join(OPTIONS)}, settings, sigma, limits, y_scale, dt, weights and prior")
        self.settings = s = (ControllerSettings(**options) if settings is None
                             else replace(settings, **options))
        self._criterion: InformationCriterion = lookup(s.criterion)
        self.param = param
        self.params: tuple[str, ...] = tuple(model.param_names) if param is None else (
            (param,) if isinstance(param, str) else tuple(param))
        self._dt_given = dt
        self.dt = sample_time(model, dt)
        self.nonlinear = isinstance(model, NonlinearModel) and model.is_nonlinear
        disc = discretise(model, self.params, dt)
        self._set_model(model, disc, limits or _default_limits(model, disc.n_inputs, disc.n_outputs),
                        (sigma, y_scale, weights, prior))
        self._check_sensitive()
        self._guard = LimitGuard(self.limits, self.n_inputs, self.dt)
        self._compile()
        self._reversal_plans = self._start_plans(s.reversal_starts, s.pulse_starts)

    def _set_model(self, model: LinearGreyBoxModel, disc: DiscreteSensitivityModel, limits: Limits,
                   noise: tuple | None) -> None:
        """Everything that depends on the model's parameter values: its discrete sensitivity model ``disc`` and its
        predictions, the initial ``W``, ``r_min``, ``r`` and ``H`` (checked), and the step's QP data. ``noise`` is
        ``(sigma, y_scale, weights, prior)`` (None: keep the current ones)."""
        s = self.settings
        self.model = model
        self.n_inputs, self.n_outputs = disc.n_inputs, disc.n_outputs
        self.limits = limits
        if noise is not None:
            self._set_noise_and_weights(*noise)
        # H changes with W under the fold, and with the linearisation (nonlinear)
        self._hessian_varies = self.nonlinear or (self._criterion.varies and s.convexify == "fold")
        # the step's QP is the same at every step: the fast path maps a step's input into DAQP's data directly
        self._qp_constant = not (self._hessian_varies or self._criterion.varies)
        self._fast_path_retries = 0
        self._y_point = disc.y0
        self._set_predictions(disc)
        # initial W at the steady operating point, no information so far and a zero plan
        self._weight = self._weight_at(np.zeros(self._augmented.A.shape[0]), None, np.zeros(self.n_vars))
        weighted = self._rows.weighted(self._weight)
        self._set_penalty(weighted[0], strict=True)
        if self.hessian_eigenvalues[0] <= 0:
            raise HessianNotPositiveDefiniteError(self._r, self._r_min)
        self._check_conditioning(s.slack_penalty, weighted[0])
        if self.hessian_condition > HESSIAN_COND_WARN:
            warnings.warn(IllConditionedHessianWarning(self.hessian_condition, HESSIAN_COND_WARN, self._r,
                                                       self._r_min), stacklevel=3)
        self._qp = self._qp_data(weighted)

    def retarget(self, model: LinearGreyBoxModel) -> DoeMpc:
        """This controller on new parameter values of its model, in place and without a new cvxpy compilation;
        returns the controller.

        ``model`` must have the structure of :attr:`model` (same class, parameter names, inputs, outputs, states and
        sample time; e.g. ``ctrl.model.with_parameters(V=...)``, the adaptive design's re-estimate). Its steps are those
        of a new ``DoeMpc(model, ...)`` with the same arguments, built with the same checks and errors (the compiled
        problem takes new Parameter values, the fast path reduces its QP again); the limits, noise, weights and prior
        are kept.

        Raises
        ------
        ControllerError
            If ``model`` differs in structure (build a new ``DoeMpc`` then).
        """
        if (type(model) is not type(self.model) or tuple(model.param_names) != tuple(self.model.param_names)
                or sample_time(model, self._dt_given) != self.dt
                or (isinstance(model, NonlinearModel) and model.is_nonlinear) != self.nonlinear):
            raise ControllerError("retarget() takes the controller's model with new parameter values (same class, "
                                  "parameters and sample time); build a new DoeMpc for another model")
        disc, old = discretise(model, self.params, self._dt_given), self._disc
        if (disc.n_states, disc.n_inputs, disc.n_outputs) != (old.n_states, old.n_inputs, old.n_outputs):
            raise ControllerError("retarget() needs a model with the same states, inputs and outputs; build a new "
                                  "DoeMpc for another model")
        self._set_model(model, disc, self.limits, None)
        factor = self._step_hessian_factor()
        for compiled in (self._compiled, self._compiled_free):
            if compiled is not None:
                compiled.parameters["hessian_factor"].value = factor
        self._compiled.parameters["Phi_R"].value = self._qp.Phi_R
        self._step_values, self._pending, self._unwritten = {}, None, False
        write_values(self._compiled, self._output_bounds())
        if self._daqp is not None:  # the first start's QP reduced again, twins of it for the others
            for backends in self._daqp.values():
                backends[0].fast.retarget()
            self._daqp = {free: _starts(backends[0], len(backends)) for free, backends in self._daqp.items()}
            self._solved_on = None
        return self

    def _set_noise_and_weights(self, sigma: float | Sequence[float] | np.ndarray | None,
                               y_scale: float | Sequence[float] | None, weights: Sequence[float] | None,
                               prior: float | np.ndarray) -> None:
        """``y_scale``, ``sigma`` (and its whitener), the prior and the trace weights, checked against the model."""
        p = self.n_outputs
        self.y_scale = _per_output(y_scale if y_scale is not None else getattr(self.model, "output_scale", 1.0), p,
                                   "y_scale")
        # QP units (y_scale) to display units (the model's output_scale) of the output slack, per output; None: 1
        factor = self.y_scale / _per_output(getattr(self.model, "output_scale", 1.0), p, "output_scale")
        self._slack_to_display = None if np.all(factor == 1.0) else factor
        self.sigma = self.y_scale if sigma is None else sigma
        if np.ndim(self.sigma) == 0 and not (np.isfinite(self.sigma) and self.sigma > 0):
            raise ControllerError(f"sigma = {self.sigma!r} must be a positive noise standard deviation")
        self._whiten = noise_whitener(self.sigma, p)
        self.prior = prior_matrix(prior, len(self.params), self.criterion)
        self._trace_weights = None if weights is None else np.asarray(weights, dtype=float)
        if self._trace_weights is not None and (self._trace_weights.shape != (len(self.params),)
                                                or np.any(self._trace_weights < 0)):
            raise ControllerError(f"weights = {weights!r}: give one weight >= 0 per parameter {self.params}")

    def _compile(self) -> None:
        """The cvxpy problem, compiled once, and its output bounds; the fast path also compiles the problem without
        the soft output limits, which it solves at the steps where they cannot bind (:meth:`_outputs_free`). The
        backends of each are :meth:`_starts_of`."""
        s, guard = self.settings, self._guard
        problem = partial(compile_problem, self._qp, self.horizon, self.n_inputs, self.n_outputs, guard.u_min,
                          guard.u_max, guard.du_max, self._hessian_varies, self.nonlinear)
        self._compiled: CompiledQp = problem()
        if not self._compiled.problem.is_dpp():
            raise NotDppError("the DOE MPC problem is not DPP: it would be recompiled at every step")
        # this step's values of the Parameters that change per step, by name; every solve writes them all
        self._step_values: dict[str, np.ndarray] = {}
        self._pending: np.ndarray | None = None  # the plan the last fast solve was linearised at (_step_parameters)
        self._unwritten = False  # the last step's values are not yet in the Parameters (_write_step_values)
        write_values(self._compiled, self._output_bounds())
        self._cvxpy = CvxpyBackend(self._compiled, s.solver, s.time_limit_s)
        # the reach of the rate limit: a command k + 1 steps ahead is within (k + 1) du_max of the previous one
        self._reach = np.arange(1, self.horizon + 1)[:, None] * guard.du_max[None, :]
        self._screened = bool(np.all(np.isfinite(guard.u_max - guard.u_min)))
        self._compiled_free = problem(output_limits=False) if s.backend == "daqp" else None
        # the fast path's backends with (False) and without (True) the soft output limits, built when first needed
        self._daqp: dict[bool, list[Backend]] | None = {} if s.backend == "daqp" else None
        self._solved_on: list[Backend] | None = None  # the backends of the last step (fast_qp)

    def prepare(self) -> DoeMpc:
        """Build the fast path's solvers of both problems (with and without the soft output limits) now rather than
        at the first step that needs each, so that no step of an experiment pays for them; returns the controller.
        :meth:`start` calls it (a bench's commands are on time from the first); a simulation builds each solver
        when a step first needs it. A ``retune`` hook that builds a controller for a bench can call it there."""
        self._starts_of(False)
        self._starts_of(True)
        return self

    def _starts_of(self, free: bool) -> list[Backend]:
        """One backend per linearisation start (each start's active set stays close to its last one) for the problem
        with the soft output limits, or without them (``free``): the cvxpy backend, or fast-path backends built when
        first needed (a reduction of cvxpy's program each: a model whose output limits never bind needs one)."""
        if self._daqp is None:
            return [self._cvxpy] * (1 + len(self._reversal_plans))
        if free not in self._daqp:
            compiled = self._compiled_free if free else self._compiled
            self._daqp[free] = _starts(DaqpBackend(compiled, self.settings.time_limit_s), 1 + len(self._reversal_plans))
        return self._daqp[free]

    def _check_sensitive(self) -> None:
        """Refuse a designed parameter that no output depends on at the start, and that no input over the horizon
        can make one depend on: its information stays zero whatever the design."""
        pred = self._predictions
        for i, name in enumerate(self.params):
            if not np.any(pred.Phi[pred.rows(1 + i)]) and not np.any(self._disc.psi0[i]):
                raise ControllerError(f"the outputs do not depend on parameter {name!r} (its sensitivities are zero "
                                      f"at the start and over the horizon of {self.horizon} samples): design for "
                                      "another parameter, or check the model's equations and units")

    def _start_plans(self, reversals: int, pulses: tuple[float, ...]) -> list[np.ndarray]:
        """The tangent method's extra linearisation points, every input alike, each with its mirror: ``reversals``
        plans at the rate limit that reverse once, at times spread over the horizon, and for each rise time of
        ``pulses`` a pulse at the rate limit that returns to the previous command. None at ``q_I = 0``: without the
        information term every start's QP is the same."""
        move = self._guard.du_max
        if (reversals or pulses) and not np.all(np.isfinite(move)):
            raise ControllerError("reversal_starts and pulse_starts run at the rate limit: give every input a finite "
                                  "du_dt_max, or drop them")
        steps = np.arange(self.horizon)[:, None]
        plans = []
        for switch in np.linspace(0, self.horizon, reversals, endpoint=False).round().astype(int):
            plans.append(np.where(steps < switch, 1.0, -1.0) * move)
        for rise in pulses:
            k = round(rise / self.dt)
            if not 1 <= k <= self.horizon // 2:
                raise ControllerError(f"pulse_starts: a rise of {rise:g} is {k} samples of {self.dt:g}; a pulse "
                                      f"must rise for 1 to {self.horizon // 2} samples (half the horizon)")
            plans.append(np.where(steps < k, 1.0, np.where(steps < 2 * k, -1.0, 0.0)) * move)
        return [sign * plan.ravel() for plan in plans for sign in (1.0, -1.0)] if self.q_I > 0 else []

    # --- what users read ---------------------------------------------------------------------------------------
    @property
    def n_vars(self) -> int:
        """Number of decision increments ``N m``."""
        return self.horizon * self.n_inputs

    @property
    def r(self) -> float:
        """The input-increment penalty of the current step (under ``r="spectral"``: the largest eigenvalue of
        ``R``)."""
        return self._r

    @property
    def r_min(self) -> float:
        """The paper's bound ``r_min`` at the current ``W`` (and linearisation)."""
        return self._r_min

    @property
    def weight(self) -> np.ndarray:
        """The criterion's current weight ``W``."""
        return self._weight

    @property
    def hessian(self) -> np.ndarray:
        """The current QP Hessian ``H``."""
        return self._hessian

    @property
    def hessian_eigenvalues(self) -> np.ndarray:
        """The eigenvalues of :attr:`hessian`, ascending."""
        if self._hessian_eigenvalues is None:
            self._hessian_eigenvalues = np.linalg.eigvalsh(self._hessian)
        return self._hessian_eigenvalues

    @property
    def hessian_condition(self) -> float:
        """Condition number ``lambda_max(H) / lambda_min(H)`` of the current QP Hessian (2-norm)."""
        lam = self.hessian_eigenvalues
        return float(lam[-1] / lam[0])

    @property
    def hessian_varies(self) -> bool:
        """``H`` changes from step to step (a criterion whose ``W`` varies under the fold, or a nonlinear model)."""
        return self._hessian_varies

    @property
    def qp(self) -> QpData:
        """The current step's QP data."""
        return self._qp

    @property
    def disc(self) -> DiscreteSensitivityModel:
        """The discrete sensitivity model the predictions come from (re-linearised by :meth:`linearise`)."""
        return self._disc

    @property
    def augmented(self) -> AugmentedModel:
        """The augmented model of eq. (18) (its :meth:`~AugmentedModel.state` builds the state :meth:`solve`
        takes)."""
        return self._augmented

    @property
    def predictions(self) -> Predictions:
        """The condensed predictions over the horizon."""
        return self._predictions

    @property
    def problem(self) -> cp.Problem:
        """The cvxpy problem, compiled once; its Parameters hold the values of the last solve on either backend."""
        self._write_step_values()
        return self._compiled.problem

    @property
    def fast_qp(self) -> FastQp | None:
        """The fast path's :class:`~doe_mpc_cvx.control.fastqp.FastQp` of the main linearisation start that solved
        the last step (the problem with or without the soft output limits, :meth:`_outputs_free`;
        ``backend="daqp"``), else None."""
        if self._daqp is None:
            return None
        self._write_step_values()
        return (self._solved_on or self._starts_of(False))[0].fast

    def _step_parameters(self) -> dict[str, np.ndarray]:
        """The last solve's Parameter values by name, its linear term ``g`` computed here where the fast path
        solved from its step input (:meth:`DaqpBackend.solve_step`, which needs no ``g``)."""
        if self._pending is not None:
            state, _, _, ref = self._step_input
            self._step_values["g"] = self._qp.linear_term(state, ref, self._pending)
            self._pending = None
        return self._step_values

    def _write_step_values(self) -> None:
        """The last fast-path step's Parameter values into both compiled problems (with and without the soft output
        limits), where they are read: the fast path itself does not need them."""
        if self._unwritten:
            values = self._step_parameters()
            for compiled in (self._compiled, self._compiled_free):
                write_values(compiled, {name: v for name, v in values.items() if name in compiled.parameters})
            self._unwritten = False

    def dense_qp(self) -> DenseQp:
        """The reduced QP the fast path solved at the last step (``backend="daqp"`` only), for raw-solver
        comparisons."""
        if self.fast_qp is None:
            raise ControllerError("dense_qp() is the fast path's QP: build the controller with backend='daqp'")
        return self.fast_qp.dense_qp()

    @property
    def fast_path_retries(self) -> int:
        """Fast-path steps whose DAQP working set cycled and that the cvxpy backend re-solved."""
        return self._fast_path_retries

    # --- predictions, criterion and Hessian ---------------------------------------------------------------------
    def _set_predictions(self, disc: DiscreteSensitivityModel) -> None:
        self._disc: DiscreteSensitivityModel = disc
        self._augmented = AugmentedModel.from_discrete(disc)
        self._predictions = condense(self._augmented, self.horizon)
        self._rows = PredictionRows.from_predictions(self._predictions, len(self.params), self.n_outputs,
                                                     self.horizon, self.y_scale, self._whiten, disc.theta, self.q_R)

    def predicted_information(self, state: np.ndarray, plan: np.ndarray) -> np.ndarray:
        """Relative FIM ``M_pred`` of the horizon for the augmented ``state`` and increments ``plan`` (N m)."""
        return self._rows.predicted_information(state, plan)

    def information_increment(self, psi: np.ndarray) -> np.ndarray:
        """Relative FIM of one sample with total sensitivities ``psi`` (P, p) (one term of eq. 5)."""
        z = (np.asarray(psi).reshape(len(self.params), self.n_outputs) * self._disc.theta[:, None]) @ self._whiten.T
        return z @ z.T

    def _weight_at(self, state: np.ndarray, information: np.ndarray | None, plan: np.ndarray) -> np.ndarray:
        """``W`` of the criterion at ``M0 = prior + M_so_far + M_pred(plan)`` (constant where it does not vary)."""
        if not self._criterion.varies:
            return self._criterion.weight(np.eye(len(self.params)), self._trace_weights)
        fim = self.prior + self.predicted_information(state, plan)
        if information is not None:
            fim = fim + information
        return self._criterion.weight(fim, self._trace_weights)

    def _set_penalty(self, info_rows: np.ndarray, strict: bool) -> None:
        """``r_min`` at the weighted information rows, ``r`` (``strict``: see :func:`~.penalty.choose_r`) and ``H``
        (:mod:`~doe_mpc_cvx.control.penalty`); ``H``'s eigenvalues are computed when first asked for."""
        rows, s = self._rows, self.settings
        self._r_min, folded, lam_max, lam = r_min(rows.tracking, rows.tracking_lambda_max, info_rows, s.q_I, s.q_R,
                                                  self.dt, s.horizon)
        self._floor = R_AUTO_FLOOR * lam_max
        self._r = choose_r(s.r, s.convexify, self._r_min, self._floor, strict=strict)
        spectral = s.r == "spectral" and s.convexify == "fold"
        self._hessian = penalised_hessian(folded, rows.tracking, self._r, self._floor, s.convexify,
                                          lam if spectral else None)
        self._hessian_eigenvalues: np.ndarray | None = None

    def _step_hessian_factor(self) -> np.ndarray:
        """The Cholesky factor ``L'`` of a step's ``H`` (the problem's Parameter), which is also the check that it is
        positive definite."""
        try:
            return np.linalg.cholesky(self._hessian).T
        except np.linalg.LinAlgError:
            raise HessianNotPositiveDefiniteError(self._r, self._r_min) from None

    def _check_conditioning(self, rho: float, info_rows: np.ndarray) -> None:
        """Refuse a QP whose data span more decades than double precision can solve meaningfully.

        The solver sees the moves with Hessian ``H`` and the output slacks with curvature ``SLACK_CURVATURE rho``;
        under the tangent method the information term enters the linear term with the curvature ``q_I |Phi_I|^2``
        (``info_rows``: the weighted ``Phi_I``) it would have in ``H``; :data:`QP_COND_MAX` bounds the ratio of the
        largest and smallest of these.
        """
        slack = SLACK_CURVATURE * rho
        lam = self.hessian_eigenvalues
        with np.errstate(over="ignore", invalid="ignore"):
            info = self.q_I * float(np.linalg.norm(info_rows, 2)) ** 2 if self.convexify == "tangent" else 0.0
            condition = max(lam[-1], slack, info) / min(lam[0], slack)
        if not condition <= QP_COND_MAX:
            raise IllConditionedQpError(condition, QP_COND_MAX, self.q_I, self._r, rho, float(lam[-1]), float(lam[0]),
                                        info)

    def _qp_data(self, weighted: tuple[np.ndarray, np.ndarray, np.ndarray]) -> QpData:
        return QpData.build(self._rows, weighted, self._hessian, self.n_inputs, self.horizon, self.q_R,
                            self.q_I, self._r, self.slack_penalty, tangent=self.convexify == "tangent")

    def _output_bounds(self) -> dict[str, np.ndarray]:
        """The soft output limits over the horizon in QP units about the current output point (Parameters ``y_lo``
        and ``y_hi``); also kept as the window :meth:`_outputs_free` tests, :data:`OUTPUT_SCREEN_MARGIN` inside, with
        the point and the scale over the horizon (:meth:`reference_deviation`)."""
        self._horizon_point = np.tile(self._y_point, self.horizon), np.tile(self.y_scale, self.horizon)
        y_min, y_max = self.limits.outputs(self.n_outputs)  # no output limit: NO_OUTPUT_LIMIT QP units away
        lo = np.tile(np.clip((y_min - self._y_point) / self.y_scale, -NO_OUTPUT_LIMIT, None), self.horizon)
        hi = np.tile(np.clip((y_max - self._y_point) / self.y_scale, None, NO_OUTPUT_LIMIT), self.horizon)
        self._y_window = lo + OUTPUT_SCREEN_MARGIN, hi - OUTPUT_SCREEN_MARGIN
        self._widest = None, None  # its centres and room (_outputs_free)
        return {"y_lo": lo, "y_hi": hi}

    def _outputs_free(self, u_prev: np.ndarray) -> bool:
        """Whether no plan within the input limits can reach this step's soft output limits: the predicted outputs
        ``y_free + G (u - u_prev)`` (:attr:`PredictionRows.output_reach`) stay strictly inside them for every
        command within the amplitude limits and the rate limit's reach (a box that contains every admissible
        plan; none without finite amplitude limits). The QP without the limits and their slack then has the same
        optimum (the slack is 0)."""
        if not self._screened:
            return False
        y_free, (low, high) = self._step_values["y_free"], self._y_window
        rows = self._rows
        if self._widest[0] is not rows:  # the bound over the rate limit's reach alone, once per set of rows
            reach = self._reach.ravel()
            room = (high - low) / 2.0 - rows.output_reach @ np.concatenate((reach, -reach))
            self._widest = rows, ((high + low) / 2.0, room)  # the window's centres, the room about them
        centre, room = self._widest[1]
        if np.maximum.reduce(np.abs(y_free - centre) - room) < 0.0:
            return True  # it contains the box's bound: most steps end here
        guard = self._guard
        hi = np.minimum(guard.u_max - u_prev, self._reach).ravel()
        lo = np.maximum(guard.u_min - u_prev, -self._reach).ravel()
        rise, fall = (rows.output_reach @ np.stack((np.concatenate((hi, lo)), np.concatenate((lo, hi))),
                                                   axis=1)).T
        return bool((y_free + rise < high).all() and (y_free + fall > low).all())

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
        x, u = np.asarray(x, float), np.atleast_1d(np.asarray(u, float))
        ss, d = self.model.linearise(x, u, full_xi)
        sub = StateSpace(A=d.A[index], B=d.B[index], C=d.C[index], D=None if d.D is None else d.D[index])
        y, _ = self.model.output(x, u=u)
        self._y_point = y
        self._set_predictions(discretise_matrices(ss, sub, self.params, self.dt, psi0=psi, theta=self._disc.theta,
                                                  u0=u, y0=y))
        self._step_values.update(self._output_bounds())  # the step's values, like the others (no cvxpy checks)

    def reference_deviation(self, y_ref: np.ndarray) -> np.ndarray:
        """Absolute reference over the horizon (output units, (N,) or (N, p)) to scaled deviations, flat."""
        point, scale = self._horizon_point  # step-major, as the flat reference
        return (np.asarray(y_ref, dtype=float).reshape(point.size) - point) / scale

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
        if self._hessian_varies or self._criterion.varies:
            self._update_step_data(state, information, plan)
        ref = self.reference_deviation(y_ref)
        self._step_values["u_prev"] = u_prev
        y_free = self._step_values["y_free"] = self._qp.F_R @ state
        self._step_input = state, u_prev, y_free - ref, ref  # the fast path's (QpData.step_maps), and ref
        start = time.perf_counter()
        best: tuple[float, StepStatus, np.ndarray, np.ndarray | None] | None = None
        failure: StepStatus | None = None
        free = self._daqp is not None and self._outputs_free(u_prev)
        backends = self._solved_on = self._starts_of(free)
        for i, start_plan in enumerate([plan, *self._reversal_plans]):
            status, du, slack = self._checked(state, ref, start_plan, backends[i], u_prev, at_bounds=not free)
            if free and not status.ok:  # the QP without the output limits failed: the whole one
                status, du, slack = self._checked(state, ref, start_plan, self._starts_of(False)[i], u_prev)
            if not status.ok:
                failure = failure or status
                continue
            value = self._qp.objective(du, state, ref) + self._qp.slack_cost(slack) if self._reversal_plans else 0.0
            if best is None or value < best[0]:
                best = (value, status, du, slack)
        elapsed = time.perf_counter() - start
        self._unwritten = self._daqp is not None  # the Parameters take the values when read (problem)
        if best is None:
            return MpcStep(np.full(self.n_vars, np.nan), np.full(self.n_inputs, np.nan), False,
                           failure or StepStatus("solver_error"), float("nan"), elapsed, self._r, self._r_min)
        _, status, du, slack = best
        return MpcStep(du, u_prev + du[: self.n_inputs], True, status,
                       _largest_slack(slack, self.n_outputs, self._slack_to_display), elapsed, self._r, self._r_min)

    def _checked(self, state: np.ndarray, ref: np.ndarray, plan: np.ndarray, backend: Backend, u_prev: np.ndarray,
                 at_bounds: bool = True) -> tuple[StepStatus, np.ndarray | None, np.ndarray | None]:
        """:meth:`_iterate` from ``plan`` on ``backend``, its plan checked against the hard limits (the solver's word
        is not trusted; with ``at_bounds``, a refused fast-path plan is checked again with DAQP's active bounds at
        their values, :meth:`DaqpBackend.at_active_bounds`: a step without the soft output limits is solved again
        whole instead); a failed solve restarts the backend (whatever it left in the solver, the next solve starts
        afresh). A solved status comes with a plan."""
        status, du, slack = self._iterate(state, ref, plan, backend)
        if status.ok and du is None:  # an optimal status without a finite solution is a failure
            status = StepStatus("solver_error", f"the solver reported {status} without a finite solution")
        elif status.ok:
            violation = self._guard.check(du, u_prev)
            snapped = None if violation is None or not at_bounds or backend is self._cvxpy else (
                backend.at_active_bounds(du))
            if snapped is not None and self._guard.check(snapped[1], u_prev) is None:  # DAQP's round-off at its
                violation, (_, du, slack) = None, snapped  # active bounds, not a plan beyond the limits
            if violation is not None:
                status = StepStatus("limit_violation", f"{violation} (solver status {status})")
        if not status.ok:
            backend.restart()
        return status, du, slack

    def _iterate(self, state: np.ndarray, ref: np.ndarray, plan: np.ndarray, backend: Backend
                 ) -> tuple[StepStatus, np.ndarray | None, np.ndarray | None]:
        """Solve the step's QP on ``backend``; under the tangent method re-linearise ``iterations`` times from
        ``plan``. A fast-path solve whose DAQP working set cycled (seen at a degenerate cold start, e.g. the first
        step of a q_I = 0 controller with every rate limit active) is re-solved by the cvxpy backend, counted in
        :attr:`fast_path_retries`."""
        status, du, slack = StepStatus("solver_error"), plan, None
        mapped = self._qp_constant and backend is not self._cvxpy
        for _ in range(self.iterations):
            if mapped:
                self._pending = du
            else:
                self._step_values["g"] = self._qp.linear_term(state, ref, du)
            try:
                if mapped:
                    head = self._step_input[:3]
                    x = np.concatenate((_ONE, *head, du) if self._qp.tangent else (_ONE, *head), axis=None)
                    status, du, slack = backend.solve_step(self._qp, x)
                else:
                    status, du, slack = backend.solve(self._step_values)
                if status.kind == "solver_error" and status == FAST_PATH_RETRY and backend is not self._cvxpy:
                    self._fast_path_retries += 1
                    status, du, slack = self._cvxpy.solve(self._step_parameters())
            except DoeMpcError:
                raise
            except SOLVER_EXCEPTIONS as exc:
                detail = f"{type(exc).__name__}: {exc}".splitlines()[0]
                status, du, slack = StepStatus("solver_error", detail), None, None
            if not status.ok or du is None:
                break
        return status, du, slack

    def _update_step_data(self, state: np.ndarray, information: np.ndarray | None, plan: np.ndarray) -> None:
        """New ``W`` at ``M0`` (D, A, E), then, where ``H`` varies, ``r_min``, ``r`` and ``H`` (and its factor and
        ``Phi_R`` in the problem)."""
        if self._criterion.varies:
            self._weight = self._weight_at(state, information, plan)
        weighted = self._rows.weighted(self._weight)
        if self._hessian_varies:
            self._set_penalty(weighted[0], strict=False)
            self._step_values["hessian_factor"] = self._step_hessian_factor()
        self._qp = self._qp_data(weighted)
        if self.nonlinear:
            self._step_values["Phi_R"] = self._qp.Phi_R

    def start(self, reference: np.ndarray | None = None, n_steps: int | None = None,
              retune: Retune | None = None, observer: Observer | OutputDisturbanceFilter = "auto",
              measurement_noise: float | np.ndarray | None = None, plan_from: PlanFrom = "applied"
              ) -> ExperimentSession:
        """Start an online experiment: an :class:`~doe_mpc_cvx.control.session.ExperimentSession` (which describes
        the arguments; :mod:`~doe_mpc_cvx.control.session` shows a bench loop) to step once per sample, its solvers
        built first (:meth:`prepare`)."""
        return ExperimentSession(self.prepare(), reference, n_steps=n_steps, retune=retune, observer=observer,
                                 measurement_noise=measurement_noise, plan_from=plan_from)

    def fallback(self, previous_plan: np.ndarray, u_prev: float | np.ndarray) -> np.ndarray:
        """The shifted previous plan, clipped to the rate and amplitude limits, for a step whose solve failed."""
        m = self.n_inputs
        plan = np.append(np.nan_to_num(previous_plan[m:]), np.zeros(m))
        u_prev = np.atleast_1d(u_prev)
        plan[:m] = self._guard.command(u_prev, plan[:m]) - u_prev
        return plan


# each option of the settings is a read-only attribute of the controller, but r: DoeMpc.r is the penalty it chose
for _option in OPTIONS:
    if _option != "r":
        setattr(DoeMpc, _option, property(attrgetter(f"settings.{_option}"), doc=f"``settings.{_option}``."))


#: The step input's first entry (:meth:`QpData.step_maps`).
_ONE = np.ones(1)


def _largest_slack(slack: np.ndarray | None, p: int, to_display: np.ndarray | None) -> float:
    """A plan's largest output slack (QP units, step-major over the ``p`` outputs) in display units."""
    if slack is None:
        return 0.0
    return float(slack.max() if to_display is None else (slack.reshape(-1, p) * to_display).max())


def _starts(backend: DaqpBackend, n_starts: int) -> list[Backend]:
    """One backend per linearisation start: ``backend`` and its twins (a DAQP model each)."""
    return [backend, *(backend.twin() for _ in range(n_starts - 1))]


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
