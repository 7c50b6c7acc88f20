"""Figures: the closed loop in the paper's Fig. 2 layout, the benchmark of its Fig. 3, and sweep summaries."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .models import LinearGreyBoxModel
from .sensitivity import discretise

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from .simulate import ClosedLoopResult

PARAM_LABEL = {"c": "nozzle coefficient c", "V": "volume V"}


def relative_sensitivity_kpa(model: LinearGreyBoxModel, u: np.ndarray, param: str, dt: float) -> np.ndarray:
    """``theta dy/dtheta`` in kPa along an input sequence (the quantity the QP weighs)."""
    disc = discretise(model, param, dt)
    _, psi = disc.simulate(u)
    return psi[:, 0, 0] * disc.theta[0] / 1000.0


def _draw_column(axes: Sequence[Axes], result: ClosedLoopResult, benchmark_psi_kpa: np.ndarray | None,
                 benchmark_u: np.ndarray | None) -> None:
    t = result.t + result.dt  # y[k] and psi[k] are sampled at (k+1) dt
    ax_y, ax_u, ax_psi = axes
    ax_y.plot(t, result.y_ref / 1000, color="tab:red", lw=1.0, label="reference")
    ax_y.plot(t, result.y / 1000, color="tab:blue", lw=1.0, label="DOE MPC")
    for bound in (result.limits.y_min, result.limits.y_max):
        ax_y.axhline(bound / 1000, color="0.6", lw=0.8, ls=":")
    ax_y.set_ylabel("p_ca (kPa)")
    if benchmark_u is not None:
        ax_u.plot(result.t, benchmark_u, color="tab:red", lw=1.0, label="polarization curve")
    ax_u.step(result.t, result.u, where="post", color="tab:blue", lw=0.8, label="DOE MPC")
    ax_u.set_ylabel("I (A)")
    psi_kpa = result.psi * result.theta / 1000
    if benchmark_psi_kpa is not None:
        ax_psi.plot(t, benchmark_psi_kpa, color="tab:red", lw=1.0, label="polarization curve")
    ax_psi.plot(t, psi_kpa, color="tab:blue", lw=0.8, label="DOE MPC")
    ax_psi.set_ylabel(f"{result.param}·dp/d{result.param} (kPa)")
    ax_psi.set_xlabel("t (s)")
    for ax in axes:
        if result.disturbance_t is not None:
            ax.axvline(result.disturbance_t, color="k", ls="--", lw=0.9)
        ax.grid(alpha=0.3)
    ax_y.set_title(f"{PARAM_LABEL.get(result.param, result.param)}: RMSE {result.tracking_rmse_kpa:.2f} kPa")
    ax_y.legend(loc="upper right", fontsize=7)
    ax_u.legend(loc="upper right", fontsize=7)


def plot_closed_loop(result: ClosedLoopResult, benchmark_u: np.ndarray | None = None) -> Figure:
    """One experiment in the paper's Fig. 2 layout: pressure and reference, current, sensitivity."""
    return plot_paper_figure([result], [benchmark_u])


def plot_paper_figure(results: Sequence[ClosedLoopResult], benchmarks_u: Sequence[np.ndarray | None]) -> Figure:
    """Columns of Fig. 2 (one per result): pressure with reference, current, output sensitivity.

    ``benchmarks_u`` are the benchmark currents applied under the same disturbance; their sensitivities (with
    each result's plant) are drawn for comparison.
    """
    fig, axes = plt.subplots(3, len(results), figsize=(5.5 * len(results), 7.5), sharex=True, squeeze=False)
    for col, (result, bench_u) in enumerate(zip(results, benchmarks_u, strict=True)):
        bench_psi = None
        if bench_u is not None:
            bench_psi = relative_sensitivity_kpa(result.plant, bench_u, result.param, result.dt)
        _draw_column(axes[:, col], result, bench_psi, bench_u)
    fig.tight_layout()
    return fig


def plot_benchmark(u: np.ndarray, y: np.ndarray, dt: float) -> Figure:
    """The polarization-curve benchmark (the paper's Fig. 3): current and its pressure response."""
    t = np.arange(u.size) * dt
    fig, (ax_u, ax_y) = plt.subplots(2, 1, figsize=(7, 4.5), sharex=True)
    ax_u.step(t, u, where="post", color="tab:blue")
    ax_u.set_ylabel("I (A)")
    ax_u.set_title(f"Polarization-curve benchmark: {u.size} samples, {u.size * dt:g} s")
    ax_y.plot(t + dt, y / 1000, color="tab:blue")
    ax_y.set_ylabel("p_ca (kPa)")
    ax_y.set_xlabel("t (s)")
    for ax in (ax_u, ax_y):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def pareto_front(rmse: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """Indices of the non-dominated points (no other point tracks at least as well with a larger gain), by RMSE."""
    order = np.lexsort((-gain, rmse))
    front, best = [], -np.inf
    for i in order:
        if gain[i] > best:
            front.append(i)
            best = gain[i]
    return np.array(front, dtype=int)


def plot_pareto(rmse: np.ndarray, gain: np.ndarray, r_labels: Sequence[str], q_I: np.ndarray, title: str) -> Figure:
    """Fisher-information gain against tracking RMSE, one marker per ``r``, each point labelled by ``q_I``.

    The Pareto front (the best gain for a given tracking error) is drawn as a line through its points.
    """
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    markers = "osD^v<>Xp*"
    for i, label in enumerate(dict.fromkeys(r_labels)):
        mask = np.array([r == label for r in r_labels])
        ax.scatter(rmse[mask], gain[mask], marker=markers[i % len(markers)], s=40, label=f"r = {label}", zorder=3)
    front = pareto_front(rmse, gain)
    ax.plot(rmse[front], gain[front], color="0.3", lw=1.0, ls="--", label="Pareto front", zorder=2)
    for x, y, q in zip(rmse, gain, q_I, strict=True):
        ax.annotate(f"q_I={q:g}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xlabel("tracking RMSE (kPa)")
    ax.set_ylabel("Fisher-information gain over benchmark (%)")
    ax.set_title(f"Information against tracking: {title}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_heatmap(gain: np.ndarray, row_labels: Sequence[str], col_labels: Sequence[str], axis_names: Sequence[str],
                 title: str) -> Figure:
    """Fisher-information gain (%) over a grid (rows: ``q_I``, columns: ``r``); failed points are blank."""
    fig, ax = plt.subplots(figsize=(1.6 * len(col_labels) + 2.5, 0.6 * len(row_labels) + 2.0))
    image = ax.imshow(np.ma.masked_invalid(gain), cmap="viridis", aspect="auto")
    for (i, j), value in np.ndenumerate(gain):
        ax.text(j, i, "error" if np.isnan(value) else f"{value:+.1f} %", ha="center", va="center", fontsize=8,
                color="k" if np.isnan(value) else "w")
    ax.set_xticks(range(len(col_labels)), labels=col_labels, fontsize=8)
    ax.set_yticks(range(len(row_labels)), labels=row_labels, fontsize=8)
    ax.set_xlabel(axis_names[1])
    ax.set_ylabel(axis_names[0])
    ax.set_title(f"FI gain over benchmark (%): {title}")
    fig.colorbar(image, ax=ax, label="gain (%)")
    fig.tight_layout()
    return fig
