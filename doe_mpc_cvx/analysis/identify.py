"""Output-error identification from noisy experiments, its covariance, and its Monte Carlo check against the
Cramer-Rao bound.

An experiment is an applied input ``u_0 .. u_{N-1}`` (N,) or (N, m) started at the model's own start state (a
linear deviation model's operating point, a nonlinear model's given or steady start); the bench measures its ``p``
outputs ``y_meas,k = y_k(theta_true) + e_k`` with white Gaussian noise ``e_k ~ N(0, Sigma)``, where ``sigma`` gives
``Sigma`` as one standard deviation for every output, one per output, or the (p, p) covariance. The output-error
estimate is the nonlinear least-squares solution

    theta_hat = argmin_theta  sum_k |S^-1 (y_k(theta) - y_meas,k)|^2,    S S' = Sigma,

all outputs stacked (:func:`~doe_mpc_cvx.maths.sensitivity.noise_whitener`), computed by
:func:`scipy.optimize.least_squares` (:data:`FIT_TOLERANCE`) with the exact Jacobian ``dr_k/dtheta = S^-1 Psi_k``
(the total output sensitivities of eq. 7d), in the relative coordinates ``theta / theta_ref``. A linear model's
outputs and sensitivities are its exact ZOH responses (eqs. 7a-7d); a nonlinear model's those of its nonlinear
equations, the sensitivities propagated through the integrator, never its linearisation.

For Gaussian noise this is the maximum-likelihood estimate, and to first order its covariance is ``s^2 (J' J)^-1``
with ``J`` the Jacobian of the whitened residuals at the estimate: ``J' J`` is the Fisher information ``FIM = sum_k
Psi_k' Sigma^-1 Psi_k`` (eq. 5) there, and ``s^2 = 1`` when ``sigma`` is the true noise level. With ``sigma=None``
the noise level is unknown: the residuals stay in output units and ``s^2 = RSS / (N p - P)``. Each :class:`Fit`
reports this covariance and its standard errors; a direction of the parameters that the data do not see (``J' J``
singular) gets an infinite standard error instead of an exception.

:func:`monte_carlo` repeats the fit for ``M`` noise realisations: the empirical standard deviation of the estimates
should match the Cramer-Rao bound ``sqrt(diag(FIM^-1))`` and the mean reported standard error, and a design that
raises a parameter's Fisher information should shrink its spread by ``sqrt`` of the information ratio. Realisation
``j`` draws its noise and initial guess from ``SeedSequence(seed, spawn_key=(j,))``, so results do not depend on
how the work is split; chunks run in parallel (:func:`~doe_mpc_cvx.workers.worker_pool`), and each finished chunk
goes to the caller's :class:`ChunkStore` (a study's cache), so an interrupted study resumes where it stopped.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import pandas as pd

from ..errors import ModelError, SignalError
from ..maths.responses import impulse_responses, input_transform
from ..maths.sensitivity import (
    as_input_matrix,
    discretise,
    fisher_information,
    noise_whitener,
    output_sensitivities,
    sample_time,
)
from ..models import LinearGreyBoxModel
from ..workers import worker_pool

if TYPE_CHECKING:
    import scipy.optimize
    from matplotlib.figure import Figure

#: Relative box ``theta / theta_ref`` the estimate is confined to (physical parameters stay positive).
RELATIVE_BOUNDS = (0.05, 20.0)
#: The fits' tolerance (``xtol``, ``ftol`` and ``gtol``) and their method: MINPACK's Levenberg-Marquardt (dense
#: steps, cheapest for a few parameters), or the bounded trust-region ``trf`` where it fails, leaves
#: :data:`RELATIVE_BOUNDS` or meets an iterate the model refuses.
FIT_TOLERANCE = 1e-10

#: A noise level: one standard deviation for every output, one per output, or the (p, p) covariance.
Noise = float | Sequence[float] | np.ndarray


@dataclass(frozen=True)
class Fit:
    """One output-error estimate with its first-order covariance and the solver's report.

    Attributes
    ----------
    theta
        The estimate (P,), in the order of ``params``.
    cost
        Final cost ``sum r_k^2 / 2`` of the whitened residuals (in output units with ``sigma=None``).
    covariance
        ``s^2 (J' J)^-1`` (P, P) in parameter units (module docstring); the rows and columns of parameters along a
        direction the data do not see (``J' J`` singular) are inf.
    std_errors
        ``sqrt(diag(covariance))`` (P,): inf for a parameter the data do not determine.
    residual_std
        ``sqrt(2 cost / (N p - P))``: the noise standard deviation estimated from the residuals, in output units
        with ``sigma=None``, else relative to ``sigma`` (about 1 when ``sigma`` is the true noise level); NaN
        without more measurements than parameters.
    """

    params: tuple[str, ...]
    theta: np.ndarray
    cost: float
    nfev: int
    success: bool  # False also for a fit that left the model's range (theta and the errors NaN)
    message: str
    covariance: np.ndarray
    std_errors: np.ndarray
    residual_std: float

    def to_frame(self) -> pd.DataFrame:
        """One row per parameter: estimate, standard error, and the standard error in % of the estimate."""
        return pd.DataFrame({"param": list(self.params), "estimate": self.theta, "std_error": self.std_errors,
                             "std_error_rel_pct": 100 * self.std_errors / np.abs(self.theta)})


class _OutputError:
    """Residuals and exact Jacobian of the output-error problem in relative coordinates ``z = theta / scale``.

    The residuals of all outputs are stacked output by output, ``(p N,)``, and whitened: divided by the standard
    deviations as given (the same numbers as the one-output division ``r / sigma``), or multiplied by ``S^-1`` of a
    covariance (:func:`~doe_mpc_cvx.maths.sensitivity.noise_whitener`). For a linear model the input's transform
    (:func:`~doe_mpc_cvx.maths.responses.input_transform`) is taken once for all the evaluations of a fit, and
    again only for parameters that move the operating input ``u0``; a nonlinear model is simulated with its
    sensitivities at every new ``z``.
    """

    def __init__(self, model: LinearGreyBoxModel, params: tuple[str, ...], u: np.ndarray, y_meas: np.ndarray,
                 sigma: Noise, dt: float, scale: np.ndarray) -> None:
        self.model, self.params, self.y_meas = model, params, y_meas
        self.dt, self.scale = dt, scale
        self.whitener = noise_whitener(sigma, y_meas.shape[1])
        self.std = None if np.ndim(sigma) == 2 else np.asarray(sigma, dtype=float)
        self.u = u
        self.transform = input_transform(u, model.operating_point().u0)
        self._z: np.ndarray | None = None
        self._y = self._psi = np.empty(0)

    def _simulate(self, z: np.ndarray) -> None:
        if self._z is not None and np.array_equal(z, self._z):
            return
        theta = z * self.scale
        model = self.model.with_parameters(**dict(zip(self.params, theta.tolist(), strict=True)))
        if getattr(model, "is_nonlinear", False):
            self._y, self._psi = output_sensitivities(model, self.u, self.params, self.dt)
        else:
            disc = discretise(model, self.params, self.dt)
            if not np.array_equal(disc.u0, self.transform.u0):
                self.transform = input_transform(self.u, disc.u0)
            self._y, self._psi = impulse_responses(disc, self.u.shape[0]).respond(self.transform)
        self._z = z.copy()

    def _white(self, values: np.ndarray) -> np.ndarray:
        """``values`` (..., p) in units of the noise."""
        return values / self.std if self.std is not None else values @ self.whitener.T

    def residuals(self, z: np.ndarray) -> np.ndarray:
        self._simulate(z)
        return self._white(self._y - self.y_meas).T.ravel()

    def jacobian(self, z: np.ndarray) -> np.ndarray:
        self._simulate(z)
        white = self._white(self._psi * self.scale[:, None])  # (N, P, p)
        # output-major like the residuals; for one output a view in the memory order of the responses, which the
        # solver's arithmetic follows (so one-output estimates are those of the plain ``psi[:, :, 0] / sigma``)
        return white.transpose(2, 0, 1).reshape(-1, self.scale.size)


def _covariance(jac: np.ndarray, scale: np.ndarray, variance: float) -> np.ndarray:
    """``variance (J' J)^-1`` in parameter units from the Jacobian ``jac`` (N p, P) in relative coordinates
    ``z = theta / scale``: the pseudo-inverse over the directions the data see, inf rows and columns for the
    parameters with a share in a direction they do not (an eigenvalue of ``J' J`` at rounding level)."""
    eigenvalues, vectors = np.linalg.eigh(jac.T @ jac)
    seen = eigenvalues > eigenvalues.max(initial=0.0) * eigenvalues.size * np.finfo(float).eps
    cov = (vectors[:, seen] / eigenvalues[seen]) @ vectors[:, seen].T * (np.outer(scale, scale) * variance)
    blind = np.any(np.abs(vectors[:, ~seen]) > np.sqrt(np.finfo(float).eps), axis=1)
    cov[blind, :] = cov[:, blind] = np.inf
    return cov


def fit_output_error(
    model: LinearGreyBoxModel,
    u: np.ndarray,
    y_meas: np.ndarray,
    theta0: Sequence[float] | np.ndarray,
    params: Sequence[str] | None = None,
    sigma: Noise | None = 1.0,
    dt: float | None = None,
) -> Fit:
    """Output-error least-squares estimate of ``params`` from one noisy experiment, with its covariance (module
    docstring).

    Parameters
    ----------
    model
        Model structure, linear or nonlinear; its other fields (operating point, start state, ...) are known.
    u
        Applied input ``u_0 .. u_{N-1}`` (absolute), shape (N,) for one input or (N, m), the experiment starting
        at the model's start state.
    y_meas
        Measured outputs ``y_1 .. y_N`` (absolute), shape (N,) for one output or (N, p).
    theta0
        Initial guess, one value per parameter; it also sets the relative scaling.
    params
        Parameters to estimate; default all of the model's.
    sigma
        Output noise in output units: one standard deviation for every output, one per output, or the (p, p)
        covariance. It weighs the outputs against each other and, as the true noise level, sets the covariance
        ``(J' J)^-1``. None: unknown, the estimate is that of ``sigma=1`` and the covariance is scaled by ``RSS /
        (N p - P)``.
    dt
        Sample time; default the model's own.
    """
    names = tuple(model.param_names if params is None else params)
    dt = sample_time(model, dt)
    op = model.operating_point()
    u = as_input_matrix(u, op.u0.size)
    y = np.asarray(y_meas, dtype=float)
    y = y[:, None] if y.ndim == 1 and op.y0.size == 1 else y
    if y.shape != (u.shape[0], op.y0.size):
        raise SignalError(f"u has {u.shape[0]} samples and y_meas shape {np.shape(y_meas)}; give one measurement "
                          f"per input, of shape ({u.shape[0]}, {op.y0.size})")
    bad = np.flatnonzero(~np.isfinite(y).all(axis=1))
    if bad.size:
        raise SignalError(f"y_meas is not finite at sample {bad[0]} (value {y[bad[0]].tolist()}); drop or replace "
                          "the missing readings (and their inputs) before fitting")
    scale = np.asarray(theta0, dtype=float)
    if scale.shape != (len(names),) or not np.all(np.isfinite(scale) & (scale > 0)):
        raise SignalError(f"theta0 = {scale.tolist()} must hold one positive value per parameter {list(names)}")
    dof = y.size - len(names)
    if sigma is None and dof <= 0:
        raise SignalError(f"{y.size} measurements for {len(names)} parameters: estimating the noise level "
                          "(sigma=None) needs more measurements than parameters")
    problem = _OutputError(model, names, u, y, 1.0 if sigma is None else sigma, dt, scale)
    try:
        sol = _solve(problem, len(names))
    except ModelError as exc:  # an iterate the model refuses (beyond its own ranges, e.g. the cathode's V > 100 m^3)
        nan = np.full(len(names), np.nan)
        return Fit(names, nan, np.nan, 0, False, f"the fit left the model's range: {exc}",
                   np.full((len(names), len(names)), np.nan), nan, np.nan)
    residual_std = float(np.sqrt(2.0 * sol.cost / dof)) if dof > 0 else np.nan
    cov = _covariance(sol.jac, scale, residual_std**2 if sigma is None else 1.0)  # sol.jac is taken at sol.x
    return Fit(names, sol.x * scale, float(sol.cost), int(sol.nfev), bool(sol.success), str(sol.message), cov,
               np.sqrt(np.diag(cov)), residual_std)


def _solve(problem: _OutputError, n: int) -> scipy.optimize.OptimizeResult:
    """The least-squares solution from ``z = 1`` by the method of :data:`FIT_TOLERANCE`.

    The Levenberg-Marquardt step calls MINPACK through :func:`scipy.optimize.leastsq`, the same ``lmder`` with
    the same scaling (``diag=None``: by the Jacobian's columns) and evaluation budget as ``least_squares(method=
    "lm")``, so the same iterates, without that function's wrapping of every evaluation."""
    import scipy.optimize  # lazy: a second of import (with scipy.stats), only when a fit runs

    if not np.isfinite(problem.residuals(np.ones(n))).all():  # MINPACK would stop there and report success
        raise ModelError("the model's outputs at the initial guess theta0 are not finite")
    tol = FIT_TOLERANCE
    if problem.y_meas.size >= n:  # MINPACK needs as many residuals as parameters
        try:
            x, _, info, message, status = scipy.optimize.leastsq(
                problem.residuals, np.ones(n), Dfun=problem.jacobian, full_output=True, ftol=tol, xtol=tol,
                gtol=tol, maxfev=100 * n, diag=None)
            if status in (1, 2, 3, 4) and np.all((x >= RELATIVE_BOUNDS[0]) & (x <= RELATIVE_BOUNDS[1])):
                residuals = info["fvec"]
                return scipy.optimize.OptimizeResult(x=x, cost=0.5 * residuals @ residuals, jac=problem.jacobian(x),
                                                     nfev=info["nfev"], success=True, message=message)
        except ModelError:
            pass
    return scipy.optimize.least_squares(problem.residuals, np.ones(n), jac=problem.jacobian, bounds=RELATIVE_BOUNDS,
                                        method="trf", x_scale="jac", xtol=tol, ftol=tol, gtol=tol)


@dataclass(frozen=True)
class MonteCarloResult:
    """Estimates of ``M`` noise realisations of one experiment and their reported standard errors next to the
    Cramer-Rao bound.

    Attributes
    ----------
    estimates, std_errors
        (M, P) estimates and the standard errors each fit reported (:attr:`Fit.std_errors`, ``sigma`` taken as
        known); NaN rows for failed fits.
    theta_true
        The plant's parameters (P,).
    fim
        Fisher-information matrix at ``theta_true`` for this experiment and ``sigma`` (eq. 5), (P, P).
    sigma
        The output noise the realisations were drawn with (a standard deviation, one per output, or a covariance).
    """

    params: tuple[str, ...]
    theta_true: np.ndarray
    estimates: np.ndarray
    std_errors: np.ndarray
    fim: np.ndarray
    sigma: float | np.ndarray
    from_cache: bool = False  # every chunk of the estimates was read from the cache, none fitted

    @property
    def n_realisations(self) -> int:
        return self.estimates.shape[0]

    @property
    def n_failed(self) -> int:
        return int(np.sum(~np.all(np.isfinite(self.estimates), axis=1)))

    @property
    def crb(self) -> np.ndarray:
        """Cramer-Rao bound ``sqrt(diag(FIM^-1))`` of each parameter (absolute units)."""
        return np.sqrt(np.diag(np.linalg.inv(self.fim)))

    @property
    def std(self) -> np.ndarray:
        """Empirical standard deviation of the estimates (``ddof = 1``; NaN with fewer than two fits)."""
        return _over_fits(np.nanstd, self.estimates, ddof=1)

    @property
    def std_error_mean(self) -> np.ndarray:
        """Mean standard error the fits reported: close to :attr:`std` when the first-order covariance holds."""
        return _over_fits(np.nanmean, self.std_errors)

    @property
    def bias(self) -> np.ndarray:
        """Mean estimate minus the true value (NaN without a fit)."""
        return _over_fits(np.nanmean, self.estimates) - self.theta_true

    @property
    def std_over_crb(self) -> np.ndarray:
        return self.std / self.crb

    def to_frame(self) -> pd.DataFrame:
        """One row per parameter: true value, CRB, empirical std, mean reported standard error and bias (absolute
        and relative), ratio."""
        return pd.DataFrame(
            {
                "param": list(self.params),
                "theta_true": self.theta_true,
                "crb": self.crb,
                "std": self.std,
                "std_error_mean": self.std_error_mean,
                "bias": self.bias,
                "crb_rel_pct": 100 * self.crb / self.theta_true,
                "std_rel_pct": 100 * self.std / self.theta_true,
                "bias_rel_pct": 100 * self.bias / self.theta_true,
                "std_over_crb": self.std_over_crb,
                "n_realisations": self.n_realisations,
                "n_failed": self.n_failed,
            }
        )

    def plot(self, label: str = "") -> Figure:
        """Scatter of the relative estimation errors with the CRB's 95 % ellipse (one parameter: their histogram
        with the CRB's 95 % interval)."""
        return plot_estimates({label or "experiment": self})


def realisation_rng(seed: int, index: int) -> np.random.Generator:
    """The random generator of realisation ``index``: independent of chunking and worker count."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))


@dataclass(frozen=True)
class MonteCarloChunk:
    """Realisations ``start .. stop-1`` of one experiment: one task, and what its fits depend on."""

    plant: LinearGreyBoxModel
    u: np.ndarray
    params: tuple[str, ...]
    sigma: float | np.ndarray
    seed: int
    guess_spread: float
    dt: float
    start: int
    stop: int


def _noise(rng: np.random.Generator, sigma: float | np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Output noise (N, p) of standard deviation ``sigma`` (one, or one per output) or covariance ``sigma``."""
    z = rng.standard_normal(shape)
    return z @ np.linalg.cholesky(sigma).T if np.ndim(sigma) == 2 else sigma * z


def _over_fits(statistic: Callable[..., np.ndarray], values: np.ndarray, **kwargs: int) -> np.ndarray:
    """``statistic`` over the fits that succeeded (the rows without NaN), NaN where too few did (no warning)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return statistic(values, axis=0, **kwargs)


def _run_chunk(chunk: MonteCarloChunk) -> np.ndarray:
    """Fit realisations ``start .. stop-1``: noise ``N(0, Sigma)``, guess ``theta_true (1 + U(-s, s))``; one row
    per realisation, its estimates then its standard errors (P + P)."""
    plant, u, params = chunk.plant, chunk.u, chunk.params
    theta_true = np.array([plant.parameter(p) for p in params])
    # the noise-free outputs (N, p): the exact ZOH response of a linear plant, the nonlinear equations of another
    y_true = (output_sensitivities(plant, u, params, chunk.dt)[0] if getattr(plant, "is_nonlinear", False) else
              impulse_responses(discretise(plant, params, chunk.dt), u.shape[0]).respond(u)[0])
    out = np.full((chunk.stop - chunk.start, 2 * len(params)), np.nan)
    for row, j in enumerate(range(chunk.start, chunk.stop)):
        rng = realisation_rng(chunk.seed, j)
        y_meas = y_true + _noise(rng, chunk.sigma, y_true.shape)
        theta0 = theta_true * (1.0 + rng.uniform(-chunk.guess_spread, chunk.guess_spread, len(params)))
        fit = fit_output_error(plant, u, y_meas, theta0, params, chunk.sigma, chunk.dt)
        if fit.success:
            out[row] = np.concatenate([fit.theta, fit.std_errors])
    return out


class ChunkStore(Protocol):
    """Where the finished chunks of a Monte Carlo are kept: ``load`` gives a chunk's rows (estimates then standard
    errors, P + P; NaN rows for failed fits) or None, ``store`` keeps them."""

    def load(self, chunk: MonteCarloChunk) -> np.ndarray | None: ...

    def store(self, chunk: MonteCarloChunk, values: np.ndarray) -> None: ...


def monte_carlo(
    plant: LinearGreyBoxModel,
    u: np.ndarray,
    n_realisations: int,
    sigma: Noise,
    seed: int = 0,
    params: Sequence[str] | None = None,
    guess_spread: float = 0.3,
    chunk_size: int = 25,
    n_workers: int | None = None,
    cache: ChunkStore | None = None,
    dt: float | None = None,
    executor: Executor | None = None,
) -> MonteCarloResult:
    """Identify ``params`` from ``n_realisations`` noisy repetitions of one experiment (module docstring).

    Parameters
    ----------
    plant
        The true plant, linear or nonlinear: its parameters are the truth, where the information is evaluated.
    u
        Applied input of the experiment (absolute), (N,) or (N, m), from the plant's start state.
    n_realisations
        Number ``M`` of noise realisations.
    sigma
        Output noise in output units (no default: what the bench's sensors give): one standard deviation for every
        output, one per output, or the (p, p) covariance; the fits take it as known.
    seed
        Root seed; realisation ``j`` uses ``SeedSequence(seed, spawn_key=(j,))``.
    params, dt
        Parameters to identify (default all of the plant's) and sample time (default the plant's own).
    guess_spread
        Initial guesses are ``theta_true (1 + U(-guess_spread, guess_spread))`` per parameter.
    chunk_size, n_workers
        Realisations per task and worker processes (default: the local core count; 1 runs in this process).
    cache
        Where finished chunks are kept (:class:`ChunkStore`, e.g. a study's
        :class:`~doe_mpc_cvx.studies.cache.MonteCarloCache`): the chunks it has are read, the others stored as
        they finish.
    executor
        A pool to run the chunks on (e.g. one shared by a whole study); overrides ``n_workers``.
    """
    return monte_carlo_experiments([(plant, u)], n_realisations, sigma, seed, params, guess_spread, chunk_size,
                                   n_workers, cache, dt, executor)[0]


def monte_carlo_experiments(
    experiments: Sequence[tuple[LinearGreyBoxModel, np.ndarray]],
    n_realisations: int,
    sigma: Noise,
    seed: int = 0,
    params: Sequence[str] | None = None,
    guess_spread: float = 0.3,
    chunk_size: int = 25,
    n_workers: int | None = None,
    cache: ChunkStore | None = None,
    dt: float | None = None,
    executor: Executor | None = None,
    on_chunk: Callable[[], object] | None = None,
) -> list[MonteCarloResult]:
    """:func:`monte_carlo` of several ``(plant, u)`` experiments, their chunks in one queue (same arguments).

    The chunks of all experiments are submitted at once, so the workers stay busy from one experiment to the
    next; each experiment's result is the same as from :func:`monte_carlo` alone. ``on_chunk`` is called once per
    chunk, read from the cache or fitted (a progress bar); a result's ``from_cache`` says that none of its chunks
    was fitted.
    """
    if n_realisations < 2:
        raise SignalError(f"n_realisations = {n_realisations}: need at least 2 to estimate a standard deviation")
    if not 0 <= guess_spread < 1:
        raise SignalError(f"guess_spread = {guess_spread}: must be in [0, 1) so that guesses stay positive")
    if not experiments:
        return []
    names = tuple(experiments[0][0].param_names if params is None else params)
    on_chunk = (lambda: None) if on_chunk is None else on_chunk
    dt = sample_time(experiments[0][0], dt)
    sigma = float(sigma) if np.ndim(sigma) == 0 else np.asarray(sigma, dtype=float)
    arrays = [(plant, as_input_matrix(u, plant.operating_point().u0.size)) for plant, u in experiments]
    for plant, _ in arrays:
        noise_whitener(sigma, plant.operating_point().y0.size)  # refuses a noise level that is not one
    chunks = [
        [MonteCarloChunk(plant, u, names, sigma, int(seed), float(guess_spread), float(dt), s,
                min(s + chunk_size, n_realisations))
         for s in range(0, n_realisations, max(1, chunk_size))]
        for plant, u in arrays
    ]
    # each chunk's rows (estimates then standard errors), None until fitted
    results = [[None if cache is None else cache.load(chunk) for chunk in row] for row in chunks]
    todo = [(i, j) for i, row in enumerate(results) for j, values in enumerate(row) if values is None]
    for _ in range(sum(len(row) for row in chunks) - len(todo)):
        on_chunk()
    tasks = [chunks[i][j] for i, j in todo]
    workers = min(n_workers or os.cpu_count() or 1, len(todo))
    own_pool = executor is None and workers > 1
    with worker_pool(workers) if own_pool else contextlib.nullcontext(executor) as pool:
        fitted = pool.map(_run_chunk, tasks) if pool is not None and todo else map(_run_chunk, tasks)
        # the Fisher information is computed here while the workers fit
        fims = [np.atleast_2d(fisher_information(plant, u, list(names), sigma=sigma, dt=dt)) for plant, u in arrays]
        for (i, j), values in zip(todo, fitted, strict=True):
            if cache is not None:
                cache.store(chunks[i][j], values)
            results[i][j] = values
            on_chunk()
    out = []
    for i, (plant, _) in enumerate(arrays):
        estimates, std_errors = np.split(np.concatenate(results[i]), 2, axis=1)
        theta_true = np.array([plant.parameter(p) for p in names])
        out.append(MonteCarloResult(names, theta_true, estimates, std_errors, fims[i], sigma,
                                    from_cache=all(k != i for k, _ in todo)))
    return out


def plot_estimates(results: dict[str, MonteCarloResult]) -> Figure:
    """Relative estimation errors of the first two parameters, one panel per experiment, with the 95 % ellipse
    of the Cramer-Rao bound ``(d' FIM d <= chi2_2(0.95))`` in the same relative units; for one parameter a
    histogram of its errors with the bound's 95 % interval ``+-1.96 CRB``."""
    from ..plots import new_figure  # lazy: matplotlib only when a figure is drawn

    fig, axes = new_figure(1, len(results), figsize=(3.6 * len(results), 3.6), squeeze=False, sharex=True,
                             sharey=True)
    angle = np.linspace(0.0, 2.0 * np.pi, 200)
    chi2_95 = 5.991464547107979  # 95 % quantile of chi-square with 2 degrees of freedom
    z_95 = 1.959963984540054  # two-sided 95 % quantile of the standard normal
    for ax, (label, res) in zip(axes[0], results.items(), strict=True):
        rel = 100.0 * (res.estimates[:, :2] / res.theta_true[:2] - 1.0)
        if len(res.params) == 1:
            band = z_95 * 100.0 * res.crb[0] / res.theta_true[0]
            ax.hist(rel[np.isfinite(rel[:, 0]), 0], bins="auto", color="tab:blue", alpha=0.6, label="estimates")
            ax.axvspan(-band, band, color="tab:red", alpha=0.15, label="CRB 95 %")
            ax.set_ylabel("realisations")
        else:
            cov_rel = np.linalg.inv(res.fim)[:2, :2] / np.outer(res.theta_true[:2], res.theta_true[:2]) * 1e4
            ellipse = np.linalg.cholesky(cov_rel) @ np.vstack([np.cos(angle), np.sin(angle)]) * np.sqrt(chi2_95)
            ax.scatter(rel[:, 0], rel[:, 1], s=6, alpha=0.5, color="tab:blue", label="estimates")
            ax.plot(ellipse[0], ellipse[1], color="tab:red", lw=1.2, label="CRB 95 %")
            ax.set_ylabel(f"{res.params[1]} error (%)")
        ratio = ", ".join(f"{p} {r:.2f}" for p, r in zip(res.params, res.std_over_crb, strict=True))
        ax.set_title(f"{label}\nstd/CRB: {ratio}", fontsize=9)
        ax.set_xlabel(f"{res.params[0]} error (%)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    return fig
