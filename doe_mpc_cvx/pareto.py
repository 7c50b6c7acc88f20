"""The Pareto study (``kind: pareto`` YAML): tracking against information, online methods beside the offline optimum.

For each parameter and disturbance of the study it computes one point per weight of each method:

* ``benchmark``: the polarization curve itself (gain 0 by definition; its tracking error is that of its own
  pressure response, 0 undisturbed);
* ``fold``: :class:`~doe_mpc_cvx.mpc.DoeMpc` with the paper's convexity condition (``convexify="fold"``,
  ``r = "auto"``), over ``q_I``;
* ``tangent``: ``DoeMpc(convexify="tangent")`` over ``q_I x r`` with ``r`` absolute (any ``r >= 0``); left out
  when the installed ``DoeMpc`` has no ``convexify`` option;
* ``offline``: the offline optimum over the whole experiment (:func:`~doe_mpc_cvx.offline.offline_optimum`,
  hard limits, the disturbance known in advance), over ``q_I x r``.

Every gain is against the benchmark under the same disturbance; every Fisher information is computed from the
current actually applied with the exact sensitivity model. It writes ``results/<study>/fronts.csv`` (also as
``summary.csv``, for ``doe-mpc show``; one row per
point: ``param, method, disturbance, q_I, r, tracking_rmse_kpa, fisher_gain_pct, ...``), ``envelopes.csv`` (the
upper envelope of each method's points, :func:`~doe_mpc_cvx.offline.pareto_envelope`), ``summary.md`` and
``fronts.png``. Points run on the command's worker pool and are cached one JSON file each under ``cache/`` (key:
the point and the study's shared settings), so a rerun only computes new points.
"""

from __future__ import annotations

import hashlib
import inspect
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, NonNegativeFloat, PositiveFloat, ValidationError

from .config import one_line_error
from .errors import DoeMpcError
from .models import CathodeModel
from .mpc import DoeMpc
from .offline import default_starts, offline_optimum, pareto_envelope
from .outputs import FigureJob, atomic_write, render_figures
from .runner import RunOptions, StudyReport
from .sensitivity import DEFAULT_DT, fisher_information
from .signals import polarization_curve
from .simulate import (
    InputStep,
    applied_current,
    benchmark_reference,
    describe_disturbance,
    output_response,
    run_closed_loop,
)
from .workers import reuse_or_start

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: Bump when a point's numbers would change for the same configuration (invalidates ``cache/``).
PARETO_CACHE_VERSION = 1
FRONT_COLUMNS = ("param", "method", "disturbance", "q_I", "r", "tracking_rmse_kpa", "fisher_gain_pct", "fisher",
                 "fisher_benchmark", "max_slack_kpa", "solver_failures", "start", "iterations", "error")
METHODS = ("benchmark", "fold", "tangent", "offline")


def tangent_available() -> bool:
    """Whether the installed :class:`DoeMpc` has the ``convexify`` option (the ``tangent`` method)."""
    return "convexify" in inspect.signature(DoeMpc.__init__).parameters


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class StepDisturbance(_Strict):
    """An input step of ``amplitude`` (A) from ``t`` (s) on."""

    t: NonNegativeFloat = 70.0
    amplitude: float = -50.0


class FrontGrid(_Strict):
    """The weights of one parameter's fronts: ``q_I`` of the fold; ``q_I x r`` (r absolute) of the tangent and
    offline methods."""

    fold_q_I: tuple[PositiveFloat, ...] = ()
    tangent_q_I: tuple[PositiveFloat, ...] = ()
    tangent_r: tuple[NonNegativeFloat, ...] = ()
    offline_q_I: tuple[NonNegativeFloat, ...] = ()
    offline_r: tuple[NonNegativeFloat, ...] = (0.0,)


class OfflineChoice(_Strict):
    """Settings of the offline optimum: triangle-wave starts (reversals), tolerance and iteration cap per start."""

    reversals: tuple[int, ...] = (3, 4)
    tol: PositiveFloat = 1e-6
    max_iter: int = Field(60, ge=1, le=1000)


class ParetoConfig(_Strict):
    """A validated ``kind: pareto`` study on the default cathode and its limits."""

    kind: Literal["pareto"]
    study: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = ""
    q_R: PositiveFloat = 1.0
    horizon: int = Field(50, ge=1, le=500)
    disturbances: tuple[Literal["none"] | StepDisturbance, ...] = ("none",)
    fronts: dict[Literal["c", "V"], FrontGrid]
    offline: OfflineChoice = OfflineChoice()

    @property
    def runs(self) -> list[ParetoPoint]:
        """Every point of the study (:func:`study_points`)."""
        return study_points(self)


def parse_pareto_study(raw: dict[str, Any], path: Path) -> ParetoConfig:
    """Validate a parsed ``kind: pareto`` study; raise :class:`ConfigError` with one line naming what to change."""
    try:
        return ParetoConfig.model_validate(raw)
    except ValidationError as exc:
        raise one_line_error(path, "", exc, ParetoConfig) from None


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
    reversals: tuple[int, ...]
    tol: float
    max_iter: int

    def key(self) -> str:
        text = json.dumps({"version": PARETO_CACHE_VERSION, **asdict(self)}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    def label(self) -> str:
        """A readable id: ``<param>-<method>-<disturbance>-qI<q_I>-r<r>`` (``r auto`` for the fold)."""
        dist = "none" if self.disturbance is None else f"step{self.disturbance[1]:g}at{self.disturbance[0]:g}"
        r = "auto" if self.method == "fold" else ("" if np.isnan(self.r) else f"{self.r:g}")
        return f"{self.param}-{self.method}-{dist}-qI{self.q_I:g}" + (f"-r{r}" if r else "")

    def input_step(self) -> InputStep | None:
        return None if self.disturbance is None else InputStep(*self.disturbance)


def study_points(config: ParetoConfig) -> list[ParetoPoint]:
    """Every point of the study, in the order of ``fronts.csv`` (tangent points only if the option exists)."""
    shared = {"q_R": config.q_R, "horizon": config.horizon, "reversals": config.offline.reversals,
              "tol": config.offline.tol, "max_iter": config.offline.max_iter}
    tangent = tangent_available()
    points = []
    for dist in config.disturbances:
        d = None if dist == "none" else (float(dist.t), float(dist.amplitude))
        for param, grid in config.fronts.items():
            def point(method: str, q_I: float, r: float, param: str = param, d: Any = d) -> ParetoPoint:
                return ParetoPoint(method, param, d, float(q_I), float(r), **shared)

            points.append(point("benchmark", 0.0, float("nan")))
            points += [point("fold", q, float("nan")) for q in grid.fold_q_I]
            if tangent:
                points += [point("tangent", q, r) for q in grid.tangent_q_I for r in grid.tangent_r]
            points += [point("offline", q, r) for q in grid.offline_q_I for r in grid.offline_r]
    return points


def run_point(point: ParetoPoint) -> dict[str, object]:
    """Compute one point's row (a refused controller becomes a row with its error)."""
    model = CathodeModel()
    limits = model.default_limits()
    disturbance = point.input_step()
    bench = polarization_curve(model, dt=DEFAULT_DT)
    bench_applied = applied_current(bench, disturbance, limits, DEFAULT_DT)
    fisher_bench = float(fisher_information(model, bench_applied, point.param))
    reference = benchmark_reference(model, DEFAULT_DT)
    row: dict[str, object] = {key: float("nan") for key in FRONT_COLUMNS} | {
        "param": point.param, "method": point.method, "disturbance": describe_disturbance(disturbance),
        "q_I": point.q_I, "r": point.r, "fisher_benchmark": fisher_bench, "start": "", "error": "",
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
            options: dict[str, Any] = {"r": "auto"} if point.method == "fold" else {"r": point.r,
                                                                                      "convexify": "tangent"}
            ctrl = DoeMpc(model, param=point.param, q_R=point.q_R, q_I=point.q_I, horizon=point.horizon,
                          limits=limits, backend="daqp", **options)
            result = run_closed_loop(model, ctrl, disturbance, reference, bench.size)
            fisher, rmse = result.fisher, result.tracking_rmse_kpa
            row |= {"r": ctrl.r, "max_slack_kpa": result.max_slack_kpa, "solver_failures": result.solver_failures}
    except DoeMpcError as exc:
        row["error"] = str(exc)
        return row
    row |= {"fisher": float(fisher), "tracking_rmse_kpa": float(rmse),
            "fisher_gain_pct": float(100.0 * (fisher / fisher_bench - 1.0))}
    return row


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
    folder = Path(options.out_root) / config.study
    cache = folder / "cache"
    points = study_points(config)
    rows: dict[str, dict[str, object]] = {}
    if not options.force:
        for point in points:
            path = cache / f"{point.key()}.json"
            if path.is_file():
                rows[point.key()] = json.loads(path.read_text())
    n_cached = len(rows)
    todo = [p for p in points if p.key() not in rows]
    def keep(point: ParetoPoint, row: dict[str, object]) -> None:  # cached as soon as it is done
        rows[point.key()] = row
        text = json.dumps(row)
        atomic_write(cache / f"{point.key()}.json", lambda path: path.write_text(text))

    if options.jobs > 1 and len(todo) > 1:
        with reuse_or_start(options.pool, options.jobs) as pool:
            for point, row in zip(todo, pool.map(run_point, todo), strict=True):
                keep(point, row)
    else:
        for point in todo:
            keep(point, run_point(point))
    table = pd.DataFrame([rows[p.key()] for p in points], columns=list(FRONT_COLUMNS))
    table.insert(0, "run_id", [p.label() for p in points])
    fronts = envelopes(table)
    atomic_write(folder / "fronts.csv", lambda path: table.to_csv(path, index=False))
    atomic_write(folder / "summary.csv", lambda path: table.to_csv(path, index=False))  # for `doe-mpc show`
    atomic_write(folder / "envelopes.csv", lambda path: fronts.to_csv(path, index=False))
    markdown = summary_markdown(config, table)
    atomic_write(folder / "summary.md", lambda path: path.write_text(markdown))
    render_figures([FigureJob(folder / "fronts.png", plot_fronts, (table,))], options.pool)
    failed = int((table["error"].fillna("") != "").sum())
    return StudyReport(folder=folder, computed=len(todo), cached=n_cached, failed=failed)


def summary_markdown(config: ParetoConfig, table: pd.DataFrame) -> str:
    """``summary.md``: every point, grouped by parameter and disturbance."""
    lines = [f"# {config.study}", "", config.description.strip(), "",
             "Gain: Fisher information against the benchmark under the same disturbance; RMSE in kPa.", ""]
    shown = ["method", "q_I", "r", "tracking_rmse_kpa", "fisher_gain_pct", "start", "error"]
    for (param, dist), group in table.groupby(["param", "disturbance"], sort=False):
        lines += [f"## {param}, disturbance {dist}", "", "| " + " | ".join(shown) + " |",
                  "|" + "---|" * len(shown)]
        for _, row in group.iterrows():
            cells = [f"{row[c]:.4g}" if isinstance(row[c], float) else str(row[c]) for c in shown]
            lines.append("| " + " | ".join("" if c == "nan" else c for c in cells) + " |")
        lines.append("")
    return "\n".join(lines)


def plot_fronts(table: pd.DataFrame) -> Figure:
    """Gain against tracking RMSE: one panel per parameter and disturbance, every method's points and envelope."""
    import matplotlib.pyplot as plt

    panels = list(table.groupby(["param", "disturbance"], sort=False))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.8), squeeze=False)
    styles = {"benchmark": ("k", "s"), "fold": ("tab:blue", "o"), "tangent": ("tab:orange", "^"),
              "offline": ("tab:green", "D")}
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
