"""Stepping a model sample by sample from its start (steady or given), with its parameter sensitivities (eqs. 7a-7d).

:class:`ModelSimulator` is used twice in an experiment: as the plant of a simulation (exact ZOH for a linear model,
RK4 within the ZOH interval for a nonlinear one) and as the controller's own sensitivity-model copy, driven by the
input actually applied, that an :class:`~doe_mpc_cvx.control.session.ExperimentSession` keeps between samples.
"""

from __future__ import annotations

import numpy as np

from ..errors import SignalError
from ..maths.sensitivity import discretise, output_sensitivities
from ..maths.signals import polarization_curve
from ..models import CathodeModel, LinearGreyBoxModel


class ModelSimulator:
    """A model started at its start point, stepped by exact ZOH (linear) or RK4 (nonlinear), with sensitivities.

    ``x`` is the absolute state; ``xi`` (P, n) the total state sensitivities for a nonlinear model (from
    ``dx0/dtheta``) and the deviation sensitivities of eq. (7c) for a linear one (from 0). ``u`` is the input held
    over the last interval (``u0`` at the start), which an output with a feedthrough sees.

    Parameters
    ----------
    model
        The model to step (its parameters are the ones whose sensitivities are propagated).
    params
        Names of the parameters whose sensitivities are propagated.
    dt
        Sample time in seconds (the input is held over each sample).
    """

    def __init__(self, model: LinearGreyBoxModel, params: tuple[str, ...], dt: float) -> None:
        self.model, self.dt = model, dt
        self.nonlinear = bool(getattr(model, "is_nonlinear", False))
        op = model.operating_point()
        self.x = np.array(op.x0, dtype=float)
        self.u = np.array(op.u0, dtype=float)
        if self.nonlinear:
            self.index = [model.param_names.index(name) for name in params]
            self.full_xi = model.steady_state_sensitivity()
            self.xi = self.full_xi[self.index]
        else:
            self.disc = discretise(model, params, dt)
            self.x0 = self.x.copy()
            self.xi = np.zeros((len(params), self.disc.n_states))
        self._xs = self.x.copy()

    def start_increment(self) -> tuple[np.ndarray, np.ndarray]:
        """The state and sensitivity increments ``(dx (n,), dxi (P, n))`` of one sample at the start input from
        the start: zero at a steady start, the free drift at a start given with ``steady_state=False`` (the
        velocity form's increments of the first step, eq. 18)."""
        if not self.nonlinear or getattr(self.model, "steady_state", True):
            return np.zeros_like(self.x), np.zeros_like(self.xi)
        x1, xi1 = self.model.rk4_step(self.x, self.u, self.dt, self.full_xi)
        return x1 - self.x, (xi1 - self.full_xi)[self.index]

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The next absolute state after input ``u`` held for ``dt``."""
        if self.nonlinear:
            return self.model.rk4_step(x, u, self.dt)[0]
        disc = self.disc
        return self.x0 + disc.Ad @ (x - self.x0) + disc.Bd @ (u - disc.u0)

    def output(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The absolute output at absolute state ``x`` after input ``u`` (the feedthrough's)."""
        if self.nonlinear:
            return self.model.output(x, u=u)[0]
        disc = self.disc
        return disc.y0 + disc.C @ (x - self.x0) + disc.D @ (u - disc.u0)

    def step_sensitivity(self, u: np.ndarray) -> np.ndarray:
        """Advance the model's own state and sensitivities by input ``u``; return the new ``xi`` (P, n)."""
        self.u = u
        if self.nonlinear:
            self._xs, self.full_xi = self.model.rk4_step(self._xs, u, self.dt, self.full_xi)
            self.xi = self.full_xi[self.index]
            return self.xi
        disc, x_dev = self.disc, self._xs - self.x0
        u_dev = u - disc.u0
        self.xi = disc.Ad_th @ x_dev + self.xi @ disc.Ad.T + disc.Bd_th @ u_dev  # eq. (7c), uses x_k
        self._xs = self.x0 + disc.Ad @ x_dev + disc.Bd @ u_dev  # eq. (7a)
        return self.xi

    def psi(self, xi: np.ndarray) -> np.ndarray:
        """Total output sensitivities (P, p) of the model's own state with state sensitivities ``xi``."""
        if self.nonlinear:
            _, psi = self.model.output(self._xs, self.full_xi, self.u)
            return psi[self.index]
        disc = self.disc
        return disc.psi0 + disc.C_th @ (self._xs - self.x0) + xi @ disc.C.T + disc.D_th @ (self.u - disc.u0)


def check_finite(quantity: str, rows: np.ndarray, dt: float, first_sample: int = 1) -> None:
    """Raise :class:`SignalError` naming the quantity, the sample and its time at the first non-finite row.

    ``rows`` has one row per sample, from sample ``first_sample`` on (sample ``k`` is at ``t = k dt``).
    """
    if np.isfinite(rows).all():  # the usual case, in one test
        return
    finite = np.isfinite(rows).all(axis=1)
    row = int(np.flatnonzero(~finite)[0])
    sample = first_sample + row
    raise SignalError(f"{quantity} is {rows[row].tolist()} at sample {sample} (t = {sample * dt:g} s): not finite; "
                      "check the plant model and its parameters, the sensor signal or the reference for NaN or inf")


def output_response(model: LinearGreyBoxModel, u: np.ndarray, dt: float) -> np.ndarray:
    """Output ``y_1 .. y_N`` of the model for absolute inputs ``u_0 .. u_{N-1}`` (shape (N,) or (N, m)) from its
    start: exact (ZOH) for a linear model, the RK4 simulation of a nonlinear one; shape (N,) for one
    output, else (N, p)."""
    if getattr(model, "is_nonlinear", False):
        y, _ = output_sensitivities(model, u, model.param_names[:1], dt)
    else:
        y, _ = discretise(model, model.param_names[0], dt).simulate(u)
    return y[:, 0] if y.shape[1] == 1 else y


def benchmark_reference(model: LinearGreyBoxModel, dt: float) -> np.ndarray:
    """The cathode's default reference: the pressure response of its polarization-curve benchmark.

    Only the cathode has a benchmark experiment; any other model raises :class:`SignalError` (give a reference).
    """
    if not isinstance(model, CathodeModel):
        raise SignalError(f"{type(model).__name__} has no benchmark experiment to take a default reference from: "
                          "give reference= (absolute outputs, one row per sample)")
    return output_response(model, polarization_curve(model, dt=dt), dt)
