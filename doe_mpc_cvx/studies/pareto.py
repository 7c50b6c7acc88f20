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

The model is the default cathode (its polarization curve, pressure reference and limits) or a registered kind
(``model: {kind, values}``, as in ``kind: multi``) with its ``benchmark`` (random steps or a PRBS, which also is
the ``benchmark`` row), ``reference``, ``n_steps`` and ``limits`` in its own units; the offline optimum is left out
(with the reason in ``summary.md``) for a model it cannot handle (a nonlinear one). Every gain is against the
benchmark under the same disturbance; every Fisher information is computed from the input actually applied with
the exact sensitivity model. It writes ``results/<study>/fronts.csv`` (also as ``summary.csv``, for ``doe-mpc
show``; one row per point: ``param, method, disturbance, q_I, r, tracking_rmse_kpa, fisher_gain_pct, ...``;
another model's RMSE and slack are ``tracking_rmse`` and ``max_slack``, over all outputs in the QP's output units
``y / output_scale``), ``envelopes.csv`` (the
upper envelope of each method's points, :func:`~doe_mpc_cvx.analysis.offline.pareto_envelope`), ``summary.md`` and
``fronts.png``. Points run on the command's worker pool and are cached one JSON file each under ``cache/`` (key:
the point and the study's shared settings), so a rerun only computes new points.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass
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
from ..control.result import Channels
from ..errors import CacheEntryError, ConfigError, DoeMpcError
from ..files import prepare_study_folder, write_if_changed
from ..keys import digest
from ..maths.sensitivity import DEFAULT_DT, fisher_information
from ..maths.signals import polarization_curve
from ..models import Limits
from ..models.registry import model_source_digest
from ..plots import new_figure
from .bounds import CrossFieldError
from .cache import EntryCache
from .executors import run_points
from .model_section import (
    ReferenceSteps,
    benchmark_input,
    build_model,
    check_levels,
    limits_for,
    reference_levels,
    reference_steps,
    series,
    study_dt,
)
from .mpc import build_controller
from .outputs import FigureJob, markdown_table, render_figures
from .pareto_config import PARETO_CACHE_VERSION, ParetoConfig, ParetoModel, check_disturbances, front_columns
from .pareto_config import parse_pareto_study as parse_pareto_study  # the kind's parser, also from here
from .runner import RunOptions, StudyReport, describe_refusals

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from ..control.controller import DoeMpc

@dataclass(frozen=True)
class ParetoPoint:
    """One point of a front: method, parameter, disturbance (None or ``(t, amplitude)``), weights, and the study's
    model and experiment: ``setting``, the JSON of its :class:`~doe_mpc_cvx.studies.pareto_config.ParetoModel`
    (empty for the default cathode), with ``model_source``, the digest of a registered model's code."""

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
    setting: str = ""
    model_source: str | None = None

    def key(self) -> str:
        return digest({"version": PARETO_CACHE_VERSION, **asdict(self)}, 20)  # the one key scheme

    def label(self) -> str:
        """A readable id: ``<param>-<method>-<disturbance>-qI<q_I>-r<r>`` (``r auto`` for the fold)."""
        dist = "none" if self.disturbance is None else f"step{self.disturbance[1]:g}at{self.disturbance[0]:g}"
        r = "auto" if self.method == "fold" else ("" if np.isnan(self.r) else f"{self.r:g}")
        return f"{self.param}-{self.method}-{dist}-qI{self.q_I:g}" + (f"-r{r}" if r else "")

    def input_step(self) -> InputStep | None:
        return None if self.disturbance is None else InputStep(*self.disturbance)

    @property
    def cathode(self) -> bool:
        return _section(self.setting).cathode


@functools.lru_cache(maxsize=8)
def _section(setting: str) -> ParetoModel:
    return ParetoModel.model_validate_json(setting) if setting else ParetoModel()


def _setting_of(config: ParetoConfig) -> tuple[str, str | None]:
    """The ``setting`` and ``model_source`` of a study's points."""
    section = config.setting
    if section == ParetoModel():
        return "", None
    return section.model_dump_json(), model_source_digest(config.model.kind)


def left_out(config: ParetoConfig) -> dict[str, str]:
    """The methods of the fronts that the study's model cannot have, with the reason (the offline optimum takes a
    linear model only); their points are left out of the study and the reason is written in ``summary.md``."""
    if config.cathode or not any(grid.offline_q_I for grid in config.fronts.values()):
        return {}
    if getattr(build_model(config.model), "is_nonlinear", False):
        return {"offline": "the offline optimum needs a linear model (its QPs take the outputs as affine in the "
                           f"input) and model {config.model.kind!r} is nonlinear"}
    return {}


def study_points(config: ParetoConfig) -> list[ParetoPoint]:
    """Every point of the study, in the order of ``fronts.csv`` (tangent points only if the option exists)."""
    setting, source = _setting_of(config)
    shared = {"q_R": config.q_R, "horizon": config.horizon, "reversal_starts": config.reversal_starts,
              "reversals": config.offline.reversals, "tol": config.offline.tol, "max_iter": config.offline.max_iter,
              "setting": setting, "model_source": source}
    skipped = left_out(config)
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
            if "offline" not in skipped:
                points += [point("offline", q, r) for q in grid.offline_q_I for r in grid.offline_r]
    return points


def _controller(point: ParetoPoint, model: Any, limits: Limits | None = None, dt: float | None = None) -> DoeMpc:
    """The online design of a ``fold``, ``tangent`` or ``tangent_multistart`` point (default: the model's limits
    and sample time)."""
    options: dict[str, Any] = {"r": "auto", "convexify": "fold", "reversal_starts": 0} if point.method == "fold" else {
        "r": point.r, "convexify": "tangent",
        "reversal_starts": point.reversal_starts if point.method == "tangent_multistart" else 0}
    if dt is not None:
        options["dt"] = dt
    return build_controller(model, point, limits or model.default_limits(), q_I=point.q_I, **options)


@dataclass(frozen=True)
class _Setting:
    """What every point of a study shares: the model, its sample time and limits, the benchmark's command and the
    absolute reference (each (N,) for one channel, else (N, m) and (N, p); read-only) and the channels' names,
    units and output scale. The cathode's: its polarization curve and pressure response at 0.1 s, its limits."""

    model: Any
    dt: float
    limits: Limits
    bench: np.ndarray
    reference: np.ndarray
    channels: Channels
    cathode: bool

    @classmethod
    def build(cls, section: ParetoModel) -> _Setting:
        model = build_model(section.model)
        if section.cathode:
            dt, limits = DEFAULT_DT, model.default_limits()
            bench, reference = polarization_curve(model, dt=dt), benchmark_reference(model, dt)
        else:  # the builders the multi kind uses: its benchmark, sample time, limits and steps reference
            dt, limits = study_dt(section, model), limits_for(section, model)  # type: ignore[arg-type]
            bench = series(benchmark_input(section, model, limits, dt))  # type: ignore[arg-type]
            n, op = bench.shape[0], model.operating_point()
            scale = np.asarray(model.output_scale, dtype=float)
            check_levels(reference_levels(section.reference, op.y0 / scale), model, limits)
            if isinstance(section.reference, ReferenceSteps):
                reference = series(reference_steps(section.reference, op.y0, scale, n, dt))
            elif section.reference == "benchmark":
                reference = output_response(model, bench, dt)
            else:
                reference = series(np.tile(op.y0, (n, 1)))
        for values in (bench, reference):
            values.setflags(write=False)
        channels = Channels.of(model, _width(bench), _width(reference), tuple(model.param_names))
        return cls(model, dt, limits, bench, reference, channels, section.cathode)

    @property
    def n_steps(self) -> int:
        return int(self.bench.shape[0])

    def rmse(self, y: np.ndarray, reference: np.ndarray) -> float:
        """Tracking RMSE over every output in the QP's output units (``y / output_scale``)."""
        n = np.shape(y)[0]
        err = (np.reshape(y, (n, -1)) - np.reshape(reference, (n, -1))) / self.channels.output_scale
        return float(np.sqrt(np.mean(err**2)))

    def describe(self, step: InputStep | None) -> str:
        """``none`` or ``step -50 A at 70 s``, in the inputs' unit (where they share one) and the model's time
        unit."""
        units = set(self.channels.input_units)
        text = describe_disturbance(step, units.pop() if len(units) == 1 else "")
        unit = self.channels.time_unit
        return text if step is None or unit == "s" else f"{text.removesuffix(' s')} {unit}"


def _width(values: np.ndarray) -> int:
    return 1 if values.ndim == 1 else int(values.shape[1])


@functools.lru_cache(maxsize=2)
def _built(setting: str, source: str | None) -> _Setting:
    """:meth:`_Setting.build` once per process and study (``source``, the digest of a registered model's code, so
    that an edited models file builds it again)."""
    return _Setting.build(_section(setting))


@functools.lru_cache(maxsize=8)
def _benchmark(setting: str, source: str | None, param: str, disturbance: tuple[float, float] | None
               ) -> tuple[np.ndarray, float]:
    """The benchmark's input as applied under the disturbance (read-only) and its Fisher information of
    ``param``; once per process and (study, parameter, disturbance)."""
    s = _built(setting, source)
    step = None if disturbance is None else InputStep(*disturbance)
    applied = applied_current(s.bench, step, s.limits, s.dt)
    applied.setflags(write=False)
    return applied, float(fisher_information(s.model, applied, param, dt=s.dt))


def prepared(config: ParetoConfig) -> _Setting:
    """The study's model, benchmark and reference, built in this process and checked: a model other than the
    cathode takes disturbances within its inputs' range, and the benchmark must carry information about every
    front's parameter (the gains are relative to it); a :class:`ConfigError` line otherwise."""
    setting, source = _setting_of(config)
    s = _built(setting, source)
    if not s.cathode:  # the cathode's range is checked with the schema
        u_min, u_max, _ = s.limits.inputs(_width(s.bench))
        units = set(s.channels.input_units)
        unit = f"{units.pop()} " if len(units) == 1 else ""
        try:
            check_disturbances(config, float(np.min(u_max - u_min)), f"{unit}(the inputs' range)")
        except CrossFieldError as exc:
            raise ConfigError(str(exc)) from None
    for param in config.fronts:
        _, fisher = _benchmark(setting, source, param, None)
        if not fisher > 0:
            raise ConfigError(f"benchmark: gives no information about {param} (Fisher information {fisher:g}), so "
                              "no gain can be relative to it: give a benchmark that excites it")
    return s


def check_pareto_study(config: ParetoConfig) -> list[str]:
    """Build the model, benchmark and every online point's controller as ``run`` would; one message per distinct
    refusal."""
    try:
        s = prepared(config)
    except DoeMpcError as exc:
        return [str(exc)]
    refused: dict[str, list[str]] = {}
    for point in study_points(config):
        if point.method in ("fold", "tangent", "tangent_multistart"):
            try:
                _controller(point, s.model, s.limits, s.dt)
            except DoeMpcError as exc:
                refused.setdefault(str(exc), []).append(point.label())
    return describe_refusals(refused, "point")


def run_point(point: ParetoPoint) -> dict[str, object]:
    """Compute one point's row (a refused controller becomes a row with its error)."""
    s = _built(point.setting, point.model_source)
    model, limits, dt = s.model, s.limits, s.dt
    disturbance = point.input_step()
    bench_applied, fisher_bench = _benchmark(point.setting, point.model_source, point.param, point.disturbance)
    suffix = "_kpa" if s.cathode else ""
    row: dict[str, object] = {key: float("nan") for key in front_columns(s.cathode)} | {
        "param": point.param, "method": point.method, "disturbance": s.describe(disturbance), "q_I": point.q_I,
        "r": point.r, "fisher_benchmark": fisher_bench, "start": "", "error": "",
    }
    try:
        if point.method == "benchmark":
            y = output_response(model, bench_applied, dt)
            fisher = fisher_information(model, bench_applied, point.param, dt=dt)
            rmse = _rmse_kpa(y, s.reference) if s.cathode else s.rmse(y, s.reference)
            row |= {f"max_slack{suffix}": 0.0, "solver_failures": 0}
        elif point.method == "offline":
            starts = default_starts(model, s.n_steps, limits, dt, point.reversals, benchmark=s.bench)
            design = offline_optimum(model, point.param, point.q_R, point.q_I, point.r, reference=s.reference,
                                     limits=limits, dt=dt, disturbance=disturbance, starts=starts, tol=point.tol,
                                     max_iter=point.max_iter)
            fisher, rmse = design.fisher, design.tracking_rmse_scaled
            row |= {"start": design.start, "iterations": design.iterations, f"max_slack{suffix}": 0.0,
                    "solver_failures": 0}
        else:
            ctrl = _controller(point, model, limits, dt)
            result = run_closed_loop(model, ctrl, disturbance, s.reference, s.n_steps)
            fisher = result.fisher
            rmse = result.tracking_rmse_kpa if s.cathode else s.rmse(result.y, result.y_ref)
            row |= {"r": ctrl.r, f"max_slack{suffix}": result.max_slack_kpa,
                    "solver_failures": result.solver_failures}
    except DoeMpcError as exc:
        row["error"] = str(exc)
        return row
    row |= {"fisher": float(fisher), f"tracking_rmse{suffix}": float(rmse),
            "fisher_gain_pct": float(100.0 * (fisher / fisher_bench - 1.0))}
    return row


def point_task(point: ParetoPoint) -> tuple[ParetoPoint, dict[str, object]]:
    """:func:`run_point` as an executor's point: the point with its row, so that rows in any order find it."""
    return point, run_point(point)


def _rmse_kpa(y: np.ndarray, reference: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.ravel(y) - reference[: np.size(y)]) ** 2)) / 1000.0)


def _rmse_column(table: pd.DataFrame) -> str:
    """The RMSE column of a front table: ``tracking_rmse_kpa`` (the cathode) or ``tracking_rmse``."""
    return "tracking_rmse_kpa" if "tracking_rmse_kpa" in table else "tracking_rmse"


def rmse_unit(config: ParetoConfig) -> str:
    """The unit of the RMSE and slack columns: kPa for the cathode, else the outputs' display unit (``y /
    output_scale`` in ``ModelInfo.output_units``, the QP's output unit) where they share one."""
    if config.cathode:
        return "kPa"
    units = set(build_model(config.model).info.output_units)
    return units.pop() if len(units) == 1 and "" not in units else "output-scale units"


def envelopes(table: pd.DataFrame) -> pd.DataFrame:
    """The upper envelope (Pareto front) of each (param, disturbance, method)'s points."""
    parts = []
    column = _rmse_column(table)
    ok = table[table["error"].fillna("") == ""]
    for (param, dist, method), group in ok.groupby(["param", "disturbance", "method"], sort=False):
        front = pareto_envelope(group[column], group["fisher_gain_pct"], column)
        parts.append(front.assign(param=param, disturbance=dist, method=method))
    columns = ["param", "disturbance", "method", column, "fisher_gain_pct"]
    return pd.concat(parts, ignore_index=True)[columns] if parts else pd.DataFrame(columns=columns)


def run_pareto_study(config: ParetoConfig, options: RunOptions) -> StudyReport:
    """Compute the points not in ``cache/`` on the shared pool, then write fronts, envelopes, summary and figure."""
    folder = prepare_study_folder(options.out_root, config.study)
    cache = EntryCache(folder / "cache", root=folder)
    points = study_points(config)
    rows: dict[str, dict[str, object]] = {}
    if not options.force:
        for point in points:
            row = load_cached_row(cache, point)
            if row is not None:
                rows[point.key()] = row
    n_cached = len(rows)
    todo = [p for p in points if p.key() not in rows]
    if todo:
        prepared(config)  # here first: a mistake in the model or its benchmark is one line before any worker starts

    def keep(point: ParetoPoint, row: dict[str, object]) -> None:  # cached as soon as it is done
        rows[point.key()] = row
        cache.store(point.key(), row)

    for point, row in run_points(point_task, todo, options, config.study):
        keep(point, row)
    table = pd.DataFrame([rows[p.key()] for p in points], columns=list(front_columns(config.cathode)))
    table.insert(0, "run_id", [p.label() for p in points])
    fronts = envelopes(table)
    for name, frame in (("fronts.csv", table), ("summary.csv", table), ("envelopes.csv", fronts)):  # summary: `show`
        write_if_changed(folder / name, frame.to_csv(index=False), root=folder)
    markdown = summary_markdown(config, table)
    write_if_changed(folder / "summary.md", markdown, root=folder)
    args = (table,) if config.cathode else (table, rmse_unit(config))
    render_figures([FigureJob(folder / "fronts.png", plot_fronts, args)], options.pool, root=folder,
                   force=options.force)
    errors = tuple(str(e) for e in table["error"].fillna("") if e)
    return StudyReport(folder=folder, computed=len(todo), cached=n_cached, failed=len(errors), errors=errors)


#: The columns of a point that ran that must be finite numbers (as the cathode's names them).
FINITE_WHEN_RUN = ("q_I", "tracking_rmse_kpa", "fisher_gain_pct", "fisher", "fisher_benchmark", "max_slack_kpa",
                   "solver_failures")


def load_cached_row(cache: EntryCache, point: ParetoPoint) -> dict[str, object] | None:
    """A point's cached row, or None if there is none or it was discarded (:meth:`EntryCache.load`, and not a row
    of exactly the front's columns with this point's parameter, method and ``q_I``, text and numbers where they
    go, finite numbers where the point ran): one warning line, and the point is computed again."""
    columns = front_columns(point.cathode)
    text = ("param", "method", "disturbance", "start", "error")

    def check(row: Any, arrays: dict[str, np.ndarray]) -> None:
        if not isinstance(row, dict) or set(row) != set(columns):
            raise CacheEntryError(f"is not a row with exactly the columns {', '.join(columns)}")
        if not all(isinstance(row[key], str) for key in text) or not all(
                isinstance(row[key], int | float) and not isinstance(row[key], bool)
                for key in columns if key not in text):
            raise CacheEntryError("has a value of the wrong type")
        if row["param"] != point.param or row["method"] != point.method or row["q_I"] != point.q_I:
            raise CacheEntryError("belongs to another point (param, method or q_I differ)")
        finite = [key if point.cathode else key.removesuffix("_kpa") for key in FINITE_WHEN_RUN]
        if not row["error"] and not all(np.isfinite(row[key]) for key in finite):
            raise CacheEntryError(f"has a value of {', '.join(finite)} that is not a finite number")

    found = cache.load(point.key(), max_bytes=2**16, check=check)
    return None if found is None else found[0]


def summary_markdown(config: ParetoConfig, table: pd.DataFrame) -> str:
    """``summary.md``: every point, grouped by parameter and disturbance, and the methods left out with why."""
    if config.cathode:
        units = "RMSE in kPa."
    else:
        units = (f"RMSE over every output and largest output-limit slack (max_slack) in {rmse_unit(config)} "
                 "(y / output_scale, the QP's output unit; q_R is per its square).")
    lines = [f"# {config.study}", "", config.description.strip(), "",
             f"Gain: Fisher information against the benchmark under the same disturbance; {units}", ""]
    n_offline = len(config.disturbances) * sum(len(g.offline_q_I) * len(g.offline_r) for g in config.fronts.values())
    for method, reason in left_out(config).items():
        lines += [f"Left out: {method} ({n_offline} points): {reason}.", ""]
    shown = ["method", "q_I", "r", _rmse_column(table), "fisher_gain_pct", "start", "error"]
    for (param, dist), group in table.groupby(["param", "disturbance"], sort=False):
        lines += [f"## {param}, disturbance {dist}", "", *markdown_table(group[shown].fillna({"start": "",
                                                                                            "error": ""})), ""]
    return "\n".join(lines)


def plot_fronts(table: pd.DataFrame, unit: str = "kPa") -> Figure:
    """Gain against tracking RMSE (in ``unit``): one panel per parameter and disturbance, every method's points and
    envelope."""
    column = _rmse_column(table)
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
            ax.scatter(points[column], points["fisher_gain_pct"], s=16, color=color, marker=marker,
                       alpha=0.6)
            front = pareto_envelope(points[column], points["fisher_gain_pct"], column)
            ax.plot(front[column], front["fisher_gain_pct"], color=color, label=method)
        ax.set(title=f"{param}, {dist}", xlabel=f"tracking RMSE ({unit})", ylabel="FI gain vs benchmark (%)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
