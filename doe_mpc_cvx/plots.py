"""Figures: the closed loop in the paper's Fig. 2 layout, the benchmark of its Fig. 3, and sweep summaries.

Every figure is a :class:`matplotlib.figure.Figure` made without pyplot (:func:`new_figure`): no backend is chosen
or changed, so the package draws the same in a notebook, a script or a worker process, and a figure is freed when
it is no longer referenced."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from .maths.sensitivity import output_sensitivities
from .models import CathodeModel, LinearGreyBoxModel

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from .control.result import ClosedLoopResult

#: The cathode's parameters in words, for its figures' titles.
PARAM_LABEL = {"c": "nozzle coefficient c", "V": "volume V"}
#: Resolution of the figures, as drawn and as saved.
DPI = 110


def new_figure(*grid: int, figsize: tuple[float, float], **subplots: object) -> tuple[Figure, Any]:
    """A figure of ``figsize`` inches with its axes (``Figure.subplots(*grid, **subplots)``), without pyplot.

    It is made at the resolution it is saved at (:data:`DPI`), so that its layout (``tight_layout``) measures its
    text at that resolution and saving it reuses those measurements instead of redoing them.
    """
    from matplotlib.figure import Figure  # lazy: matplotlib only when a figure is drawn, not for a cached one

    fig = Figure(figsize=figsize, dpi=DPI)
    return fig, fig.subplots(*grid, **subplots)  # type: ignore[arg-type]


def relative_sensitivity(model: LinearGreyBoxModel, u: np.ndarray, param: str, dt: float) -> np.ndarray:
    """``theta dy/dtheta`` along an input sequence, per output (N, p), in the outputs' display units
    (``y / output_scale``, the quantity the QP weighs)."""
    _, psi = output_sensitivities(model, u, param, dt)
    scale = np.asarray(getattr(model, "output_scale", np.ones(psi.shape[2])), dtype=float)
    return psi[:, 0, :] * model.parameter(param) / scale


def _draw_column(axes: Sequence[Axes], result: ClosedLoopResult, benchmark_u: np.ndarray | None) -> None:
    """Rows: each output with its reference and limits, each input, each parameter's relative sensitivity."""
    ch = result.channels
    n, m, p, n_p = result.n_steps, result.n_inputs, result.n_outputs, len(result.params)
    t = result.t + result.dt  # y[k] and psi[k] are sampled at (k+1) dt
    y, y_ref = result.y.reshape(n, p) / ch.output_scale, result.y_ref.reshape(n, p) / ch.output_scale
    u = result.u.reshape(n, m)
    psi = result.psi.reshape(n, n_p, p) * np.asarray(result.theta)[None, :, None] / ch.output_scale
    ax_y, ax_u, ax_psi = axes[:p], axes[p : p + m], axes[p + m :]
    limits = result.limits.outputs(p) if result.limits is not None else (np.full(p, np.nan), np.full(p, np.nan))
    for j, ax in enumerate(ax_y):
        ax.plot(t, y_ref[:, j], color="tab:red", lw=1.0, label="reference")
        ax.plot(t, y[:, j], color="tab:blue", lw=1.0, label="DOE MPC")
        for bound in (limits[0][j], limits[1][j]):
            if np.isfinite(bound):
                ax.axhline(bound / ch.output_scale[j], color="0.6", lw=0.8, ls=":")
        ax.set_ylabel(ch.output_label(j))
    bench = None if benchmark_u is None else np.asarray(benchmark_u, dtype=float).reshape(n, m)
    for j, ax in enumerate(ax_u):
        if bench is not None:
            ax.plot(result.t, bench[:, j], color="tab:red", lw=1.0, label="benchmark")
        ax.step(result.t, u[:, j], where="post", color="tab:blue", lw=0.8, label="DOE MPC")
        ax.set_ylabel(ch.input_label(j))
    for i, ax in enumerate(ax_psi):
        param = result.params[i]
        if bench is not None:
            bench_psi = relative_sensitivity(result.plant, bench if m > 1 else bench[:, 0], param, result.dt)
            for j in range(p):
                ax.plot(t, bench_psi[:, j], color="tab:red", lw=1.0, label="benchmark" if j == 0 else None)
        for j in range(p):
            ax.plot(t, psi[:, i, j], lw=0.8, color="tab:blue" if p == 1 else None,
                    label="DOE MPC" if p == 1 else ch.output_names[j])
        unit = ch.output_units[0] if len(set(ch.output_units)) == 1 and ch.output_units[0] else ""
        output = ch.output_names[0] if p == 1 else "y"
        ax.set_ylabel(f"{param}·d{output}/d{param}" + (f" ({unit})" if unit else ""))
    axes[-1].set_xlabel(f"t ({ch.time_unit})")
    for ax in axes:
        if result.disturbance_t is not None:
            ax.axvline(result.disturbance_t, color="k", ls="--", lw=0.9)
        ax.grid(alpha=0.3)
    values = [f"{value:.2f} {unit}".rstrip() for value, unit in
              zip(result.tracking_rmse_display, ch.output_units, strict=True)]
    rmse = values[0] if p == 1 else ", ".join(f"{name} {v}" for name, v in zip(ch.output_names, values, strict=True))
    cathode = isinstance(result.plant, CathodeModel)
    title = PARAM_LABEL[result.param] if cathode and result.param in PARAM_LABEL else f"design for {result.param}"
    ax_y[0].set_title(f"{title}: RMSE {rmse}")
    for ax in (*ax_y[:1], *ax_u[:1], *(ax_psi[:1] if p > 1 else ())):
        ax.legend(loc="upper right", fontsize=7)


def plot_closed_loop(result: ClosedLoopResult, benchmark_u: np.ndarray | None = None) -> Figure:
    """One experiment in the paper's Fig. 2 layout: outputs and references, inputs, relative sensitivities."""
    return plot_paper_figure([result], [benchmark_u])


def plot_paper_figure(results: Sequence[ClosedLoopResult], benchmarks_u: Sequence[np.ndarray | None]) -> Figure:
    """Columns of Fig. 2 (one per result): each output with its reference, each input, each parameter's relative
    output sensitivity, labelled with the ModelInfo names and units (the cathode: p_ca in kPa, I in A).

    ``benchmarks_u`` are the benchmark inputs applied under the same disturbance; their inputs and sensitivities
    (with each result's plant) are drawn for comparison. Results in one figure must have the same channels.
    """
    first = results[0]
    rows = first.n_outputs + first.n_inputs + len(first.params)
    fig, axes = new_figure(rows, len(results), figsize=(5.5 * len(results), 2.5 * rows), sharex=True,
                             squeeze=False)
    for col, (result, bench_u) in enumerate(zip(results, benchmarks_u, strict=True)):
        _draw_column(axes[:, col], result, bench_u)
    fig.tight_layout()
    return fig


def plot_benchmark(u: np.ndarray, y: np.ndarray, dt: float) -> Figure:
    """The polarization-curve benchmark (the paper's Fig. 3): current and its pressure response."""
    t = np.arange(u.size) * dt
    fig, (ax_u, ax_y) = new_figure(2, 1, figsize=(7, 4.5), sharex=True)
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


def plot_pareto(rmse: np.ndarray, gain: np.ndarray, r_labels: Sequence[str], q_I: np.ndarray, title: str,
                unit: str = "kPa") -> Figure:
    """Fisher-information gain against tracking RMSE (in the outputs' display ``unit``), one marker per legend label
    (``r = 1.5``, naming the swept keys: ``r = auto, horizon = 20``), each point labelled by ``q_I``.

    The Pareto front (the best gain for a given tracking error) is drawn as a line through its points.
    """
    fig, ax = new_figure(figsize=(6.5, 4.5))
    markers = "osD^v<>Xp*"
    for i, label in enumerate(dict.fromkeys(r_labels)):
        mask = np.array([r == label for r in r_labels])
        ax.scatter(rmse[mask], gain[mask], marker=markers[i % len(markers)], s=40, label=label, zorder=3)
    front = pareto_front(rmse, gain)
    ax.plot(rmse[front], gain[front], color="0.3", lw=1.0, ls="--", label="Pareto front", zorder=2)
    for x, y, q in zip(rmse, gain, q_I, strict=True):
        ax.annotate(f"q_I={q:g}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xlabel(f"tracking RMSE ({unit})")
    ax.set_ylabel("Fisher-information gain over benchmark (%)")
    ax.set_title(f"Information against tracking: {title}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_heatmap(gain: np.ndarray, row_labels: Sequence[str], col_labels: Sequence[str], axis_names: Sequence[str],
                 title: str) -> Figure:
    """Fisher-information gain (%) over a grid (rows: ``q_I``, columns: ``r``); failed points are blank."""
    fig, ax = new_figure(figsize=(1.6 * len(col_labels) + 2.5, 0.6 * len(row_labels) + 2.0))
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
