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
from .models import Limits, LinearGreyBoxModel
from .mpc import DoeMpc
from .sensitivity import discretise, output_sensitivities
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
    fim: np.ndarray | None = None
    r: np.ndarray | None = None

    @property
    def tracking_rmse(self) -> np.ndarray:
        """Root-mean-square tracking error per output, in output units."""
        err = np.asarray(self.y - self.y_ref).reshape(self.n_steps, -1)
        return np.sqrt(np.mean(err**2, axis=0))

    @property
    def n_steps(self) -> int:
        return int(self.u.shape[0])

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
        """One row per sample: time, commanded and applied input, output and reference, sensitivity, solver.

        With several inputs, outputs or parameters the columns are numbered: ``u1``, ``y2``, ``psi_V_y1``, ...
        """
        columns: dict[str, object] = {"t_s": self.t}
        for name, values in (("u_cmd", self.u_cmd), ("u", self.u)):
            columns |= _numbered(name, values)
        columns["t_next_s"] = self.t + self.dt
        for name, values in (("y", self.y), ("y_ref", self.y_ref)):
            columns |= _numbered(name, values)
        if np.ndim(self.psi) == 1:
            columns[f"psi_{self.param}"] = self.psi
        else:
            for i, param in enumerate(self.param.split(",")):
                columns |= _numbered(f"psi_{param}_y", self.psi[:, i], always=True)
        columns |= {"slack_kpa": self.slack_kpa, "solve_ms": self.solve_times_s * 1e3, "status": list(self.status)}
        return pd.DataFrame(columns)

    def plot(self, benchmark_u: np.ndarray | None = None) -> Figure:
        """The paper's Fig. 2 layout: pressure with reference, current, sensitivity; returns the figure.

        ``benchmark_u`` (the benchmark's applied current) adds the benchmark's current and sensitivity.
        """
        from .plots import plot_closed_loop

        return plot_closed_loop(self, benchmark_u=benchmark_u)


def _numbered(name: str, values: np.ndarray, always: bool = False) -> dict[str, np.ndarray]:
    arr = np.asarray(values)
    if arr.ndim == 1 and not always:
        return {name: arr}
    arr = arr.reshape(arr.shape[0], -1)
    return {f"{name}{j + 1}": arr[:, j] for j in range(arr.shape[1])}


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

    Linear plants are simulated exactly (ZOH), nonlinear ones by their equations (RK4 within the ZOH interval); a
    nonlinear controller model is re-linearised at every step (successive linearisation, :meth:`DoeMpc.linearise`).
    The controller counts the information collected so far (its own sensitivity model driven by the applied input)
    and linearises the criterion around it plus the previous plan's prediction.

    Parameters
    ----------
    model
        The controller's model (its parameter guess); for one output also gives the default reference.
    controller
        A compiled :class:`DoeMpc`.
    disturbance
        Input disturbance unknown to the controller (added to every input), or None.
    reference
        Absolute output reference for samples ``1 .. n_steps`` and the horizon's preview beyond (held at its last
        value where it ends), shape (N,) or (N, p); default (one output only): the benchmark's response.
    n_steps
        Experiment length; default: the reference's length (1560 samples for the benchmark).
    plant
        The true plant; default ``model`` (no mismatch).
    retune
        Optional hook ``retune(k, u_applied[:k], y[:k])`` called before step ``k``; if it returns a controller
        (same parameters and horizon, e.g. rebuilt on re-estimated parameters), that controller takes over and its
        sensitivity-model copy and the information so far are replayed over the inputs applied so far (adaptive
        design).
    """
    dt = controller.dt
    plant = plant or model
    m, p, params = controller.n_inputs, controller.n_outputs, controller.params
    if reference is None:
        if p != 1:
            raise SignalError(f"the model has {p} outputs: give a reference of shape (N, {p})")
        reference = benchmark_reference(model, dt)
    reference = np.asarray(reference, dtype=float).reshape(-1, p)
    if reference.size == 0:
        raise SignalError("reference is empty; give one finite output value per sample")
    _check_finite("reference", reference, dt)
    n = int(n_steps or reference.shape[0])
    if n < 1:
        raise SignalError(f"n_steps = {n_steps} must be at least 1")
    horizon = controller.horizon
    # preview beyond the reference's end holds its last value
    ref = np.concatenate([reference, np.repeat(reference[-1:], max(0, n + horizon - reference.shape[0]), axis=0)])
    d = np.zeros(n) if disturbance is None else disturbance.values(n, dt)
    lim = controller.limits
    u_min, u_max, _ = lim.inputs(m)
    plant_sim = _Simulator(plant, params, dt)
    model_sim = _Simulator(model, params, dt)
    x, x_prev = plant_sim.x.copy(), plant_sim.x.copy()
    xi, xi_prev = model_sim.xi.copy(), model_sim.xi.copy()
    y_meas = plant_sim.output(x)
    u_cmd_prev = np.array(controller.disc.u0 if not controller.nonlinear else model.operating_point().u0, float)
    u_applied_prev = u_cmd_prev.copy()
    plan = np.zeros(controller.n_vars)
    information = np.zeros((len(params), len(params)))

    u_cmd = np.empty((n, m))
    u_app = np.empty((n, m))
    y = np.empty((n, p))
    slack = np.zeros(n)
    times = np.empty(n)
    r_used = np.empty(n)
    status: list[str] = []
    for k in range(n):
        new = retune(k, _squeeze(u_app[:k]), _squeeze(y[:k])) if retune is not None else None
        if new is not None:
            if new.params != params or new.horizon != horizon:
                raise SignalError("retune must return a controller for the same parameters and horizon")
            controller = new
            model_sim, xi, xi_prev, information = _replay(new, u_app[:k], dt)
        psi_now = model_sim.psi(xi)
        if controller.nonlinear:
            controller.linearise(x, u_applied_prev, xi, psi_now)
            state = controller.augmented.state(x - x_prev, xi - xi_prev, np.zeros(p), np.zeros(psi_now.shape))
        else:
            sens = controller.disc
            state = controller.augmented.state(x - x_prev, xi - xi_prev, y_meas - sens.y0, psi_now - sens.psi0)
        shifted = np.append(plan[m:], np.zeros(m))
        step = controller.solve(state, u_cmd_prev, ref[k : k + horizon], information=information, plan=shifted)
        plan = step.du_plan if step.ok else controller.fallback(plan, u_cmd_prev)
        status.append(step.status)
        slack[k] = step.slack_max if step.ok else np.nan
        times[k] = step.solve_time_s
        r_used[k] = controller.r
        u_cmd[k] = u_cmd_prev + plan[:m]
        u_app[k] = np.clip(u_cmd[k] + d[k], u_min, u_max)
        x_prev, x = x, plant_sim.step(x, u_app[k])
        y_meas = plant_sim.output(x)
        _check_finite("measured plant state", x[None], dt, k + 1)
        _check_finite("measured plant output", y_meas[None], dt, k + 1)
        y[k] = y_meas
        # the controller's sensitivity model, driven by the applied input (eqs. 7a, 7c)
        xi_prev = xi
        xi = model_sim.step_sensitivity(u_app[k])
        information = information + controller.information_increment(model_sim.psi(xi))
        u_cmd_prev = u_cmd[k]
        u_applied_prev = u_app[k]
    _, psi = output_sensitivities(plant, u_app if m > 1 else u_app[:, 0], params, dt)
    fim = np.einsum("kio,kjo->ij", psi, psi)
    single = m == 1 and p == 1 and len(params) == 1
    return ClosedLoopResult(
        param=controller.param if isinstance(controller.param, str) else ",".join(params),
        dt=dt,
        u_cmd=u_cmd[:, 0] if m == 1 else u_cmd,
        u=u_app[:, 0] if m == 1 else u_app,
        y=y[:, 0] if p == 1 else y,
        y_ref=ref[:n, 0] if p == 1 else ref[:n],
        psi=psi[:, 0, 0] if single else psi,
        slack_kpa=slack,
        solve_times_s=times,
        status=tuple(status),
        fisher=float(fim[0, 0]) if len(params) == 1 else float("nan"),
        disturbance=describe_disturbance(disturbance),
        disturbance_t=None if disturbance is None else disturbance.t,
        theta=float(plant.parameter(params[0])),
        plant=plant,
        limits=lim,
        fim=fim,
        r=r_used,
    )


def _squeeze(samples: np.ndarray) -> np.ndarray:
    """(k, 1) -> (k,): single-input or single-output series are one-dimensional, as in :class:`ClosedLoopResult`."""
    return samples[:, 0] if samples.shape[1] == 1 else samples


def _replay(controller: DoeMpc, u_applied: np.ndarray, dt: float) -> tuple[_Simulator, np.ndarray, np.ndarray,
                                                                             np.ndarray]:
    """A fresh sensitivity-model copy of ``controller.model`` driven by the inputs applied so far: the simulator,
    ``xi_k``, ``xi_{k-1}`` and the information collected (eqs. 7a, 7c, 5)."""
    sim = _Simulator(controller.model, controller.params, dt)
    xi = xi_prev = sim.xi.copy()
    information = np.zeros((len(controller.params), len(controller.params)))
    for u_k in u_applied:
        xi_prev, xi = xi, sim.step_sensitivity(u_k)
        information = information + controller.information_increment(sim.psi(xi))
    return sim, xi, xi_prev, information


def _check_finite(quantity: str, rows: np.ndarray, dt: float, first_sample: int = 1) -> None:
    """Raise :class:`SignalError` naming the quantity, the sample and its time at the first non-finite row.

    ``rows`` has one row per sample, from sample ``first_sample`` on (sample ``k`` is at ``t = k dt``).
    """
    finite = np.isfinite(rows).all(axis=1)
    if finite.all():
        return
    row = int(np.flatnonzero(~finite)[0])
    sample = first_sample + row
    raise SignalError(f"{quantity} is {rows[row].tolist()} at sample {sample} (t = {sample * dt:g} s): not finite; "
                      "check the plant model and its parameters, the sensor signal or the reference for NaN or inf")


class _Simulator:
    """A model started at its steady state, stepped by exact ZOH (linear) or RK4 (nonlinear), with sensitivities.

    ``x`` is the absolute state; ``xi`` (P, n) the total state sensitivities for a nonlinear model (from
    ``dx0/dtheta``) and the deviation sensitivities of eq. (7c) for a linear one (from 0).
    """

    def __init__(self, model: LinearGreyBoxModel, params: tuple[str, ...], dt: float) -> None:
        self.model, self.dt = model, dt
        self.nonlinear = bool(getattr(model, "is_nonlinear", False))
        op = model.operating_point()
        self.x = np.array(op.x0, dtype=float)
        if self.nonlinear:
            self.index = [model.param_names.index(name) for name in params]
            self.full_xi = model.steady_state_sensitivity()
            self.xi = self.full_xi[self.index]
        else:
            self.disc = discretise(model, params, dt)
            self.x0 = self.x.copy()
            self.xi = np.zeros((len(params), self.disc.n_states))
        self._xs = self.x.copy()

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The next absolute state after input ``u`` held for ``dt``."""
        if self.nonlinear:
            return self.model.rk4_step(x, u, self.dt)[0]
        disc = self.disc
        return self.x0 + disc.Ad @ (x - self.x0) + disc.Bd @ (u - disc.u0)

    def output(self, x: np.ndarray) -> np.ndarray:
        if self.nonlinear:
            return self.model.output(x)[0]
        return self.disc.y0 + self.disc.C @ (x - self.x0)

    def step_sensitivity(self, u: np.ndarray) -> np.ndarray:
        """Advance the model's own state and sensitivities by input ``u``; return the new ``xi`` (P, n)."""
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
            _, psi = self.model.output(self._xs, self.full_xi)
            return psi[self.index]
        disc = self.disc
        return disc.psi0 + disc.C_th @ (self._xs - self.x0) + xi @ disc.C.T
