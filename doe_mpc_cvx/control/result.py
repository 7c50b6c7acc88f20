"""The record of one closed-loop experiment, simulated or run on a bench (paper section 3, Fig. 2).

:class:`ClosedLoopResult` is what :func:`~doe_mpc_cvx.control.closed_loop.run_closed_loop` and
:meth:`~doe_mpc_cvx.control.session.ExperimentSession.result` return: the commanded and applied inputs, the measured
outputs, the reference, the plant's exact output sensitivities along the applied input and the solver's record of
each step.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from ..errors import SignalError
from ..files import atomic_write
from ..models import Limits, LinearGreyBoxModel
from .status import StepStatus

if TYPE_CHECKING:
    from matplotlib.figure import Figure


@dataclass(frozen=True)
class Channels:
    """Names and display units of a model's inputs, outputs and parameters (from its ``ModelInfo``).

    An output is shown as ``y / output_scale`` in ``output_units`` (the cathode: Pa as kPa); a model without a
    ``ModelInfo`` gets ``u1, u2, ..``, ``y1, y2, ..``, no units and scale 1.
    """

    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    input_units: tuple[str, ...]
    output_units: tuple[str, ...]
    output_scale: np.ndarray
    params: tuple[str, ...]
    time_unit: str = "s"

    @classmethod
    def of(cls, model: LinearGreyBoxModel, n_inputs: int, n_outputs: int, params: tuple[str, ...]) -> Channels:
        info = getattr(model, "info", None)
        inputs = tuple(getattr(info, "input_names", ()) or (f"u{j + 1}" for j in range(n_inputs)))
        outputs = tuple(getattr(info, "output_names", ()) or (f"y{j + 1}" for j in range(n_outputs)))
        scale = np.asarray(getattr(info, "output_scale", ()) or (1.0,) * n_outputs, dtype=float)
        return cls(inputs, outputs, tuple(getattr(info, "input_units", ()) or ("",) * n_inputs),
                   tuple(getattr(info, "output_units", ()) or ("",) * n_outputs), scale, params,
                   getattr(info, "time_unit", "s"))

    def output_label(self, j: int) -> str:
        unit = self.output_units[j]
        return f"{self.output_names[j]} ({unit})" if unit else self.output_names[j]

    def input_label(self, j: int) -> str:
        unit = self.input_units[j]
        return f"{self.input_names[j]} ({unit})" if unit else self.input_names[j]

    @property
    def display_unit(self) -> str:
        """The outputs' display unit when they share one, lower case for column names (``kpa`` for the cathode),
        else ``display`` (each output in its own display unit): the unit of the slack column and of the offline
        front's RMSE."""
        units = set(self.output_units)
        return units.pop().lower() if len(units) == 1 and "" not in units else "display"


@dataclass(frozen=True)
class ClosedLoopResult:
    """One closed-loop experiment: sample ``k`` is at ``t = k dt``; ``y[k]`` is the output after ``u[k]``.

    ``fim`` (and ``fisher``, its single entry for one parameter; None for several) is computed from the input
    actually applied (``u``), with the plant's exact sensitivity model and ``sigma = 1`` output unit, never from
    the controller's predictions. ``theta`` holds the plant's value of every designed parameter (``param`` names
    them, comma-separated). ``slack_kpa`` is each step's largest output slack in the outputs' display units
    (``y / output_scale`` in ``output_units``: kPa for the cathode; the name is the cathode's).
    Names and units of the channels come from the plant's ``ModelInfo`` (:attr:`channels`). ``warnings`` says, one
    line each, what the measurements looked like to the session: readings its filter rejected, a sensor that read
    the same value while the input moved.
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
    fisher: float | None
    disturbance: str
    disturbance_t: float | None
    theta: tuple[float, ...]
    plant: LinearGreyBoxModel
    limits: Limits | None = None
    fim: np.ndarray | None = None
    r: np.ndarray | None = None
    warnings: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "theta", tuple(float(v) for v in np.atleast_1d(self.theta)))

    @property
    def params(self) -> tuple[str, ...]:
        """The designed parameters, in the order of ``theta`` and of the FIM's rows."""
        return tuple(self.param.split(","))

    @property
    def channels(self) -> Channels:
        """Names, units and display scale of the inputs, outputs and parameters."""
        return Channels.of(self.plant, self.n_inputs, self.n_outputs, self.params)

    @property
    def n_inputs(self) -> int:
        return 1 if np.ndim(self.u) == 1 else int(self.u.shape[1])

    @property
    def n_outputs(self) -> int:
        return 1 if np.ndim(self.y) == 1 else int(self.y.shape[1])

    @property
    def tracking_rmse(self) -> np.ndarray:
        """Root-mean-square tracking error per output, in output units."""
        err = np.asarray(self.y - self.y_ref).reshape(self.n_steps, -1)
        return np.sqrt(np.mean(err**2, axis=0))

    @property
    def tracking_rmse_display(self) -> np.ndarray:
        """Root-mean-square tracking error per output in the display units of ``ModelInfo.output_units``."""
        return self.tracking_rmse / self.channels.output_scale

    @property
    def n_steps(self) -> int:
        return int(self.u.shape[0])

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.n_steps) * self.dt

    @property
    def solver_failures(self) -> int:
        """Steps whose solve failed (their :class:`~doe_mpc_cvx.control.status.StepStatus` kind is not a solved one)."""
        return sum(n for text, n in Counter(self.status).items() if not StepStatus.parse(text).ok)

    @property
    def tracking_rmse_kpa(self) -> float:
        """Tracking RMSE over all outputs in kPa, for models whose outputs are shown in kPa (the cathode).

        Other models raise :class:`~doe_mpc_cvx.errors.SignalError`: use :attr:`tracking_rmse_display`.
        """
        channels = self.channels
        if set(channels.output_units) != {"kPa"}:
            units = ", ".join(unit or "no unit" for unit in channels.output_units)
            raise SignalError(f"the outputs are in {units}, not kPa: use "
                              "tracking_rmse (output units) or tracking_rmse_display (ModelInfo's units)")
        return float(np.sqrt(np.mean(((self.y - self.y_ref) / channels.output_scale[0]) ** 2)))

    @property
    def max_slack_kpa(self) -> float:
        """Largest output slack of the experiment in the outputs' display units (kPa for the cathode)."""
        return float(np.nanmax(self.slack_kpa)) if self.slack_kpa.size else 0.0

    def to_frame(self) -> pd.DataFrame:
        """One row per sample: time, commanded and applied input, output and reference, sensitivity, solver.

        One input and one output: columns ``u_cmd, u, y, y_ref, psi_<param>``; several: named by the ModelInfo
        channel names, e.g. ``u_v1``, ``y_ref_h2``, ``psi_a1_h1``. The slack column is ``slack_<unit>`` (the
        outputs' display unit: ``slack_kpa`` for the cathode).
        """
        ch = self.channels
        columns: dict[str, object] = {f"t_{ch.time_unit}": self.t}
        for name, values in (("u_cmd", self.u_cmd), ("u", self.u)):
            columns |= _named(name, values, ch.input_names)
        columns[f"t_next_{ch.time_unit}"] = self.t + self.dt
        for name, values in (("y", self.y), ("y_ref", self.y_ref)):
            columns |= _named(name, values, ch.output_names)
        if np.ndim(self.psi) == 1:
            columns[f"psi_{self.param}"] = self.psi
        else:
            for i, param in enumerate(self.params):
                columns |= _named(f"psi_{param}", self.psi[:, i], ch.output_names, always=True)
        columns |= {f"slack_{ch.display_unit}": self.slack_kpa, "solve_ms": self.solve_times_s * 1e3,
                    "status": list(self.status)}
        return pd.DataFrame(columns)

    def schedule(self, path: str | Path | None = None) -> pd.DataFrame:
        """The designed input as a time table for a bench that only plays schedules.

        One row per sample: ``t_s`` (s from the start; ``t_h`` etc. in the model's time unit) and the commanded input
        per input, named ``<input>_<unit>`` from the ModelInfo (``I_A`` for the cathode), each value held from ``t_s``
        until the next row's time; a last row at the experiment's end holds the final command. With ``path`` the
        table is also written there as CSV (atomically: a reader never sees half a file).
        """
        ch = self.channels
        u = np.asarray(self.u_cmd).reshape(self.n_steps, -1)
        t = np.append(self.t, self.n_steps * self.dt)
        columns: dict[str, np.ndarray] = {f"t_{ch.time_unit}": t}
        for j, name in enumerate(ch.input_names):
            unit = ch.input_units[j]
            columns[f"{name}_{unit}" if unit else name] = np.append(u[:, j], u[-1, j])
        frame = pd.DataFrame(columns)
        if path is not None:
            atomic_write(Path(path), lambda tmp: frame.to_csv(tmp, index=False, float_format="%.10g"))
        return frame

    def plot(self, benchmark_u: np.ndarray | None = None) -> Figure:
        """The paper's Fig. 2 layout: pressure with reference, current, sensitivity; returns the figure.

        ``benchmark_u`` (the benchmark's applied current) adds the benchmark's current and sensitivity.
        """
        from ..plots import plot_closed_loop  # lazy: matplotlib only when a figure is drawn

        return plot_closed_loop(self, benchmark_u=benchmark_u)


def _named(name: str, values: np.ndarray, channels: tuple[str, ...], always: bool = False) -> dict[str, np.ndarray]:
    """``{name: values}`` for one channel, else ``{name_<channel>: column}`` per channel."""
    arr = np.asarray(values)
    if arr.ndim == 1 and not always:
        return {name: arr}
    arr = arr.reshape(arr.shape[0], -1)
    return {f"{name}_{channels[j]}": arr[:, j] for j in range(arr.shape[1])}
