"""Closed loop of DOE MPC and a simulated plant, and the disturbances of the paper (section 3).

The plant is the exact zero-order-hold model with the "true" parameters (by default the controller's guess).
The controller is an :class:`~doe_mpc_cvx.control.session.ExperimentSession`, as on a bench: it gets the plant's state
and output; the sensitivity part of its augmented state (eq. 18) comes from a copy of its own model driven by the
input actually applied. The stack current is ``clip(u_cmd + d, u_min, u_max)`` with ``d`` an input disturbance
the controller does not know. :class:`ClosedLoopResult`, :func:`output_response` and :func:`benchmark_reference`
are re-exported here from :mod:`~doe_mpc_cvx.control.result` and :mod:`~doe_mpc_cvx.control.simulator`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..models import Limits, LinearGreyBoxModel
from .estimator import noise_covariance
from .result import ClosedLoopResult
from .session import ExperimentSession, Observer, Retune
from .simulator import ModelSimulator, benchmark_reference, output_response

if TYPE_CHECKING:
    from .controller import DoeMpc

__all__ = ["ClosedLoopResult", "InputStep", "applied_current", "benchmark_reference", "describe_disturbance",
           "output_response", "run_closed_loop"]


@dataclass(frozen=True)
class InputStep:
    """An input step of ``amplitude`` (in the input's unit: A for the cathode) from time ``t`` (in the model's time
    unit: s for the cathode) on, added to every input and unknown to the controller (paper section 3)."""

    t: float = 70.0
    amplitude: float = -50.0

    def values(self, n_steps: int, dt: float) -> np.ndarray:
        """The disturbance at samples ``0 .. n_steps-1``; it acts from the first sample with ``k dt >= t``."""
        first = int(np.ceil(self.t / dt - 1e-9))
        d = np.zeros(n_steps)
        d[max(first, 0) :] = self.amplitude
        return d

    def describe(self, unit: str = "", time_unit: str = "s") -> str:
        """``step -50 A at 70 s``: the amplitude in the inputs' ``unit`` (none where empty), the time in
        ``time_unit``."""
        amplitude = f"{self.amplitude:g} {unit}".rstrip()
        return f"step {amplitude} at {self.t:g} {time_unit}"


def describe_disturbance(disturbance: InputStep | None, unit: str = "", time_unit: str = "s") -> str:
    """``none`` or the disturbance's short description in the inputs' ``unit`` and ``time_unit``, as in
    ``summary.csv``."""
    return "none" if disturbance is None else disturbance.describe(unit, time_unit)


def common_input_unit(model: LinearGreyBoxModel) -> str:
    """The unit of a model's inputs where they share one (the disturbance is added to every input), else none."""
    units = set(getattr(getattr(model, "info", None), "input_units", ()) or ())
    return units.pop() if len(units) == 1 else ""


def applied_current(u_cmd: np.ndarray, disturbance: InputStep | None, limits: Limits, dt: float) -> np.ndarray:
    """The input a plant applies, ``clip(u_cmd + d, u_min, u_max)``, for a command sequence (open loop, e.g. the
    benchmark): shape (N,) for one input (the cathode's stack current) or (N, m), the step added to every input."""
    u_cmd = np.asarray(u_cmd, dtype=float)
    n_inputs = 1 if u_cmd.ndim == 1 else u_cmd.shape[1]
    d = np.zeros(u_cmd.shape[0]) if disturbance is None else disturbance.values(u_cmd.shape[0], dt)
    u_min, u_max, _ = limits.inputs(n_inputs)
    if u_cmd.ndim == 1:
        return np.clip(u_cmd + d, u_min[0], u_max[0])
    return np.clip(u_cmd + d[:, None], u_min, u_max)


def run_closed_loop(
    model: LinearGreyBoxModel,
    controller: DoeMpc,
    disturbance: InputStep | None = None,
    reference: np.ndarray | None = None,
    n_steps: int | None = None,
    plant: LinearGreyBoxModel | None = None,
    retune: Retune | None = None,
    noise: float | np.ndarray | None = None,
    seed: int = 0,
    observer: Observer = "auto",
) -> ClosedLoopResult:
    """Simulate the DOE MPC on the plant for ``n_steps`` samples from the model's start (steady or given).

    A plain loop of a plant and an :class:`~doe_mpc_cvx.control.session.ExperimentSession`, the same object a bench
    runs: the plant applies ``clip(u_cmd + d, u_min, u_max)``, the session gets the measured output (and, without
    ``noise``, the exact state) and, under a disturbance, the applied input (without one it is the command, which
    the session already holds). Linear plants are simulated exactly (ZOH), nonlinear ones
    by their equations (RK4 within the ZOH interval); a nonlinear controller model is re-linearised at every step
    (successive linearisation, :meth:`DoeMpc.linearise`). The reported information is the plant's, along the
    applied input, and ``y`` is the plant's noise-free output.

    Parameters
    ----------
    model
        The controller's model (its parameter guess); for the cathode also gives the default reference. The
        session's sensitivity-model copy is ``controller.model``.
    controller
        A compiled :class:`DoeMpc`.
    disturbance
        Input disturbance unknown to the controller (added to every input), or None.
    reference, n_steps
        As for :class:`~doe_mpc_cvx.control.session.ExperimentSession`: the absolute output reference (default, the
        cathode only: the benchmark's response) and the experiment's length (default the reference's).
    plant
        The true plant; default ``model`` (no mismatch).
    retune
        Optional adaptive hook ``retune(k, u_applied[:k], y[:k])`` called before step ``k``: a controller it returns
        takes over (:class:`~doe_mpc_cvx.control.session.ExperimentSession`).
    noise
        Measurement noise on what the controller sees: a standard deviation (every output), one per output or a
        covariance, in output units (Pa for the cathode), drawn from ``seed``. With noise the controller gets the
        outputs only and ``observer`` gives its state (a Kalman filter's noise covariance is this one); without
        (None, the default) it measures the plant's state exactly.
    seed
        Seed of the measurement noise.
    observer
        ``"auto"``, ``"kalman"`` or ``"output"``: the session's observer when the state is not measured.
    """
    dt = controller.dt
    plant = plant or model
    if reference is None and controller.n_outputs == 1:
        reference = benchmark_reference(model, dt)
    p = controller.n_outputs
    covariance = None if noise is None else noise_covariance(noise, p)
    session = ExperimentSession(controller, reference, n_steps=n_steps, retune=retune, observer=observer,
                                measurement_noise=covariance, plan_from="command")
    n = session.n_steps
    d = np.zeros(n) if disturbance is None else disturbance.values(n, dt)
    u_min, u_max, _ = controller.limits.inputs(controller.n_inputs)
    plant_sim = ModelSimulator(plant, controller.params, dt)
    if covariance is not None:  # the sensor: N(0, covariance) added to the plant's output, a draw per sample
        lam, vec = np.linalg.eigh(covariance)
        root, rng = vec * np.sqrt(np.clip(lam, 0.0, None)), np.random.default_rng(seed)
    x = plant_sim.x.copy()
    y = plant_sim.output(x, plant_sim.u)
    y_true = np.empty((n, p))

    def reading(y: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:  # the session's measurement
        return (y, x) if covariance is None else (y + root @ rng.standard_normal(y.size), None)

    held = None  # the input the plant held, where a disturbance makes it differ from the command
    for k in range(n):
        u_cmd = session.step(*reading(y, x), held)
        u_applied = np.minimum(np.maximum(u_cmd + d[k], u_min), u_max)  # np.clip, cheaper; shape (m,)
        x, y = plant_sim.step(x, u_applied)  # y is checked by the session's next step, as a bench's readings
        y_true[k] = y
        held = None if disturbance is None else u_applied  # else it is u_cmd exactly: u_cmd keeps the limits
    session.finish(*reading(y, x), held)
    time_unit = getattr(getattr(plant, "info", None), "time_unit", "s")
    result = session.result(plant, describe_disturbance(disturbance, common_input_unit(plant), time_unit),
                            None if disturbance is None else disturbance.t)
    return result if covariance is None else dataclasses.replace(result, y=y_true[:, 0] if p == 1 else y_true)
