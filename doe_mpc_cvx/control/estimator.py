"""Output feedback: a Kalman filter on the controller's model with an integrated output disturbance.

When the bench measures only the outputs of a model whose state is not its output (or the outputs are noisy), an
:class:`~doe_mpc_cvx.control.session.ExperimentSession` estimates the state with :class:`KalmanFilter`. The filter runs
on the controller's discrete deviation model (eq. 7a-7b) augmented by an output disturbance ``d`` that is a random
walk::

    x+ = Ad x + Bd (u - u0),   d+ = d,   y = y0 + C x + d + v,   v ~ N(0, R)

so a constant model error or unmeasured disturbance ends up in ``d`` and the filtered output ``y0 + C x + d``
follows the measured one without offset; the MPC's velocity form (eq. 18) then tracks offset-free. Defaults:
``R`` the controller's noise ``sigma`` (a simulation with ``noise=`` passes the noise it adds), the
disturbance's random walk ``Q_d = (0.1)^2 R`` per sample (a filter time constant of about ten samples), no
state noise (the state follows the model driven by the applied input, as the sensitivity copy does).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ControllerError, SignalError
from ..maths.sensitivity import DiscreteSensitivityModel

#: Default disturbance random walk per sample, relative to the measurement-noise covariance.
DISTURBANCE_NOISE_RATIO = 0.1**2


def noise_covariance(noise: float | np.ndarray, n_outputs: int, name: str = "noise") -> np.ndarray:
    """A (p, p) covariance from a standard deviation (all outputs), one per output, or a covariance matrix."""
    arr = np.asarray(noise, dtype=float)
    if arr.ndim == 0 or arr.shape == (n_outputs,):
        std = np.full(n_outputs, float(arr)) if arr.ndim == 0 else arr
        if not np.all(np.isfinite(std)) or np.any(std < 0):
            raise SignalError(f"{name} = {noise!r}: standard deviations must be finite and >= 0")
        return np.diag(std**2)
    if arr.shape != (n_outputs, n_outputs) or not np.all(np.isfinite(arr)) or not np.allclose(arr, arr.T):
        raise SignalError(f"{name} has shape {arr.shape}: give a number, {n_outputs} standard deviations or a "
                          f"symmetric {n_outputs}x{n_outputs} covariance")
    if np.linalg.eigvalsh(arr)[0] < -1e-12 * max(1.0, float(np.abs(arr).max())):
        raise SignalError(f"{name} covariance is not positive semidefinite")
    return arr


@dataclass
class KalmanFilter:
    """Kalman filter of the deviation state ``x`` and the output disturbance ``d`` (module docstring).

    Build it with :meth:`for_model`. :meth:`update` takes the input applied over the interval that just ended
    (None at the first sample) and the measured output, and returns the absolute state estimate and the filtered
    absolute output.
    """

    disc: DiscreteSensitivityModel
    x0: np.ndarray
    measurement_noise: np.ndarray
    disturbance_noise: np.ndarray
    state_noise: np.ndarray

    def __post_init__(self) -> None:
        n, p = self.disc.n_states, self.disc.n_outputs
        self._F = np.block([[self.disc.Ad, np.zeros((n, p))], [np.zeros((p, n)), np.eye(p)]])
        self._G = np.vstack([self.disc.Bd, np.zeros((p, self.disc.n_inputs))])
        self._H = np.hstack([self.disc.C, np.eye(p)])
        self._Q = np.block([[self.state_noise, np.zeros((n, p))], [np.zeros((p, n)), self.disturbance_noise]])
        self._z = np.zeros(n + p)
        # the experiment starts at the known steady state; the disturbance is unknown to within the walk's size
        self._P = np.block([[self.state_noise, np.zeros((n, p))],
                            [np.zeros((p, n)), self.measurement_noise + self.disturbance_noise]])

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
            Output-noise covariance ``R`` (p, p), in output units squared.
        disturbance_noise
            Random-walk covariance ``Q_d`` of the output disturbance per sample; default
            :data:`DISTURBANCE_NOISE_RATIO` ``* R``.
        state_noise
            Process-noise covariance ``Q_x`` (n, n) of the state; default zero.
        """
        n, p = disc.n_states, disc.n_outputs
        r = noise_covariance(measurement_noise, p, "measurement_noise")
        if disturbance_noise is None:  # a floor keeps the walk alive when R is zero (noise-free outputs)
            q_d = DISTURBANCE_NOISE_RATIO * (r + 1e-12 * max(1.0, float(np.trace(r))) * np.eye(p))
        else:
            q_d = noise_covariance(disturbance_noise, p, "disturbance_noise")
        q_x = np.zeros((n, n)) if state_noise is None else np.asarray(state_noise, dtype=float)
        if q_x.shape != (n, n) or not np.all(np.isfinite(q_x)):
            raise ControllerError(f"state_noise must be a finite {n}x{n} covariance (got shape {q_x.shape})")
        return cls(disc, np.asarray(x0, dtype=float), r, q_d, q_x)

    def update(self, u_applied: np.ndarray | None, y_measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predict over the interval that ended with ``u_applied`` (skip at the first sample), correct with
        ``y_measured``; return the absolute state estimate and the filtered absolute output."""
        disc = self.disc
        if u_applied is not None:
            self._z = self._F @ self._z + self._G @ (u_applied - disc.u0)
            self._P = self._F @ self._P @ self._F.T + self._Q
        h = self._H
        innovation = y_measured - disc.y0 - h @ self._z
        s = h @ self._P @ h.T + self.measurement_noise
        gain = np.linalg.solve(s, h @ self._P).T  # P H' S^-1 (S and P symmetric)
        self._z = self._z + gain @ innovation
        joseph = np.eye(self._z.size) - gain @ h
        self._P = joseph @ self._P @ joseph.T + gain @ self.measurement_noise @ gain.T
        x_dev = self._z[: disc.n_states]
        return self.x0 + x_dev, disc.y0 + h @ self._z

    @property
    def disturbance(self) -> np.ndarray:
        """The estimated output disturbance ``d`` (output units)."""
        return self._z[self.disc.n_states :].copy()
