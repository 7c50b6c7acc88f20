"""Closed loop of DOE MPC and plant, disturbances, and the result object (paper section 3).

The plant is the exact zero-order-hold model with the "true" parameters (by default the controller's guess).
The controller measures the plant state and output; the sensitivity part of its augmented state (eq. 18) comes
from a copy of its own model driven by the current actually applied. The stack current is
``clip(u_cmd + d, u_min, u_max)`` with ``d`` an input disturbance the controller does not know.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from .errors import SignalError
from .models import LinearGreyBoxModel
from .mpc import DoeMpc, Limits
from .sensitivity import DiscreteSensitivityModel, discretise
from .signals import polarization_curve

if TYPE_CHECKING:
    from matplotlib.figure import Figure


@dataclass(frozen=True)
class InputStep:
    """An input step of ``amplitude`` (A) from time ``t`` (s) on, unknown to the controller (paper section 3)."""

    t: float = 70.0
    amplitude: float = -50.0

    def values(self, n_steps: int, dt: float) -> np.ndarray:
        """The disturbance at samples ``0 .. n_steps-1``; it acts from the first sample with ``k dt >= t``."""
        first = int(np.ceil(self.t / dt - 1e-9))
        d = np.zeros(n_steps)
        d[max(first, 0) :] = self.amplitude
        return d

    def describe(self) -> str:
        return f"step {self.amplitude:g} A at {self.t:g} s"


def describe_disturbance(disturbance: InputStep | None) -> str:
    """``none`` or the disturbance's short description, as in ``summary.csv``."""
    return "none" if disturbance is None else disturbance.describe()


def applied_current(u_cmd: np.ndarray, disturbance: InputStep | None, limits: Limits, dt: float) -> np.ndarray:
    """Stack current ``clip(u_cmd + d, u_min, u_max)`` for a command sequence (open loop, e.g. the benchmark)."""
    u_cmd = np.asarray(u_cmd, dtype=float)
    d = np.zeros_like(u_cmd) if disturbance is None else disturbance.values(u_cmd.size, dt)
    return np.clip(u_cmd + d, limits.u_min, limits.u_max)


def output_response(model: LinearGreyBoxModel, u: np.ndarray, dt: float) -> np.ndarray:
    """Exact output ``y_1 .. y_N`` of the model for absolute inputs ``u_0 .. u_{N-1}`` from its operating point."""
    y, _ = discretise(model, model.param_names[0], dt).simulate(u)
    return y[:, 0]


@dataclass(frozen=True)
class ClosedLoopResult:
    """One closed-loop experiment: sample ``k`` is at ``t = k dt``; ``y[k]`` is the output after ``u[k]``.

    ``fisher`` is computed from the current actually applied (``u``), with the plant's exact sensitivity model
    and ``sigma = 1`` output unit, never from the controller's predictions.
    """

    param: str
    dt: float
    u_cmd: np.ndarray
    u: np.ndarray
    y: np.ndarray
    y_ref: np.ndarray
    psi: np.ndarray
    slack_kpa: np.ndarray
    solve_times_s: np.ndarray
    status: tuple[str, ...]
    fisher: float
    disturbance: str
    disturbance_t: float | None
    theta: float
    plant: LinearGreyBoxModel
    limits: Limits = field(default_factory=Limits)

    @property
    def n_steps(self) -> int:
        return int(self.u.size)

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.n_steps) * self.dt

    @property
    def solver_failures(self) -> int:
        return int(sum(not s.startswith("optimal") for s in self.status))

    @property
    def tracking_rmse_kpa(self) -> float:
        return float(np.sqrt(np.mean((self.y - self.y_ref) ** 2)) / 1000.0)

    @property
    def max_slack_kpa(self) -> float:
        return float(np.nanmax(self.slack_kpa)) if self.slack_kpa.size else 0.0

    def to_frame(self) -> pd.DataFrame:
        """One row per sample: time, commanded and applied current, output and reference, sensitivity, solver."""
        return pd.DataFrame(
            {
                "t_s": self.t,
                "u_cmd": self.u_cmd,
                "u": self.u,
                "t_next_s": self.t + self.dt,
                "y": self.y,
                "y_ref": self.y_ref,
                f"psi_{self.param}": self.psi,
                "slack_kpa": self.slack_kpa,
                "solve_ms": self.solve_times_s * 1e3,
                "status": list(self.status),
            }
        )

    def plot(self, benchmark_u: np.ndarray | None = None) -> Figure:
        """The paper's Fig. 2 layout: pressure with reference, current, sensitivity; returns the figure.

        ``benchmark_u`` (the benchmark's applied current) adds the benchmark's current and sensitivity.
        """
        from .plots import plot_closed_loop

        return plot_closed_loop(self, benchmark_u=benchmark_u)


def _replay_sensitivity(sens: DiscreteSensitivityModel, u_applied: np.ndarray) -> tuple[np.ndarray, ...]:
    """Deviation state ``x_k`` and sensitivity states ``xi_k``, ``xi_{k-1}`` after the applied inputs (eqs. 7a, 7c)."""
    xm = np.zeros(sens.n_states)
    xi = np.zeros((1, sens.n_states))
    xi_prev = xi.copy()
    for u_k in u_applied:
        u_dev = np.atleast_1d(u_k) - sens.u0
        xi_prev = xi
        xi = sens.Ad_th @ xm + xi @ sens.Ad.T + sens.Bd_th @ u_dev
        xm = sens.Ad @ xm + sens.Bd @ u_dev
    return xm, xi, xi_prev


def benchmark_reference(model: LinearGreyBoxModel, dt: float) -> np.ndarray:
    """Default reference: the pressure response of the polarization-curve benchmark (DESIGN.md section 6)."""
    return output_response(model, polarization_curve(model, dt=dt), dt)


def run_closed_loop(
    model: LinearGreyBoxModel,
    controller: DoeMpc,
    disturbance: InputStep | None = None,
    reference: np.ndarray | None = None,
    n_steps: int | None = None,
    plant: LinearGreyBoxModel | None = None,
    retune: Callable[[int, np.ndarray, np.ndarray], DoeMpc | None] | None = None,
) -> ClosedLoopResult:
    """Simulate the DOE MPC on the plant for ``n_steps`` samples from the steady operating point.

    Parameters
    ----------
    model
        The controller's model (its parameter guess); also gives the default reference.
    controller
        A compiled :class:`DoeMpc`.
    disturbance
        Input disturbance unknown to the controller, or None.
    reference
        Absolute output reference for samples ``1 .. n_steps`` and the horizon's preview beyond (held at its last
        value where it ends); default: the benchmark's pressure response.
    n_steps
        Experiment length; default: the reference's length (1560 samples for the benchmark).
    plant
        The true plant; default ``model`` (no mismatch).
    retune
        Optional hook ``retune(k, u_applied[:k], y[:k])`` called before step ``k``; if it returns a controller
        (same parameter and horizon, e.g. rebuilt on re-estimated parameters), that controller takes over and its
        sensitivity-model copy is replayed over the current applied so far (adaptive design).
    """
    dt = controller.dt
    plant = plant or model
    if reference is None:
        reference = benchmark_reference(model, dt)
    reference = np.asarray(reference, dtype=float).ravel()
    if reference.size == 0 or not np.all(np.isfinite(reference)):
        bad = int(np.flatnonzero(~np.isfinite(reference))[0]) if reference.size else 0
        raise SignalError(f"reference is empty or not finite (sample {bad + 1}); give finite output values")
    n = int(n_steps or reference.size)
    if n < 1:
        raise SignalError(f"n_steps = {n_steps} must be at least 1")
    horizon = controller.horizon
    # preview beyond the reference's end holds its last value
    ref = np.concatenate([reference, np.full(max(0, n + horizon - reference.size), reference[-1])])
    d = np.zeros(n) if disturbance is None else disturbance.values(n, dt)
    lim = controller.limits
    sens = controller.disc
    plant_disc = discretise(plant, controller.param, dt)

    plant_op = plant.operating_point()
    x = np.array(plant_op.x0, dtype=float)
    x_prev = x.copy()
    xm = np.zeros(sens.n_states)  # controller's sensitivity-model copy, deviation state
    xi = np.zeros((1, sens.n_states))
    xi_prev = xi.copy()
    y_meas = plant_disc.y0 + plant_disc.C @ (x - plant_op.x0)
    u_cmd_prev = float(sens.u0[0])
    plan = np.zeros(horizon)

    u_cmd = np.empty(n)
    u_app = np.empty(n)
    y = np.empty(n)
    slack = np.zeros(n)
    times = np.empty(n)
    status: list[str] = []
    for k in range(n):
        new = retune(k, u_app[:k], y[:k]) if retune is not None else None
        if new is not None:
            if new.param != controller.param or new.horizon != horizon:
                raise SignalError("retune must return a controller for the same parameter and horizon")
            controller, sens = new, new.disc
            xm, xi, xi_prev = _replay_sensitivity(sens, u_app[:k])
        psi_dev = sens.C_th[0] @ xm + xi[0] @ sens.C.T
        state = controller.augmented.state(x - x_prev, xi - xi_prev, y_meas - sens.y0, psi_dev)
        step = controller.solve(state, u_cmd_prev, ref[k : k + horizon])
        plan = step.du_plan if step.ok else controller.fallback(plan, u_cmd_prev)
        status.append(step.status)
        slack[k] = step.slack_max if step.ok else np.nan
        times[k] = step.solve_time_s
        u_cmd[k] = u_cmd_prev + plan[0]
        u_app[k] = np.clip(u_cmd[k] + d[k], lim.u_min, lim.u_max)
        # plant, exact ZOH
        x_prev = x
        x = plant_op.x0 + plant_disc.Ad @ (x - plant_op.x0) + plant_disc.Bd @ (np.atleast_1d(u_app[k]) - plant_op.u0)
        y_meas = plant_disc.y0 + plant_disc.C @ (x - plant_op.x0)
        y[k] = y_meas[0]
        # controller's sensitivity model, driven by the applied current (eqs. 7a, 7c)
        u_dev = np.atleast_1d(u_app[k]) - sens.u0
        xi_prev = xi
        xi = sens.Ad_th @ xm + xi @ sens.Ad.T + sens.Bd_th @ u_dev
        xm = sens.Ad @ xm + sens.Bd @ u_dev
        u_cmd_prev = u_cmd[k]
    _, psi = plant_disc.simulate(u_app)
    return ClosedLoopResult(
        param=controller.param,
        dt=dt,
        u_cmd=u_cmd,
        u=u_app,
        y=y,
        y_ref=ref[:n],
        psi=psi[:, 0, 0],
        slack_kpa=slack,
        solve_times_s=times,
        status=tuple(status),
        fisher=float(np.sum(psi[:, 0, 0] ** 2)),
        disturbance=describe_disturbance(disturbance),
        disturbance_t=None if disturbance is None else disturbance.t,
        theta=float(plant_disc.theta[0]),
        plant=plant,
        limits=lim,
    )
