"""Stepping a model sample by sample from its start (steady or given), with its parameter sensitivities (eqs. 7a-7d).

:class:`ModelSimulator` is used twice in an experiment: as the plant of a simulation (exact ZOH for a linear model,
RK4 within the ZOH interval for a nonlinear one) and as the controller's own sensitivity-model copy, driven by the
input actually applied, that an :class:`~doe_mpc_cvx.control.session.ExperimentSession` keeps between samples.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..errors import SignalError
from ..maths.sensitivity import discretise
from ..maths.signals import polarization_curve
from ..models import CathodeModel, LinearGreyBoxModel


class SensitivityCopy(NamedTuple):
    """The state of a model copy driven by the applied input (eqs. 7a-7d): absolute state ``x``, the chosen
    parameters' state sensitivities ``xi`` (P, n), the input ``u`` held over the last interval and the total output
    sensitivities ``psi`` (P, p) there; ``full_xi`` is every parameter's (a nonlinear model's RK4 propagates them
    all), else None. Immutable: a step makes a new one."""

    x: np.ndarray
    xi: np.ndarray
    u: np.ndarray
    psi: np.ndarray
    full_xi: np.ndarray | None


class ModelSimulator:
    """A model started at its start point, stepped by exact ZOH (linear) or RK4 (nonlinear), with sensitivities.

    As a plant, :meth:`step` and :meth:`output` map an absolute state and input to the next state and the output.
    As the controller's sensitivity-model copy, :meth:`start_copy` and :meth:`advance` give a
    :class:`SensitivityCopy`: ``xi`` holds the total state sensitivities for a nonlinear model (from
    ``dx0/dtheta``) and the deviation sensitivities of eq. (7c) for a linear one (from 0). ``x`` and ``u`` are the
    start state and the start input (``u0``, which an output with a feedthrough sees).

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
            return
        disc = self.disc = discretise(model, params, dt)
        self.x0 = self.x.copy()
        n, n_p, p = disc.n_states, len(params), disc.n_outputs
        self._n, self._n_xi = n, n + n_p * n  # the state's and the state sensitivities' ends in a deviation vector
        # eqs. (7a, 7c) and then (7d) as one matrix on the deviations [x - x0, xi (parameter-major), u - u0]: the
        # next ones, then the output sensitivities' deviations from psi0 at them
        eye = np.eye(n_p)
        advance = np.block([[disc.Ad, np.zeros((n, n_p * n)), disc.Bd],
                            [disc.Ad_th.reshape(n_p * n, n), np.kron(eye, disc.Ad), disc.Bd_th.reshape(n_p * n, -1)]])
        psi = np.hstack([disc.C_th.reshape(n_p * p, n), np.kron(eye, disc.C)])
        feedthrough = np.hstack([np.zeros((n_p * p, advance.shape[1] - disc.n_inputs)), disc.D_th.reshape(n_p * p, -1)])
        self._advance = np.vstack([advance, psi @ advance + feedthrough])
        self._plant = np.block([[disc.Ad, disc.Bd], [disc.C @ disc.Ad, disc.C @ disc.Bd + disc.D]])  # (step)

    def start_copy(self) -> SensitivityCopy:
        """The model copy at the start: the start state and input, the start's sensitivities."""
        if self.nonlinear:
            return self._nonlinear_copy(self.x.copy(), self.u.copy(), self.model.steady_state_sensitivity())
        return SensitivityCopy(self.x.copy(), np.zeros((len(self.disc.params), self.disc.n_states)), self.u.copy(),
                               self.disc.psi0.copy(), None)

    def start_increment(self) -> tuple[np.ndarray, np.ndarray]:
        """The state and sensitivity increments ``(dx (n,), dxi (P, n))`` of one sample at the start input from
        the start: zero at a steady start, the free drift at a start given with ``steady_state=False`` (the
        velocity form's increments of the first step, eq. 18)."""
        start = self.start_copy()
        if not self.nonlinear or getattr(self.model, "steady_state", True):
            return np.zeros_like(start.x), np.zeros_like(start.xi)
        x1, xi1 = self.model.rk4_step(start.x, start.u, self.dt, start.full_xi)
        return x1 - start.x, (xi1 - start.full_xi)[self.index]

    def step(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next absolute state after input ``u`` held for ``dt``, and the absolute output there (the
        feedthrough's of ``u``)."""
        if self.nonlinear:
            x_next = self.model.rk4_step(x, u, self.dt)[0]
            return x_next, self.model.output(x_next, u=u)[0]
        n = self._n
        moved = self._plant @ np.concatenate((x - self.x0, u - self.disc.u0))  # [x+ - x0; y+ - y0] in one product
        return self.x0 + moved[:n], self.disc.y0 + moved[n:]

    def output(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The absolute output at absolute state ``x`` after input ``u`` (the feedthrough's)."""
        if self.nonlinear:
            return self.model.output(x, u=u)[0]
        disc = self.disc
        return disc.y0 + disc.C @ (x - self.x0) + disc.D @ (u - disc.u0)

    def advance(self, copy: SensitivityCopy, u: np.ndarray) -> SensitivityCopy:
        """The model copy after input ``u`` held for one sample (eqs. 7a, 7c) and its output sensitivities (7d)."""
        if self.nonlinear:
            x, full_xi = self.model.rk4_step(copy.x, u, self.dt, copy.full_xi)
            return self._nonlinear_copy(x, u, full_xi)
        disc, n, n_xi = self.disc, self._n, self._n_xi
        moved = self._advance @ np.concatenate((copy.x - self.x0, copy.xi.ravel(), u - disc.u0))  # (7c) uses x_k
        psi = disc.psi0 + moved[n_xi:].reshape(disc.psi0.shape)
        return SensitivityCopy(self.x0 + moved[:n], moved[n:n_xi].reshape(copy.xi.shape), u, psi, None)

    def _nonlinear_copy(self, x: np.ndarray, u: np.ndarray, full_xi: np.ndarray) -> SensitivityCopy:
        _, psi = self.model.output(x, full_xi, u)
        return SensitivityCopy(x, full_xi[self.index], u, psi[self.index], full_xi)


def check_finite(quantity: str, rows: np.ndarray, dt: float, first_sample: int = 1) -> None:
    """Raise :class:`SignalError` naming the quantity, the sample and its time at the first non-finite row.

    ``rows`` has one row per sample, from sample ``first_sample`` on (sample ``k`` is at ``t = k dt``).
    """
    if math.isfinite(np.add.reduce(rows, axis=None)) or np.isfinite(rows).all():  # the usual case, in one sum
        return
    finite = np.isfinite(rows).all(axis=1)
    row = int(np.flatnonzero(~finite)[0])
    sample = first_sample + row
    raise SignalError(f"{quantity} is {rows[row].tolist()} at sample {sample} (t = {sample * dt:g} s): not finite; "
                      "check the plant model and its parameters, the sensor signal or the reference for NaN or inf")


def output_response(model: LinearGreyBoxModel, u: np.ndarray, dt: float) -> np.ndarray:
    """Output ``y_1 .. y_N`` of the model for absolute inputs ``u_0 .. u_{N-1}`` (shape (N,) or (N, m)) from its
    start: exact (ZOH) for a linear model, the RK4 simulation of a nonlinear one (as a plant, without
    sensitivities); shape (N,) for one output, else (N, p)."""
    if getattr(model, "is_nonlinear", False):
        sim = ModelSimulator(model, (), dt)
        x, rows = sim.x, []
        for u_k in np.reshape(np.asarray(u, dtype=float), (len(u), -1)):
            x, y_k = sim.step(x, u_k)
            rows.append(y_k)
        y = np.array(rows)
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
