"""Study outputs, all written atomically: ``summary.csv``, ``summary.md``, time series and figures."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd

from .config import StudyConfig
from .runner import SUMMARY_COLUMNS, RunOutcome

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Write through ``write(tmp)`` to a temporary file beside ``path``, then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def save_figure(path: Path, fig: Figure) -> None:
    """Save a figure as PNG atomically and release it."""
    import matplotlib.pyplot as plt

    try:
        atomic_write(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    finally:
        plt.close(fig)


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-." else "_" for ch in text).strip("_")


def summary_frame(outcomes: Sequence[RunOutcome]) -> pd.DataFrame:
    return pd.DataFrame([o.row for o in outcomes], columns=list(SUMMARY_COLUMNS))


def summary_markdown(study: StudyConfig, table: pd.DataFrame) -> str:
    """The table of Fisher-information gains against the benchmark, per parameter and disturbance."""
    cols = ["run_id", "param", "disturbance", "q_I", "r", "fisher_gain_pct", "tracking_rmse_kpa", "max_slack_kpa",
            "solve_ms_median", "solve_ms_p95", "solver_failures", "error"]
    shown = table[cols].copy()
    lines = [f"# Study `{study.study}`", "", study.description.strip(), "",
             "Fisher-information gain of each DOE-MPC experiment over the polarization-curve benchmark of the same "
             "length under the same disturbance.", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, row in shown.iterrows():
        cells = []
        for col in cols:
            value = row[col]
            if isinstance(value, float):
                cells.append("" if pd.isna(value) else f"{value:.4g}")
            else:
                cells.append(str(value))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_study(study: StudyConfig, outcomes: Sequence[RunOutcome], folder: Path) -> Path:
    """Write ``summary.csv``, ``summary.md``, ``timeseries/<run_id>.csv`` and the figures of a study."""
    from .plots import plot_benchmark, plot_closed_loop, plot_paper_figure

    table = summary_frame(outcomes)
    atomic_write(folder / "summary.csv", lambda p: table.to_csv(p, index=False, float_format="%.10g"))
    atomic_write(folder / "summary.md", lambda p: p.write_text(summary_markdown(study, table)))
    finished = [o for o in outcomes if o.result is not None]
    for o in finished:
        frame = o.result.to_frame()
        atomic_write(folder / "timeseries" / f"{o.run_id}.csv", lambda p, f=frame: f.to_csv(p, index=False))
        save_figure(folder / "figures" / f"{o.run_id}.png", plot_closed_loop(o.result, o.benchmark_u))
    by_disturbance: dict[str, list[RunOutcome]] = {}
    for o in finished:
        by_disturbance.setdefault(o.result.disturbance, []).append(o)
    for dist, group in by_disturbance.items():
        fig = plot_paper_figure([o.result for o in group], [o.benchmark_u for o in group])
        save_figure(folder / f"fig2_{_slug(dist)}.png", fig)
    undisturbed = [o for o in finished if o.result.disturbance == "none"]
    if undisturbed:
        o = undisturbed[0]
        save_figure(folder / "fig3_benchmark.png", plot_benchmark(o.benchmark_u, o.result.y_ref, o.result.dt))
    return folder
