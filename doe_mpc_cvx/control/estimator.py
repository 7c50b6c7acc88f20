"""Output feedback: Kalman filters on the controller's model with an integrated output disturbance.

When the bench measures only the outputs of a model whose state is not its output (or the outputs are noisy), an
:class:`~doe_mpc_cvx.control.session.ExperimentSession` estimates the state with a filter. Both filters here run
on the controller's model augmented by an output disturbance ``d`` that is a random walk:

* :class:`KalmanFilter` on the discrete deviation model (eq. 7a-7b) of a linear model::

      x+ = Ad x + Bd (u - u0),   d+ = d,   y = y0 + C x + D (u - u0) + d + v,   v ~ N(0, R)

  where ``u`` in the output is the input held over the interval that just ended (``u0`` at the first sample: the
  feedthrough convention of :class:`~doe_mpc_cvx.maths.sensitivity.DiscreteSensitivityModel`);
* :class:`ExtendedKalmanFilter` on the nonlinear equations of a
  :class:`~doe_mpc_cvx.models.GreyBoxModel` (absolute state, RK4 over one sample)::

      x+ = F(x, u),   d+ = d,   y = g(x, u) + d + v

  linearised at every sample by the model's exact complex-step Jacobians (``model.transition``,
  ``model.measurement``).

A constant model error or unmeasured disturbance ends up in ``d``, so the filtered output (the model's output plus
``d``) follows the measured one without offset; the MPC's velocity form (eq. 18) then tracks offset-free. Defaults:
``R`` the controller's noise ``sigma`` (a simulation with ``noise=`` passes the noise it adds), the disturbance's
random walk ``Q_d = (0.1)^2 R`` per sample (:data:`DISTURBANCE_NOISE_RATIO`: a filter time constant of about ten
samples), no state noise (the state follows the model driven by the applied input, as the sensitivity copy does).

Innovation gating (:class:`OutputDisturbanceFilter`, shared by both): a reading whose normalised innovation squared
``nis = e' S^-1 e`` exceeds :func:`gate_threshold` (the chi-square quantile of ``p`` degrees of freedom at
``1 -`` :data:`GATE_PROBABILITY`) is not used: the filter only predicts over it and counts it (``rejected``). A run
of :data:`RESET_AFTER` consecutive rejections is taken as a real change of the output rather than a glitch: the
disturbance is re-initialised to the current innovation (``d = y_measured - model output``, its covariance back to
its initial value) and the reset is counted (``resets``), so the filter never locks out.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from ..errors import ControllerError, SignalError
from ..maths.sensitivity import DiscreteSensitivityModel, discretise, sample_time
from ..models import GreyBoxModel

#: Default disturbance random walk per sample, relative to the measurement-noise covariance.
DISTURBANCE_NOISE_RATIO = 0.1**2
#: Probability that the gate rejects a reading of a filter whose model and covariances are right (Gaussian
#: innovations): one false rejection in a million samples (28 hours at 10 Hz), which costs one prediction step.
GATE_PROBABILITY = 1e-6
#: Consecutive rejected readings after which the disturbance is re-initialised to the innovation: five false
#: rejections in a row have probability 1e-30, so such a run is a real change of the output; five samples are
#: half the time constant the disturbance walk takes to follow a change anyway.
RESET_AFTER = 5


@functools.lru_cache(maxsize=32)
def gate_threshold(n_outputs: int, probability: float = GATE_PROBABILITY) -> float:
    """The innovation gate: the chi-square quantile with ``n_outputs`` degrees of freedom at ``1 - probability``.

    For Gaussian innovations of the filter's own covariance ``S``, ``e' S^-1 e`` is chi-square distributed with
    ``p`` degrees of freedom, so a reading beyond this value has probability ``probability`` (23.9 for one output,
    27.6 for two at the default 1e-6).
    """
    import scipy.special  # lazy: scipy is not needed to import the package or read a study file

    return float(scipy.special.chdtri(n_outputs, probability))


def noise_covariance(noise: float | np.ndarray, n_outputs: int, name: str = "noise") -> np.ndarray:
    """A (p, p) covariance from a standard deviation (all outputs), one per output, or a covariance matrix."""
    arr = np.asarray(noise, dtype=float)
    if arr.ndim == 0 or arr.shape == (n_outputs,):
        std = np.full(n_outputs, float(arr)) if arr.ndim == 0 else arr
        with np.errstate(over="ignore"):
            variance = std**2
        if not np.all(np.isfinite(std)) or np.any(std < 0):
            raise SignalError(f"{name} = {noise!r}: standard deviations must be finite and >= 0")
        if not np.all(np.isfinite(variance)):
            raise SignalError(f"{name} = {noise!r}: a standard deviation this large has no finite variance; give "
                              "the sensor's noise in output units (below 1e150)")
        return np.diag(variance)
    if arr.shape != (n_outputs, n_outputs) or not np.all(np.isfinite(arr)) or not np.allclose(arr, arr.T):
        raise SignalError(f"{name} has shape {arr.shape}: give a number, {n_outputs} standard deviations or a "
                          f"symmetric {n_outputs}x{n_outputs} covariance")
    if np.linalg.eigvalsh(arr)[0] < -1e-12 * max(1.0, float(np.abs(arr).max())):
        raise SignalError(f"{name} covariance is not positive semidefinite")
    return arr


def _covariances(n_states: int, n_outputs: int, measurement_noise: float | np.ndarray,
                 disturbance_noise: float | np.ndarray | None, state_noise: np.ndarray | None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(R, Q_d, Q_x)`` of a filter from the ``for_model`` arguments (the defaults of the module docstring)."""
    p, n = n_outputs, n_states
    r = noise_covariance(measurement_noise, p, "measurement_noise")
    if disturbance_noise is None:  # a floor keeps the walk alive when R is zero (noise-free outputs)
        q_d = DISTURBANCE_NOISE_RATIO * (r + 1e-12 * max(1.0, float(np.trace(r))) * np.eye(p))
    else:
        q_d = noise_covariance(disturbance_noise, p, "disturbance_noise")
    q_x = np.zeros((n, n)) if state_noise is None else np.asarray(state_noise, dtype=float)
    if q_x.shape != (n, n) or not np.all(np.isfinite(q_x)):
        raise ControllerError(f"state_noise must be a finite {n}x{n} covariance (got shape {q_x.shape})")
    return r, q_d, q_x


class OutputDisturbanceFilter:
    """What both filters share: the augmented state ``z = [x, d]``, its covariance, and the gated correction.

    A subclass sets ``measurement_noise`` (R), ``disturbance_noise`` (Q_d) and ``state_noise`` (Q_x) and calls
    :meth:`_start`; its ``update`` predicts with :meth:`_predict` and corrects with :meth:`_correct`. Every step
    replaces the arrays it changes rather than writing into them, so a shallow copy of a filter runs on without
    changing the original (a session filters each reading on a copy: its next state).

    Attributes
    ----------
    gate
        The innovation gate on ``nis`` (:func:`gate_threshold`); infinite (no gating) when ``R`` is singular, as
        for noise-free outputs, where no reading can be judged improbable. Set it to ``np.inf`` to switch gating off.
    rejected
        Number of readings that failed the gate (including those that re-initialised the disturbance).
    resets
        Number of times a run of :data:`RESET_AFTER` rejections re-initialised the disturbance.
    last_rejected
        Whether the last reading failed the gate.
    last_nis
        The normalised innovation squared ``e' S^-1 e`` of the last reading (NaN before the first).
    """

    measurement_noise: np.ndarray
    disturbance_noise: np.ndarray
    state_noise: np.ndarray

    def _start(self, state: np.ndarray) -> None:
        """Start at ``state`` with ``d = 0``: the state known to within ``Q_x``, the disturbance to within
        ``R + Q_d`` (one reading's worth); the gate and its counters."""
        n, p = state.size, self.measurement_noise.shape[0]
        self._n = n
        self._z = np.concatenate([state, np.zeros(p)])
        self._P0_d = self.measurement_noise + self.disturbance_noise
        self._P = np.block([[self.state_noise, np.zeros((n, p))], [np.zeros((p, n)), self._P0_d]])
        self._Q = np.block([[self.state_noise, np.zeros((n, p))], [np.zeros((p, n)), self.disturbance_noise]])
        definite = np.linalg.eigvalsh(self.measurement_noise)[0] > 0
        self.gate = gate_threshold(p) if definite else np.inf
        self.rejected = 0
        self.resets = 0
        self.last_rejected = False
        self.last_nis = float("nan")
        self._run = 0

    def _predict(self, state: np.ndarray, jacobian: np.ndarray) -> None:
        """The predicted state (``d`` carried over) and ``P+ = F P F' + Q`` with ``F = diag(jacobian, I)``."""
        n, p = self._n, self.measurement_noise.shape[0]
        f = np.block([[jacobian, np.zeros((n, p))], [np.zeros((p, n)), np.eye(p)]])
        self._z = np.concatenate([state, self._z[n:]])
        self._P = f @ self._P @ f.T + self._Q

    def _correct(self, innovation: np.ndarray, h: np.ndarray) -> bool:
        """Correct with ``innovation`` ``e`` (measured minus predicted output) and output Jacobian ``h`` (p, n + p)
        unless the gate rejects it; return whether the reading was used through the gain.

        The covariance update is Joseph's form ``(I - K H) P (I - K H)' + K R K'``, symmetric and positive
        semidefinite whatever the rounding. A rejected reading leaves the prediction as it is; the
        :data:`RESET_AFTER`-th in a row sets ``d`` to ``d + e`` (the output the model misses) and its covariance to
        the initial ``R + Q_d``, uncorrelated with the state.
        """
        r = self.measurement_noise
        s = h @ self._P @ h.T + r
        with np.errstate(over="ignore"):  # an absurd reading (1e300) gives an infinite nis: rejected
            nis = float(innovation @ np.linalg.solve(s, innovation))
        self.last_nis = nis
        if not nis <= self.gate:
            self.rejected += 1
            self.last_rejected = True
            self._run += 1
            if self._run >= RESET_AFTER:
                n, p = self._n, innovation.size
                self._z = np.concatenate([self._z[:n], self._z[n:] + innovation])
                self._P = np.block([[self._P[:n, :n], np.zeros((n, p))], [np.zeros((p, n)), self._P0_d]])
                self.resets += 1
                self._run = 0
            return False
        self.last_rejected = False
        self._run = 0
        gain = np.linalg.solve(s, h @ self._P).T  # P H' S^-1 (S and P symmetric)
        self._z = self._z + gain @ innovation
        joseph = np.eye(self._z.size) - gain @ h
        self._P = joseph @ self._P @ joseph.T + gain @ r @ gain.T
        return True

    @property
    def disturbance(self) -> np.ndarray:
        """The estimated output disturbance ``d`` (output units)."""
        return self._z[self._n :].copy()

    @property
    def covariance(self) -> np.ndarray:
        """The covariance of the estimate ``[x, d]`` (n + p, n + p) after the last update."""
        return self._P.copy()


@dataclass
class KalmanFilter(OutputDisturbanceFilter):
    """Kalman filter of the deviation state ``x`` and the output disturbance ``d`` of a linear model.

    Build it with :meth:`for_model`. :meth:`update` takes the input applied over the interval that just ended
    (None at the first sample) and the measured output, and returns the absolute state estimate and the filtered
    absolute output ``y0 + C x + D (u_applied - u0) + d``. Gating and its counters: :class:`OutputDisturbanceFilter`.
    """

    disc: DiscreteSensitivityModel
    x0: np.ndarray
    measurement_noise: np.ndarray
    disturbance_noise: np.ndarray
    state_noise: np.ndarray

    def __post_init__(self) -> None:
        p = self.disc.n_outputs
        self._H = np.hstack([self.disc.C, np.eye(p)])
        self._D = np.asarray(self.disc.D, dtype=float).reshape(p, self.disc.n_inputs)
        # the experiment starts at the known steady state; the disturbance is unknown to within the walk's size
        self._start(np.zeros(self.disc.n_states))

    @classmethod
    def for_model(cls, disc: DiscreteSensitivityModel, x0: np.ndarray, measurement_noise: np.ndarray,
                  disturbance_noise: float | np.ndarray | None = None,
                  state_noise: np.ndarray | None = None) -> KalmanFilter:
        """The filter of a discrete model started at its steady state ``x0`` (absolute).

        Parameters
        ----------
        disc
            The controller's discrete model (``DoeMpc.disc``).
        x0
            The absolute steady state the experiment starts from.
        measurement_noise
            Output-noise covariance ``R`` (p, p), in output units squared (or standard deviations).
        disturbance_noise
            Random-walk covariance ``Q_d`` of the output disturbance per sample; default
            :data:`DISTURBANCE_NOISE_RATIO` ``* R``.
        state_noise
            Process-noise covariance ``Q_x`` (n, n) of the state; default zero.
        """
        r, q_d, q_x = _covariances(disc.n_states, disc.n_outputs, measurement_noise, disturbance_noise, state_noise)
        return cls(disc, np.asarray(x0, dtype=float), r, q_d, q_x)

    def update(self, u_applied: np.ndarray | None, y_measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predict over the interval that ended with ``u_applied`` (skip at the first sample), correct with
        ``y_measured`` unless the gate rejects it.

        Parameters
        ----------
        u_applied
            The absolute input held over the interval that just ended; None at the first sample (the start input
            ``u0``, no prediction).
        y_measured
            The absolute measured output (p,).

        Returns
        -------
        x, y
            The absolute state estimate (n,) and the filtered absolute output (p,).
        """
        disc = self.disc
        y_measured = np.atleast_1d(np.asarray(y_measured, dtype=float))
        if u_applied is None:
            du = np.zeros(disc.n_inputs)
        else:
            du = np.atleast_1d(np.asarray(u_applied, dtype=float)) - disc.u0
            self._predict(disc.Ad @ self._z[: self._n] + disc.Bd @ du, disc.Ad)
        feedthrough = disc.y0 + self._D @ du
        self._correct(y_measured - feedthrough - self._H @ self._z, self._H)
        return self.x0 + self._z[: self._n], feedthrough + self._H @ self._z


@dataclass(eq=False)
class ExtendedKalmanFilter(OutputDisturbanceFilter):
    """Extended Kalman filter of the absolute state ``x`` and the output disturbance ``d`` of a nonlinear model.

    Build it with :meth:`for_model`; the same interface and disturbance model as :class:`KalmanFilter`. The
    prediction integrates the model over one sample, ``x+ = model.transition(x, u_applied, dt)``, and propagates the
    covariance with that step's Jacobian; the correction linearises the output at the prediction,
    ``H = [dg/dx (x, u_applied), I]``, and the filtered output is ``g(x, u_applied) + d`` at the corrected state.
    ``x0`` and ``u0`` are the start state and input (the input held before the first sample); the covariances
    ``R`` (p, p), ``Q_d`` (p, p) and ``Q_x`` (n, n) are per sample, ``dt`` in the model's time unit.
    """

    model: GreyBoxModel
    dt: float
    x0: np.ndarray
    u0: np.ndarray
    measurement_noise: np.ndarray
    disturbance_noise: np.ndarray
    state_noise: np.ndarray

    def __post_init__(self) -> None:
        self._start(np.array(self.x0, dtype=float))

    @classmethod
    def for_model(cls, model: GreyBoxModel, dt: float | None, measurement_noise: float | np.ndarray,
                  disturbance_noise: float | np.ndarray | None = None,
                  state_noise: np.ndarray | None = None) -> ExtendedKalmanFilter:
        """The filter of a nonlinear model, started at the model's start state with its start input ``u0``.

        Parameters
        ----------
        model
            A nonlinear model with ``transition``, ``measurement`` and ``operating_point``
            (``GreyBoxModel.nonlinear``).
        dt
            Sample time; None: the model's own (``info.sample_time_s``).
        measurement_noise, disturbance_noise, state_noise
            As for :meth:`KalmanFilter.for_model`.

        Raises
        ------
        ControllerError
            If the model is not nonlinear (use :class:`KalmanFilter`: exact discretisation, no linearisation).
        """
        if not getattr(model, "is_nonlinear", False) or not hasattr(model, "transition"):
            raise ControllerError(f"ExtendedKalmanFilter is for nonlinear models; {type(model).__name__} is linear: "
                                  "use KalmanFilter (or filter_for)")
        op = model.operating_point()
        x0, u0 = np.array(op.x0, dtype=float), np.array(op.u0, dtype=float)
        p = np.atleast_1d(op.y0).size
        r, q_d, q_x = _covariances(x0.size, p, measurement_noise, disturbance_noise, state_noise)
        return cls(model, sample_time(model, dt), x0, u0, r, q_d, q_x)

    def update(self, u_applied: np.ndarray | None, y_measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`KalmanFilter.update`: the absolute state estimate (n,) and the filtered absolute output
        ``g(x, u_applied) + d`` (p,)."""
        model, n = self.model, self._n
        y_measured = np.atleast_1d(np.asarray(y_measured, dtype=float))
        if u_applied is None:
            u = self.u0
        else:
            u = np.atleast_1d(np.asarray(u_applied, dtype=float))
            self._predict(*model.transition(self._z[:n], u, self.dt))
        y_model, jac = model.measurement(self._z[:n], u)
        h = np.hstack([jac, np.eye(y_model.size)])
        if self._correct(y_measured - y_model - self._z[n:], h):
            y_model = model.output(self._z[:n], u=u)[0]  # at the corrected state
        return self._z[:n].copy(), y_model + self._z[n:]


def filter_for(source: object, measurement_noise: float | np.ndarray | None = None, dt: float | None = None,
               disturbance_noise: float | np.ndarray | None = None, state_noise: np.ndarray | None = None
               ) -> KalmanFilter | ExtendedKalmanFilter:
    """The filter for a controller or a model: :class:`ExtendedKalmanFilter` if it is nonlinear, else
    :class:`KalmanFilter` (on the exact discretisation), started at the model's start.

    Parameters
    ----------
    source
        A :class:`~doe_mpc_cvx.control.controller.DoeMpc` (its model, ``dt``, discrete model and ``sigma``), or a
        model.
    measurement_noise
        ``R`` (standard deviation(s) or covariance); default the controller's ``sigma`` (required for a model).
    dt
        Sample time for a model; default the model's own. Ignored for a controller (its ``dt``).
    disturbance_noise, state_noise
        As for :meth:`KalmanFilter.for_model`.
    """
    controller = hasattr(source, "disc") and hasattr(source, "model") and hasattr(source, "sigma")
    model = source.model if controller else source
    if measurement_noise is None:
        if not controller:
            raise ControllerError("filter_for(model) needs measurement_noise= (a standard deviation or covariance)")
        measurement_noise = source.sigma
    dt = source.dt if controller else dt
    if getattr(model, "is_nonlinear", False):
        return ExtendedKalmanFilter.for_model(model, dt, measurement_noise, disturbance_noise, state_noise)
    disc = source.disc if controller else discretise(model, None, dt)
    return KalmanFilter.for_model(disc, model.operating_point().x0, measurement_noise, disturbance_noise, state_noise)
