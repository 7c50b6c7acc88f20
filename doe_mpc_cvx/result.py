"""The record of one closed-loop experiment, simulated or run on a bench (paper section 3, Fig. 2).

:class:`ClosedLoopResult` is what :func:`~doe_mpc_cvx.simulate.run_closed_loop` and
:meth:`~doe_mpc_cvx.session.ExperimentSession.result` return: the commanded and applied inputs, the measured outputs,
the reference, the plant's exact output sensitivities along the applied input and the solver's record of each step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from .models import Limits, LinearGreyBoxModel

if TYPE_CHECKING:
    from matplotlib.figure import Figure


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
