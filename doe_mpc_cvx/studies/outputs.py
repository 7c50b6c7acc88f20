"""Study outputs, all written atomically: ``summary.csv``, ``timing.csv``, ``summary.md``, time series and figures.

Everything here is computed from finished points (:class:`~doe_mpc_cvx.studies.experiment.RunOutcome`, fresh or cached),
so the table and the figures can be regenerated from the cache without solving again.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from ..errors import CacheEntryError
from ..files import atomic_write, write_if_changed
from ..keys import data_digest
from ..plots import DPI, plot_benchmark, plot_closed_loop, plot_heatmap, plot_paper_figure, plot_pareto
from ..untrusted import read_capped
from .config import StudyConfig, value_label
from .experiment import TIMING_COLUMNS, RunOutcome, column, summary_columns

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: The sweep keys a heat map is drawn over (rows, columns).
HEATMAP_KEYS = ("controller.q_I", "controller.r")


def write_png(fig: Figure, path: Path) -> None:
    """``fig`` as a PNG file at :data:`~doe_mpc_cvx.plots.DPI`, drawn once.

    The figures of the package are laid out when they are made (``Figure.tight_layout``), which leaves a placeholder
    layout engine on the figure; ``savefig`` would then draw the whole figure once more before saving it, to lay it
    out again, with no effect on the pixels. The placeholder is removed first. The PNG holds no metadata (not
    matplotlib's ``Software`` version line), so the same figure gives the same bytes.
    """
    fig.set_layout_engine(None)
    fig.savefig(path, dpi=DPI, format="png", metadata={"Software": None})


@dataclass(frozen=True)
class FigureJob:
    """A figure to draw and save: ``draw(*args)`` (a module-level function, so that a worker can run it) returns
    the figure, saved as PNG at ``path``.

    Its key is :func:`~doe_mpc_cvx.keys.data_digest` of ``draw``'s name and ``args`` (or ``key``, given when the
    figure is a function of a configuration whose digest is at hand). :meth:`run` stores the key after the PNG
    (:func:`write_keyed`); :func:`stale_figures` keeps the jobs whose figure is not :func:`up_to_date`.
    """

    path: Path
    draw: Callable[..., Figure]
    args: tuple[Any, ...]
    root: Path | None = None  # the study folder the figure stays inside (and whose cache holds its key)
    key: str | None = None

    def digest(self) -> str:
        return self.key or data_digest({"draw": f"{self.draw.__module__}.{self.draw.__qualname__}",
                                        "args": self.args})

    def run(self) -> Path:
        """Draw the figure and write it, with its key, inside :attr:`root` (set by :func:`stale_figures`)."""
        figure = self.draw(*self.args)
        write_keyed(self.path, self.digest(), self.root, lambda p: write_png(figure, p))  # type: ignore[arg-type]
        return self.path


def _key_path(path: Path, root: Path) -> Path:
    return root / "cache" / "outputs" / f"{path.relative_to(root)}.key"


def write_keyed(path: Path, key: str, root: Path, write: Callable[[Path], None]) -> None:
    """Write the output file ``path`` of the study folder ``root`` atomically (``write(tmp)``, see
    :func:`~doe_mpc_cvx.files.atomic_write`), then its key ``key``, the key of the inputs it was written from (in
    ``cache/outputs/<path>.key``). The old key is removed first, so a write cut short (Ctrl-C, a full disk) never
    leaves a key that vouches for another content."""
    stored = _key_path(path, root)
    if stored.is_dir() and not stored.is_symlink():  # a folder in the place of a cache file: replaced
        shutil.rmtree(stored)
    stored.unlink(missing_ok=True)
    atomic_write(path, write, root=root)
    atomic_write(stored, lambda p: p.write_text(key), root=root)


def up_to_date(path: Path, key: str, root: Path) -> bool:
    """Whether the output file ``path`` of the study folder ``root`` exists and was written from inputs of key
    ``key`` (:func:`write_keyed`): it need not be written again."""
    if not path.is_file():
        return False
    try:
        stored = read_capped(_key_path(path, root), 1024)
    except CacheEntryError:  # not a regular file: written again, and the key rewritten
        return False
    return stored == key.encode()


def stale_figures(jobs: Sequence[FigureJob], force: bool, root: Path) -> list[FigureJob]:
    """The jobs, placed inside the study folder ``root``, whose figure must be drawn: all with ``force``, else
    those whose PNG is missing or was drawn from other inputs (:func:`up_to_date`)."""
    jobs = [replace(job, root=root) for job in jobs]
    return jobs if force else [job for job in jobs if not up_to_date(job.path, job.digest(), root)]


def render_figures(jobs: Sequence[FigureJob], pool: Executor | None, root: Path, force: bool = False) -> None:
    """Draw and save the figures whose inputs changed or whose PNG is missing (every one with ``force``), on
    ``pool``'s workers when given, inside the study folder ``root``."""
    jobs = stale_figures(jobs, force, root)
    list(map(FigureJob.run, jobs) if pool is None or len(jobs) < 2 else pool.map(FigureJob.run, jobs))


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-." else "_" for ch in text).strip("_")


def write_summary(folder: Path, table: pd.DataFrame, id_column: str, float_format: str | None = None) -> None:
    """``summary.csv``: ``table`` without its :data:`~doe_mpc_cvx.studies.experiment.TIMING_COLUMNS`, the same for
    identical runs; ``timing.csv``: ``id_column`` and those columns (each written only if it changed)."""
    timing = [c for c in TIMING_COLUMNS if c in table]
    for name, frame in (("summary.csv", table.drop(columns=timing)), ("timing.csv", table[[id_column, *timing]])):
        write_if_changed(folder / name, frame.to_csv(index=False, float_format=float_format), root=folder)


def sweep_columns(study: StudyConfig) -> list[str]:
    """The study's sweep keys that are not already summary columns (``disturbance`` is one)."""
    return [key for key in study.sweep_keys if key not in summary_columns(study.cathode)]


def summary_frame(study: StudyConfig, outcomes: Sequence[RunOutcome]) -> pd.DataFrame:
    """One row per point: the README's summary columns, ``hessian_min_eig``, the sweep keys, then ``error`` and
    ``warning``."""
    extra = sweep_columns(study)
    rows = [o.row | {key: value_label(o.config.value_at(key)) for key in extra} for o in outcomes]
    return pd.DataFrame(rows, columns=[*summary_columns(study.cathode)[:-2], *extra, "error", "warning"])


def short_label(value: object) -> str:
    """A table value as a short label: numbers ``:g`` (``463.5``, not ``463.5268379094854``), text as it is."""
    if isinstance(value, bool | np.bool_):
        return str(value)
    if isinstance(value, int | float | np.integer | np.floating):
        return "" if pd.isna(value) else f"{value:.4g}"
    return str(value)


def legend_columns(study: StudyConfig) -> list[str]:
    """The columns a Pareto figure's markers are told apart by: every swept key but ``q_I`` (each point is
    annotated with it) and the parameter and disturbance (one figure each); ``r`` when no other is swept."""
    keys = [key for key in study.sweep_keys if key not in ("controller.q_I", "controller.param", "disturbance")]
    return keys or ["r"]


def _cell(value: object) -> str:
    if isinstance(value, float | np.floating):
        return "" if pd.isna(value) else f"{value:.4g}"
    return str(value).replace("|", "\\|")


def markdown_table(table: pd.DataFrame) -> list[str]:
    """A pandas table as Markdown lines (numbers with four significant digits)."""
    lines = ["| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    lines += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return lines


def best_rows(study: StudyConfig, table: pd.DataFrame) -> pd.DataFrame:
    """Per parameter and disturbance, the finished run with the largest gain within ``best_max_rmse_kpa``."""
    ok = table[table["error"] == ""]
    limit = study.outputs.best_max_rmse_kpa
    if limit is not None:
        ok = ok[ok[column("tracking_rmse_kpa", study.cathode)] <= limit]
    if ok.empty:
        return ok
    index = ok.groupby(["param", "disturbance"], sort=False)["fisher_gain_pct"].idxmax()
    return ok.loc[index]


def summary_markdown(study: StudyConfig, table: pd.DataFrame, finished: Sequence[RunOutcome] = ()) -> str:
    """The table of Fisher-information gains against the benchmark, and the best run per parameter; for a
    registered model, a line with the table's units (from a ``finished`` point's model)."""
    rmse, slack = column("tracking_rmse_kpa", study.cathode), column("max_slack_kpa", study.cathode)
    cols = list(dict.fromkeys(["run_id", "param", "disturbance", *sweep_columns(study), "q_I", "r", "fisher_gain_pct",
                               rmse, slack, "solver_failures", "error"]))
    benchmark, note, unit = "polarization-curve", [], "kPa"
    if not study.cathode:
        benchmark = BENCHMARK_NAMES[study.base.benchmark.kind]
        if finished:
            result, unit = finished[0].result, display_units(finished[0])
            note = ["", f"{result.n_steps} samples of {result.dt:g} {result.channels.time_unit}; `fisher` with "  # type: ignore[union-attr]
                    "sigma = 1 output unit (the model's arrays); `tracking_rmse` (over every sample and output) and "
                    f"`max_slack` (the largest output-limit slack) in {unit}."]
    lines = [f"# Study `{study.study}`", "", study.description.strip(), "",
             f"Fisher-information gain of each DOE-MPC experiment over the {benchmark} benchmark of the same "
             "length under the same disturbance.", *note, "", *markdown_table(table[cols])]
    warned = table[table["warning"] != ""]
    if not warned.empty:
        lines += ["", "Warnings:", "", *(f"- {row['run_id']}: {row['warning']}" for _, row in warned.iterrows())]
    best = best_rows(study, table)
    if len(table) > len(best) > 0:
        limit = study.outputs.best_max_rmse_kpa
        within = "" if limit is None else f" with tracking RMSE <= {limit:g} {unit}"
        lines += ["", f"## Best run per parameter and disturbance (largest gain{within})", "",
                  *markdown_table(best[["param", "disturbance", "q_I", "r", "fisher_gain_pct", rmse, "run_id"]])]
    return "\n".join(lines) + "\n"


#: How ``summary.md`` names a registered model's benchmark.
BENCHMARK_NAMES = {"random_steps": "random-steps (APRBS)", "prbs": "PRBS"}


def display_units(outcome: RunOutcome) -> str:
    """The outputs' display units of a finished point's model (``y / output_scale`` in ``ModelInfo.output_units``),
    each once, or ``output-scale units`` where it gives none."""
    units = dict.fromkeys(unit for unit in outcome.result.channels.output_units if unit)  # type: ignore[union-attr]
    return ", ".join(units) or "output-scale units"


def point_key(output: str, points: Sequence[RunOutcome]) -> str:
    """The key of an output drawn from finished points (a figure, a time series): their configurations' digests. A
    point's closed loop is a function of its configuration, so the output need not be computed to know whether it is
    up to date (its cached copy lacks only what no output shows, such as the FIM matrix)."""
    return data_digest({"draw": output, "points": [o.config.digest() for o in points]})


def write_study(study: StudyConfig, outcomes: Sequence[RunOutcome], folder: Path, pool: Executor | None = None,
                force: bool = False) -> Path:
    """Write ``summary.csv``, ``timing.csv``, ``summary.md``, the time series and the figures chosen in
    ``study.outputs`` (drawn on ``pool``'s workers when given)."""
    table = summary_frame(study, outcomes)
    write_summary(folder, table, "run_id", float_format="%.10g")
    finished = [o for o in outcomes if o.result is not None]
    markdown = summary_markdown(study, table, finished)
    write_if_changed(folder / "summary.md", markdown, root=folder)
    if study.outputs.timeseries:  # each written again only when its point changed
        for o in finished:
            path, key = folder / "timeseries" / f"{o.run_id}.csv", point_key("timeseries", [o])
            if force or not up_to_date(path, key, folder):
                frame = o.result.to_frame()
                write_keyed(path, key, folder, lambda p, f=frame: f.to_csv(p, index=False))
    render_figures(_figure_jobs(study, table, finished, folder), pool, root=folder, force=force)
    return folder


def plot_points(outcomes: Sequence[RunOutcome]) -> Figure:
    """:func:`~doe_mpc_cvx.plots.plot_paper_figure` of finished points of a registered model (one column each),
    drawn from their outcomes, which pickle to a worker without the plant (:meth:`RunOutcome.__getstate__`)."""
    return plot_paper_figure([o.result for o in outcomes], [o.benchmark_u for o in outcomes])


def _figure_jobs(study: StudyConfig, table: pd.DataFrame, finished: Sequence[RunOutcome], folder: Path
                 ) -> list[FigureJob]:
    def of_points(path: Path, draw: Callable[..., Figure], args: tuple[Any, ...], points: Sequence[RunOutcome]
                  ) -> FigureJob:
        return FigureJob(path, draw, args, key=point_key(draw.__qualname__, points))

    def closed_loops(path: Path, group: Sequence[RunOutcome]) -> FigureJob:  # the Fig. 2 layout of the points
        if study.cathode:
            draw, args = (plot_closed_loop, (group[0].result, group[0].benchmark_u)) if len(group) == 1 else (
                plot_paper_figure, ([o.result for o in group], [o.benchmark_u for o in group]))
            return of_points(path, draw, args, group)
        return of_points(path, plot_points, (tuple(group),), group)  # outcomes: pickled without the plant

    figures = set(study.outputs.figures)
    jobs: list[FigureJob] = []
    if "runs" in figures:
        jobs += [closed_loops(folder / "figures" / f"{o.run_id}.png", [o]) for o in finished]
    by_disturbance: dict[str, list[RunOutcome]] = {}
    for o in finished:
        by_disturbance.setdefault(o.result.disturbance, []).append(o)
    if "paper" in figures:
        jobs += [closed_loops(folder / f"fig2_{_slug(dist)}.png", group) for dist, group in by_disturbance.items()]
    undisturbed = by_disturbance.get("none")
    if "benchmark" in figures and undisturbed and study.cathode:  # the polarization curve's figure (Fig. 3)
        o = undisturbed[0]
        jobs.append(of_points(folder / "fig3_benchmark.png", plot_benchmark,
                              (o.benchmark_u, o.result.y_ref, o.result.dt), [o]))
    legend_keys = legend_columns(study)
    swept = f" (swept: {', '.join(study.sweep_keys)})" if study.sweep_keys else ""
    for (param, dist), group in table.groupby(["param", "disturbance"], sort=False):
        name = f"{param}_{_slug(str(dist))}"
        ok = group[group["error"] == ""]
        if "pareto" in figures and not ok.empty:
            labels = [", ".join(f"{key.rsplit('.', 1)[-1]} = {short_label(row[key])}" for key in legend_keys)
                      for _, row in ok.iterrows()]
            args = (ok[column("tracking_rmse_kpa", study.cathode)].to_numpy(float),
                    ok["fisher_gain_pct"].to_numpy(float), labels, ok["q_I"].to_numpy(float),
                    f"{param}, {dist}{swept}", "kPa" if study.cathode else display_units(finished[0]))
            jobs.append(FigureJob(folder / f"pareto_{name}.png", plot_pareto, args))
        if "heatmap" in figures and all(key in table for key in HEATMAP_KEYS):
            grid = group.pivot_table(index=HEATMAP_KEYS[0], columns=HEATMAP_KEYS[1], values="fisher_gain_pct",
                                     aggfunc="first", dropna=False, sort=False)
            rows = sorted(grid.index, key=float)
            cols = list(dict.fromkeys(group[HEATMAP_KEYS[1]]))
            grid = grid.reindex(index=rows, columns=cols)
            jobs.append(FigureJob(folder / f"heatmap_{name}.png", plot_heatmap,
                                  (grid.to_numpy(float), rows, cols, HEATMAP_KEYS, f"{param}, {dist}{swept}")))
    if "best" in figures:
        by_id = {o.run_id: o for o in finished}
        for _, row in best_rows(study, table).iterrows():
            o = by_id[row["run_id"]]
            name = f"{row['param']}_{_slug(str(row['disturbance']))}"
            jobs.append(closed_loops(folder / f"best_{name}.png", [o]))
    return jobs
