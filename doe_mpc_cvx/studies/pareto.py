"""The Pareto study (``kind: pareto`` YAML): tracking against information, online methods beside the offline optimum.

For each parameter and disturbance of the study it computes one point per weight of each method:

* ``benchmark``: the polarization curve itself (gain 0 by definition; its tracking error is that of its own
  pressure response, 0 undisturbed);
* ``fold``: :class:`~doe_mpc_cvx.control.controller.DoeMpc` with the paper's convexity condition (``convexify="fold"``,
  ``r = "auto"``), over ``q_I``;
* ``tangent``: ``DoeMpc(convexify="tangent")`` over ``q_I x r`` with ``r`` absolute (any ``r >= 0``);
* ``tangent_multistart``: the same with ``reversal_starts`` extra linearisation points per step (rate-limit
  plans that reverse once), keeping the best local solution, over ``q_I x r``;
* ``offline``: the offline optimum over the whole experiment (:func:`~doe_mpc_cvx.analysis.offline.offline_optimum`,
  hard limits, the disturbance known in advance), over ``q_I x r``.

Every gain is against the benchmark under the same disturbance; every Fisher information is computed from the
current actually applied with the exact sensitivity model. It writes ``results/<study>/fronts.csv`` (also as
``summary.csv``, for ``doe-mpc show``; one row per
point: ``param, method, disturbance, q_I, r, tracking_rmse_kpa, fisher_gain_pct, ...``), ``envelopes.csv`` (the
upper envelope of each method's points, :func:`~doe_mpc_cvx.analysis.offline.pareto_envelope`), ``summary.md`` and
``fronts.png``. Points run on the command's worker pool and are cached one JSON file each under ``cache/`` (key:
the point and the study's shared settings), so a rerun only computes new points.
"""

from __future__ import annotations

import functools
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from ..analysis.offline import default_starts, offline_optimum, pareto_envelope
from ..control.closed_loop import (
    InputStep,
    applied_current,
    benchmark_reference,
    describe_disturbance,
    output_response,
    run_closed_loop,
)
from ..errors import CacheEntryError, DoeMpcError
from ..files import atomic_write, prepare_study_folder
from ..keys import digest
from ..maths.sensitivity import DEFAULT_DT, fisher_information
from ..maths.signals import polarization_curve
from ..models import CathodeModel
from ..models.cathode import CATHODE_CURRENT_UNIT
from ..plots import new_figure
from ..untrusted import discard, parse_json, read_capped
from .executors import run_points
from .mpc import build_controller
from .outputs import FigureJob, markdown_table, render_figures
from .pareto_config import FRONT_COLUMNS, PARETO_CACHE_VERSION, ParetoConfig
from .pareto_config import parse_pareto_study as parse_pareto_study  # the kind's parser, also from here
from .runner import RunOptions, StudyReport, describe_refusals

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from ..control.controller import DoeMpc

@dataclass(frozen=True)
class ParetoPoint:
    """One point of a front: method, parameter, disturbance (None or ``(t, amplitude)``), weights."""

    method: str
    param: str
    disturbance: tuple[float, float] | None
    q_I: float
    r: float
    q_R: float
    horizon: int
    reversal_starts: int
    reversals: tuple[int, ...]
    tol: float
    max_iter: int

    def key(self) -> str:
        return digest({"version": PARETO_CACHE_VERSION, **asdict(self)}, 20)  # the one key scheme

    def label(self) -> str:
        """A readable id: ``<param>-<method>-<disturbance>-qI<q_I>-r<r>`` (``r auto`` for the fold)."""
        dist = "none" if self.disturbance is None else f"step{self.disturbance[1]:g}at{self.disturbance[0]:g}"
        r = "auto" if self.method == "fold" else ("" if np.isnan(self.r) else f"{self.r:g}")
        return f"{self.param}-{self.method}-{dist}-qI{self.q_I:g}" + (f"-r{r}" if r else "")

    def input_step(self) -> InputStep | None:
        return None if self.disturbance is None else InputStep(*self.disturbance)


def study_points(config: ParetoConfig) -> list[ParetoPoint]:
    """Every point of the study, in the order of ``fronts.csv`` (tangent points only if the option exists)."""
    shared = {"q_R": config.q_R, "horizon": config.horizon, "reversal_starts": config.reversal_starts,
              "reversals": config.offline.reversals, "tol": config.offline.tol, "max_iter": config.offline.max_iter}
    points = []
    for dist in config.disturbances:
        d = None if dist == "none" else (float(dist.t), float(dist.amplitude))
        for param, grid in config.fronts.items():
            def point(method: str, q_I: float, r: float, param: str = param, d: Any = d) -> ParetoPoint:
                return ParetoPoint(method, param, d, float(q_I), float(r), **shared)

            points.append(point("benchmark", 0.0, float("nan")))
            points += [point("fold", q, float("nan")) for q in grid.fold_q_I]
            points += [point("tangent", q, r) for q in grid.tangent_q_I for r in grid.tangent_r]
            points += [point("tangent_multistart", q, r) for q in grid.multistart_q_I for r in grid.multistart_r]
            points += [point("offline", q, r) for q in grid.offline_q_I for r in grid.offline_r]
    return points


def _controller(point: ParetoPoint, model: CathodeModel) -> DoeMpc:
    """The online design of a ``fold``, ``tangent`` or ``tangent_multistart`` point."""
    options: dict[str, Any] = {"r": "auto", "convexify": "fold", "reversal_starts": 0} if point.method == "fold" else {
        "r": point.r, "convexify": "tangent",
        "reversal_starts": point.reversal_starts if point.method == "tangent_multistart" else 0}
    return build_controller(model, point, model.default_limits(), q_I=point.q_I, **options)


def check_pareto_study(config: ParetoConfig) -> list[str]:
    """Build every online point's controller as ``run`` would; one message per distinct refusal."""
    refused: dict[str, list[str]] = {}
    model = CathodeModel()
    for point in study_points(config):
        if point.method in ("fold", "tangent", "tangent_multistart"):
            try:
                _controller(point, model)
            except DoeMpcError as exc:
                refused.setdefault(str(exc), []).append(point.label())
    return describe_refusals(refused, "point")


@functools.lru_cache(maxsize=1)
def _benchmark_curve() -> tuple[np.ndarray, np.ndarray]:
    """The polarization-curve benchmark's current and its pressure response (the reference), read-only; once per
    process: a simulation of the whole experiment that every point shares."""
    model = CathodeModel()
    bench, reference = polarization_curve(model, dt=DEFAULT_DT), benchmark_reference(model, DEFAULT_DT)
    for values in (bench, reference):
        values.setflags(write=False)
    return bench, reference


@functools.lru_cache(maxsize=8)
def _benchmark(param: str, disturbance: tuple[float, float] | None
               ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """The benchmark's current, as applied under the disturbance, its Fisher information of ``param`` and the
    reference, read-only; once per process and (parameter, disturbance)."""
    model = CathodeModel()
    bench, reference = _benchmark_curve()
    step = None if disturbance is None else InputStep(*disturbance)
    bench_applied = applied_current(bench, step, model.default_limits(), DEFAULT_DT)
    bench_applied.setflags(write=False)
    return bench, bench_applied, float(fisher_information(model, bench_applied, param)), reference


def run_point(point: ParetoPoint) -> dict[str, object]:
    """Compute one point's row (a refused controller becomes a row with its error)."""
    model = CathodeModel()
    limits = model.default_limits()
    disturbance = point.input_step()
    bench, bench_applied, fisher_bench, reference = _benchmark(point.param, point.disturbance)
    row: dict[str, object] = {key: float("nan") for key in FRONT_COLUMNS} | {
        "param": point.param, "method": point.method,
        "disturbance": describe_disturbance(disturbance, CATHODE_CURRENT_UNIT), "q_I": point.q_I, "r": point.r,
        "fisher_benchmark": fisher_bench, "start": "", "error": "",
    }
    try:
        if point.method == "benchmark":
            y = output_response(model, bench_applied, DEFAULT_DT)
            fisher, rmse = fisher_information(model, bench_applied, point.param), _rmse_kpa(y, reference)
            row |= {"max_slack_kpa": 0.0, "solver_failures": 0}
        elif point.method == "offline":
            starts = default_starts(model, bench.size, limits, DEFAULT_DT, point.reversals)
            design = offline_optimum(model, point.param, point.q_R, point.q_I, point.r, disturbance=disturbance,
                                     starts=starts, tol=point.tol, max_iter=point.max_iter)
            fisher, rmse = design.fisher, design.tracking_rmse_scaled
            row |= {"start": design.start, "iterations": design.iterations, "max_slack_kpa": 0.0,
                    "solver_failures": 0}
        else:
            ctrl = _controller(point, model)
            result = run_closed_loop(model, ctrl, disturbance, reference, bench.size)
            fisher, rmse = result.fisher, result.tracking_rmse_kpa
            row |= {"r": ctrl.r, "max_slack_kpa": result.max_slack_kpa, "solver_failures": result.solver_failures}
    except DoeMpcError as exc:
        row["error"] = str(exc)
        return row
    row |= {"fisher": float(fisher), "tracking_rmse_kpa": float(rmse),
            "fisher_gain_pct": float(100.0 * (fisher / fisher_bench - 1.0))}
    return row


def point_task(point: ParetoPoint) -> tuple[ParetoPoint, dict[str, object]]:
    """:func:`run_point` as an executor's point: the point with its row, so that rows in any order find it."""
    return point, run_point(point)


def _rmse_kpa(y: np.ndarray, reference: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.ravel(y) - reference[: np.size(y)]) ** 2)) / 1000.0)


def envelopes(table: pd.DataFrame) -> pd.DataFrame:
    """The upper envelope (Pareto front) of each (param, disturbance, method)'s points."""
    parts = []
    ok = table[table["error"].fillna("") == ""]
    for (param, dist, method), group in ok.groupby(["param", "disturbance", "method"], sort=False):
        front = pareto_envelope(group["tracking_rmse_kpa"], group["fisher_gain_pct"])
        parts.append(front.assign(param=param, disturbance=dist, method=method))
    columns = ["param", "disturbance", "method", "tracking_rmse_kpa", "fisher_gain_pct"]
    return pd.concat(parts, ignore_index=True)[columns] if parts else pd.DataFrame(columns=columns)


def run_pareto_study(config: ParetoConfig, options: RunOptions) -> StudyReport:
    """Compute the points not in ``cache/`` on the shared pool, then write fronts, envelopes, summary and figure."""
    folder = prepare_study_folder(options.out_root, config.study)
    cache = folder / "cache"
    points = study_points(config)
    rows: dict[str, dict[str, object]] = {}
    if not options.force:
        for point in points:
            row = load_cached_row(cache / f"{point.key()}.json", point)
            if row is not None:
                rows[point.key()] = row
    n_cached = len(rows)
    todo = [p for p in points if p.key() not in rows]
    def keep(point: ParetoPoint, row: dict[str, object]) -> None:  # cached as soon as it is done
        rows[point.key()] = row
        text = json.dumps(row)
        atomic_write(cache / f"{point.key()}.json", lambda path: path.write_text(text), root=folder)

    for point, row in run_points(point_task, todo, options, config.study):
        keep(point, row)
    table = pd.DataFrame([rows[p.key()] for p in points], columns=list(FRONT_COLUMNS))
    table.insert(0, "run_id", [p.label() for p in points])
    fronts = envelopes(table)
    atomic_write(folder / "fronts.csv", lambda path: table.to_csv(path, index=False), root=folder)
    atomic_write(folder / "summary.csv", lambda path: table.to_csv(path, index=False), root=folder)  # for `show`
    atomic_write(folder / "envelopes.csv", lambda path: fronts.to_csv(path, index=False), root=folder)
    markdown = summary_markdown(config, table)
    atomic_write(folder / "summary.md", lambda path: path.write_text(markdown), root=folder)
    render_figures([FigureJob(folder / "fronts.png", plot_fronts, (table,))], options.pool, root=folder,
                   force=options.force)
    errors = tuple(str(e) for e in table["error"].fillna("") if e)
    return StudyReport(folder=folder, computed=len(todo), cached=n_cached, failed=len(errors), errors=errors)


def load_cached_row(path: Path, point: ParetoPoint) -> dict[str, object] | None:
    """A point's cached row, or None if there is none or it was discarded (not a regular file of at most 64 kB of
    JSON holding exactly the front's columns, with this point's parameter and method, numbers where numbers go):
    one warning line, and the point is computed again. The file name is the point's key, never its content."""
    try:
        data = read_capped(path, 2**16)
        if data is None:
            return None
        row = parse_json(data)
        if not isinstance(row, dict) or set(row) != set(FRONT_COLUMNS):
            raise CacheEntryError(f"is not a row with exactly the columns {', '.join(FRONT_COLUMNS)}")
        if row["param"] != point.param or row["method"] != point.method:
            raise CacheEntryError("belongs to another point (param or method differ)")
        text = ("param", "method", "disturbance", "start", "error")
        if not all(isinstance(row[key], str) for key in text) or not all(
                isinstance(row[key], int | float) and not isinstance(row[key], bool)
                for key in FRONT_COLUMNS if key not in text):
            raise CacheEntryError("has a value of the wrong type")
    except CacheEntryError as exc:
        discard(path, str(exc))
        return None
    return row


def summary_markdown(config: ParetoConfig, table: pd.DataFrame) -> str:
    """``summary.md``: every point, grouped by parameter and disturbance."""
    lines = [f"# {config.study}", "", config.description.strip(), "",
             "Gain: Fisher information against the benchmark under the same disturbance; RMSE in kPa.", ""]
    shown = ["method", "q_I", "r", "tracking_rmse_kpa", "fisher_gain_pct", "start", "error"]
    for (param, dist), group in table.groupby(["param", "disturbance"], sort=False):
        lines += [f"## {param}, disturbance {dist}", "", *markdown_table(group[shown].fillna({"start": "",
                                                                                            "error": ""})), ""]
    return "\n".join(lines)


def plot_fronts(table: pd.DataFrame) -> Figure:
    """Gain against tracking RMSE: one panel per parameter and disturbance, every method's points and envelope."""
    panels = list(table.groupby(["param", "disturbance"], sort=False))
    fig, axes = new_figure(1, len(panels), figsize=(4.2 * len(panels), 3.8), squeeze=False)
    styles = {"benchmark": ("k", "s"), "fold": ("tab:blue", "o"), "tangent": ("tab:orange", "^"),
              "tangent_multistart": ("tab:red", "v"), "offline": ("tab:green", "D")}
    for ax, ((param, dist), group) in zip(axes[0], panels, strict=True):
        ok = group[group["error"].fillna("") == ""]
        for method, (color, marker) in styles.items():
            points = ok[ok["method"] == method]
            if points.empty:
                continue
            ax.scatter(points["tracking_rmse_kpa"], points["fisher_gain_pct"], s=16, color=color, marker=marker,
                       alpha=0.6)
            front = pareto_envelope(points["tracking_rmse_kpa"], points["fisher_gain_pct"])
            ax.plot(front["tracking_rmse_kpa"], front["fisher_gain_pct"], color=color, label=method)
        ax.set(title=f"{param}, {dist}", xlabel="tracking RMSE (kPa)", ylabel="FI gain vs benchmark (%)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
