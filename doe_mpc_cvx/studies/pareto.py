"""The Pareto study (``kind: pareto`` YAML): tracking against information, online methods beside the offline optimum.

For each parameter and disturbance of the study it computes one point per weight of each method:

* ``benchmark``: the polarization curve itself (gain 0 by definition; its tracking error is that of its own
  pressure response, 0 undisturbed);
* ``fold``: :class:`~doe_mpc_cvx.control.controller.DoeMpc` with the paper's convexity condition (``convexify="fold"``,
  ``r = "auto"``), over ``q_I``;
* ``tangent``: ``DoeMpc(convexify="tangent")`` over ``q_I x r`` with ``r`` absolute (any ``r >= 0``);
* ``tangent_multistart``: the same with the study's ``reversal_starts`` and ``pulse_starts`` extra linearisation
  points per step (rate-limit plans that reverse once, rate-limit pulses), keeping the best local solution, over
  ``q_I x r``;
* ``offline``: the offline optimum over the whole experiment (:func:`~doe_mpc_cvx.analysis.offline.offline_optimum`,
  hard limits, the disturbance known in advance), over ``q_I x r``.

The model is the default cathode or a registered kind (``model: {kind, values}``, as in ``kind: multi``) with its
``benchmark`` (random steps or a PRBS), ``reference``, ``n_steps`` and ``limits`` in its own units; a method the
model cannot have (the offline optimum of a nonlinear one) is left out, with the reason in ``summary.md``. Every
gain is against the benchmark under the same disturbance, every Fisher information from the input actually
applied. It writes ``fronts.csv`` (also as ``summary.csv``, for ``doe-mpc show``; one row per point; another
model's RMSE and slack are ``tracking_rmse`` and ``max_slack`` in ``y / output_scale``), ``envelopes.csv`` (each
method's upper envelope), ``summary.md`` and ``fronts.png``. Points run on the command's worker pool and are cached
one file each under ``cache/``, so a rerun only computes new points.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from ..analysis.ceiling import information_ceiling, no_ceiling
from ..analysis.offline import MajoriserQp, OfflineProblem, default_starts, offline_optimum, pareto_envelope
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
from .bounds import MAX_Q_I
from .cache import EntryCache
from .executors import run_points
from .model_section import (
    benchmark_input,
    build_model,
    check_levels,
    limits_for,
    reference_levels,
    reference_output,
    series,
    study_dt,
)
from .mpc import build_controller, controller_kwargs
from .outputs import FigureJob, markdown_table, render_figures
from .pareto_config import (
    PARETO_CACHE_VERSION,
    ParetoConfig,
    ParetoModel,
    RmseLevels,
    check_disturbances,
    front_columns,
)
from .runner import RunOptions, StudyReport, refusals
from .schema import one_line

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
    pulse_starts: tuple[float, ...]
    #: the offline optimum's settings (``offline:``), on offline points only, so that they key no other point
    reversals: tuple[int, ...] = ()
    r_homotopy: tuple[float, ...] = ()
    tol: float = 0.0
    max_iter: int = 0
    setting: str = ""
    model_source: str | None = None
    #: RMSE targets (:class:`~doe_mpc_cvx.studies.pareto_config.RmseLevels`): one row each, ``q_I`` NaN here
    targets: tuple[float, ...] = ()
    tolerance: float = 0.0
    #: the keys of the online points whose applied inputs start an offline point (the same parameter and
    #: disturbance), so that its key changes with them
    start_from: tuple[str, ...] = ()

    def key(self) -> str:
        return digest({"version": PARETO_CACHE_VERSION, **asdict(self)}, 20)  # the one key scheme

    def label(self, target: float | None = None) -> str:
        """A readable id: ``<param>-<method>-<disturbance>-qI<q_I>-r<r>`` (``r auto`` for the fold), with
        ``rmse<target>`` in place of ``qI<q_I>`` for a point of an RMSE target and ``-N<horizon>`` for an online
        method."""
        dist = "none" if self.disturbance is None else f"step{self.disturbance[1]:g}at{self.disturbance[0]:g}"
        r = "auto" if self.method == "fold" else ("" if np.isnan(self.r) else f"{self.r:g}")
        weight = "" if self.method == "ceiling" else (f"-rmse{target:g}" if target is not None else
                                                       f"-qI{self.q_I:g}")
        horizon = f"-N{self.horizon}" if self.method in ONLINE else ""
        return f"{self.param}-{self.method}-{dist}{weight}" + (f"-r{r}" if r else "") + horizon

    def labels(self) -> list[str]:
        """The ids of the point's rows (one per target, or one)."""
        return [self.label(t) for t in self.targets] if self.targets else [self.label()]

    def input_step(self) -> InputStep | None:
        return None if self.disturbance is None else InputStep(*self.disturbance)

    @property
    def cathode(self) -> bool:
        return _section(self.setting).cathode


@functools.lru_cache(maxsize=8)
def _section(setting: str) -> ParetoModel:
    return ParetoModel.model_validate_json(setting) if setting else ParetoModel()


def _setting_of(config: ParetoConfig) -> tuple[str, str | None]:
    """The ``setting`` (the study's model and experiment, what every point shares) and ``model_source`` of a
    study's points."""
    section = ParetoModel(**{key: getattr(config, key) for key in ParetoModel.model_fields})
    if section == ParetoModel():
        return "", None
    return section.model_dump_json(), model_source_digest(config.model.kind)


def left_out(config: ParetoConfig) -> dict[str, str]:
    """The methods of the fronts that the study's model cannot have, with the reason (the offline optimum takes a
    linear model only; the ceiling a linear model of one input and one output); their points are left out of the
    study and the reason is written in ``summary.md``."""
    if config.cathode:
        return {}
    model = build_model(config.model)
    op = model.operating_point()
    reasons = {}
    ceiling = no_ceiling(model, np.atleast_1d(op.u0).size, np.atleast_1d(op.y0).size)
    if ceiling is not None:
        reasons["ceiling"] = ceiling
    if getattr(model, "is_nonlinear", False) and any(grid.offline_q_I for grid in config.fronts.values()):
        reasons["offline"] = ("the offline optimum needs a linear model (its QPs take the outputs as affine in the "
                              f"input) and model {config.model.kind!r} is nonlinear")
    return reasons


#: The online methods: their points are closed loops, whose applied inputs start the offline points.
ONLINE = ("fold", "tangent", "tangent_multistart")


def study_points(config: ParetoConfig) -> list[ParetoPoint]:
    """Every point of the study, in the order of ``fronts.csv`` (tangent points only if the option exists)."""
    setting, source = _setting_of(config)
    shared = {"q_R": config.q_R, "reversal_starts": config.reversal_starts, "pulse_starts": config.pulse_starts,
              "setting": setting, "model_source": source}
    offline = {"reversals": config.offline.reversals, "r_homotopy": config.offline.r_homotopy,
               "tol": config.offline.tol, "max_iter": config.offline.max_iter}
    skipped = left_out(config)
    nan = float("nan")
    points = []
    for dist in config.disturbances:
        d = None if dist == "none" else (float(dist.t), float(dist.amplitude))
        for param, grid in config.fronts.items():
            def point(method: str, q_I: float, r: float, param: str = param, d: Any = d, **extra: Any
                      ) -> ParetoPoint:
                return ParetoPoint(method, param, d, float(q_I), float(r), **shared, **extra)

            def grid_points(method: str, weights: Any, penalties: tuple[float, ...], horizons: tuple[int, ...] = (),
                            **extra: Any) -> list[ParetoPoint]:
                horizons = horizons or (config.horizon,)
                if isinstance(weights, RmseLevels):  # an online front shares its runs; offline targets run apart
                    fronts = [(e,) for e in weights.max_rmse] if method == "offline" else [weights.max_rmse]
                    return [point(method, nan, r, targets=targets, tolerance=weights.tolerance, horizon=h, **extra)
                            for h in horizons for r in penalties for targets in fronts]
                return [point(method, q, r, horizon=h, **extra) for h in horizons for q in weights for r in penalties]

            group = [point("benchmark", 0.0, nan, horizon=config.horizon),
                     *([] if "ceiling" in skipped else [point("ceiling", nan, nan, horizon=config.horizon)])]
            group += grid_points("fold", grid.fold_q_I, (nan,))
            group += grid_points("tangent", grid.tangent_q_I, grid.tangent_r, grid.tangent_horizon)
            group += grid_points("tangent_multistart", grid.multistart_q_I, grid.multistart_r, grid.multistart_horizon)
            if "offline" not in skipped:
                online = tuple(p.key() for p in group if p.method in ONLINE)
                group += grid_points("offline", grid.offline_q_I, grid.offline_r, start_from=online, **offline)
            points += group
    return points


def _controller_options(point: ParetoPoint, s: _Setting) -> dict[str, Any]:
    """The :class:`DoeMpc` keywords, all but ``q_I``, of a ``fold``, ``tangent`` or ``tangent_multistart`` point of
    the study ``s``: the fold's ``r`` automatic, the tangent's absolute, the extra starts of the multi-start front
    only."""
    options: dict[str, Any] = {"r": "auto", "convexify": "fold"} if point.method == "fold" else {
        "r": point.r, "convexify": "tangent"}
    if point.method != "tangent_multistart":
        options |= {"reversal_starts": 0, "pulse_starts": ()}
    return controller_kwargs(point, s.limits, dt=s.dt, **options)


def _controller(point: ParetoPoint, s: _Setting) -> DoeMpc:
    """The online design of a point of weight ``q_I``."""
    return build_controller(s.model, point, q_I=point.q_I, **_controller_options(point, s))


@dataclass(frozen=True)
class _Setting:
    """What every point of a study shares: the model, its sample time and limits, the benchmark's command and the
    absolute reference (each (N,) for one channel, else (N, m) and (N, p); read-only) and the channels' names,
    units and output scale. The cathode's: its polarization curve and pressure response at 0.1 s, its limits. The
    reference is simulated when first asked for (a rerun from the cache needs only the benchmark's shape)."""

    model: Any
    dt: float
    limits: Limits
    bench: np.ndarray
    channels: Channels
    section: ParetoModel

    @property
    def cathode(self) -> bool:
        return self.section.cathode

    @classmethod
    def build(cls, section: ParetoModel) -> _Setting:
        model = build_model(section.model)
        if section.cathode:
            dt, limits = DEFAULT_DT, model.default_limits()
            bench = polarization_curve(model, dt=dt)
        else:  # the builders the multi kind uses: its benchmark, sample time, limits and steps reference
            dt, limits = study_dt(section, model), limits_for(section, model)  # type: ignore[arg-type]
            bench = series(benchmark_input(section, model, limits, dt))  # type: ignore[arg-type]
            scale = np.asarray(model.output_scale, dtype=float)
            check_levels(reference_levels(section.reference, model.operating_point().y0 / scale), model, limits)
        bench.setflags(write=False)
        n_outputs = int(np.size(model.operating_point().y0))
        channels = Channels.of(model, _width(bench), n_outputs, tuple(model.param_names))
        return cls(model, dt, limits, bench, channels, section)

    @functools.cached_property
    def reference(self) -> np.ndarray:
        if self.section.cathode:
            reference = benchmark_reference(self.model, self.dt)
        else:
            reference = series(reference_output(self.section.reference, self.model, self.bench, self.dt))
        reference.setflags(write=False)
        return reference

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
        with one_line():
            check_disturbances(config, float(np.min(u_max - u_min)), f"{unit}(the inputs' range)")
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
    def build(point: ParetoPoint) -> DoeMpc:
        return _controller(replace(point, q_I=0.0) if point.targets else point, s)

    return refusals([p for p in study_points(config) if p.method in ONLINE], build, ParetoPoint.label, "point")


Row = dict[str, object]


#: The applied inputs of a study's online rows, by row id, with the RMSE target of each (NaN for a weight's row).
OnlineInputs = dict[str, tuple[float, np.ndarray]]


def run_point(point: ParetoPoint, starts: OnlineInputs | None = None) -> tuple[list[Row], dict[int, np.ndarray]]:
    """Compute one point's rows (one per RMSE target, or one; a refused controller or an unreachable target is a
    row with its error or note) and the applied input of each online row, by row index. ``starts``: the applied
    inputs of the study's online rows, which start an offline point beside the default starts (for a target,
    those of the same target)."""
    s = _built(point.setting, point.model_source)
    disturbance = point.input_step()
    bench_applied, fisher_bench = _benchmark(point.setting, point.model_source, point.param, point.disturbance)
    suffix = "_kpa" if s.cathode else ""
    targets = point.targets or (float("nan"),)
    rows: list[Row] = [{key: float("nan") for key in front_columns(s.cathode)} | {
        "param": point.param, "method": point.method, "disturbance": s.describe(disturbance), "q_I": point.q_I,
        "r": point.r, "horizon": point.horizon if point.method in ONLINE else float("nan"),
        f"max_rmse{suffix}": target, "fisher_benchmark": fisher_bench, "start": "", "note": "",
        "error": "",
    } for target in targets]
    inputs: dict[int, np.ndarray] = {}

    def fill(i: int, fisher: float, rmse: float, **more: object) -> None:
        rows[i] |= more | {"fisher": float(fisher), f"tracking_rmse{suffix}": float(rmse),
                           "fisher_gain_pct": float(100.0 * (fisher / fisher_bench - 1.0))}

    def fill_run(i: int, result: Any, r: float) -> None:
        rmse = result.tracking_rmse_kpa if s.cathode else s.rmse(result.y, result.y_ref)
        fill(i, result.fisher, rmse, r=r, **{f"max_slack{suffix}": result.max_slack_kpa,
                                            "solver_failures": result.solver_failures})
        inputs[i] = np.asarray(result.u, dtype=float)

    try:
        if point.method == "benchmark":
            y = output_response(s.model, bench_applied, s.dt)
            rmse = (float(np.sqrt(np.mean((np.ravel(y) - s.reference[: np.size(y)]) ** 2)) / 1000.0) if s.cathode
                    else s.rmse(y, s.reference))
            fill(0, fisher_bench, rmse, **{f"max_slack{suffix}": 0.0, "solver_failures": 0})
        elif point.method == "ceiling":
            ceiling = information_ceiling(s.model, point.param, s.n_steps, s.limits, dt=s.dt,
                                          starts=() if disturbance else (np.asarray(s.bench, dtype=float),),
                                          disturbance=disturbance)
            fill(0, ceiling.ceiling, float("nan"), note="no admissible input carries more information")
        elif point.method == "offline":
            _offline_rows(point, s, disturbance, starts or {}, fill)
        elif point.targets:
            from ..control.tuning import information_weights_for_rmse  # lazy: builds controllers (cvxpy)

            answers = information_weights_for_rmse(
                s.model, point.targets, reference=s.reference, n_steps=s.n_steps, tolerance=point.tolerance,
                controller=_controller_options(point, s), disturbance=disturbance,
                q_max=MAX_Q_I)
            for i, answer in enumerate(answers):
                rows[i]["q_I"] = answer.q_I
                if answer.rmse > answer.max_rmse:
                    rows[i]["note"] = f"unreachable: q_I = 0 already tracks at {answer.rmse:.4g}"
                    continue
                r = point.r if point.method != "fold" else _controller(
                    replace(point, q_I=answer.q_I), s).r  # the fold's r: r_min's, per q_I
                fill_run(i, answer.result, r)
                if not answer.within_tolerance:
                    rows[i]["note"] = ("loose: the largest weight tracks below the band" if answer.loose else
                                       "the RMSE jumps across the band here")
        else:
            ctrl = _controller(point, s)
            fill_run(0, run_closed_loop(s.model, ctrl, disturbance, s.reference, s.n_steps), ctrl.r)
    except DoeMpcError as exc:
        for row in rows:
            row["error"] = str(exc)
        return rows, {}
    return rows, inputs


def _offline_rows(point: ParetoPoint, s: _Setting, disturbance: InputStep | None, online: OnlineInputs,
                  fill: Any) -> None:
    """The offline optimum of the point's target (the epsilon form) or weight, from the default starts and the
    study's online designs (of the same target)."""
    base = default_starts(s.model, s.n_steps, s.limits, s.dt, point.reversals, benchmark=s.bench)
    d = 0.0 if disturbance is None else disturbance.values(s.n_steps, s.dt)

    def starts_for(target: float | None) -> dict[str, np.ndarray]:  # an online design's command: applied - d
        return {**base, **{name: u - np.reshape(d, (-1, *([1] * (u.ndim - 1)))) for name, (t, u) in online.items()
                           if target is None or t == target}}

    problem = OfflineProblem.build(s.model, point.param, reference=s.reference, limits=s.limits, dt=s.dt,
                                   disturbance=disturbance)
    qp = MajoriserQp(problem, epsilon=bool(point.targets))
    common = {"tol": point.tol, "max_iter": point.max_iter, "qp": qp, "r_homotopy": point.r_homotopy}
    smallest = qp.smallest_rmse() if point.targets else 0.0
    for i, target in enumerate(point.targets or (None,)):
        if target is not None and target <= smallest:
            fill(i, float("nan"), float("nan"), note=f"unreachable: no admissible input tracks below {smallest:.4g}")
            continue
        weights = {"q_R": point.q_R, "q_I": point.q_I} if target is None else {"q_I": 1.0, "max_rmse": target}
        design = offline_optimum(s.model, point.param, r=point.r, starts=starts_for(target), **weights, **common)
        note = "" if design.converged else f"iteration cap {point.max_iter} reached"
        fill(i, design.fisher, design.tracking_rmse_scaled, start=design.start, iterations=design.iterations,
             note=note, **{("max_slack_kpa" if s.cathode else "max_slack"): 0.0, "solver_failures": 0})


def point_task(task: tuple[ParetoPoint, OnlineInputs | None]
               ) -> tuple[ParetoPoint, list[Row], dict[int, np.ndarray]]:
    """:func:`run_point` as an executor's task ``(point, starts)``: the point with its rows and inputs, so that
    results in any order find their point."""
    point, starts = task
    return point, *run_point(point, starts)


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
    """Compute the points not in ``cache/`` on the shared pool (the online points first: their applied inputs
    start the offline points), then write fronts, envelopes, summary and figure."""
    folder = prepare_study_folder(options.out_root, config.study)
    cache = EntryCache(folder / "cache", root=folder)
    points = study_points(config)
    done: dict[str, tuple[list[Row], dict[int, np.ndarray]]] = {}
    if not options.force:
        for point in points:
            found = load_cached(cache, point)
            if found is not None:
                done[point.key()] = found
    n_cached = len(done)
    todo = [p for p in points if p.key() not in done]
    if todo:
        prepared(config)  # here first: a mistake in the model or its benchmark is one line before any worker starts
    for wave in ([p for p in todo if p.method != "offline"], [p for p in todo if p.method == "offline"]):
        tasks = [(p, _online_inputs(p, points, done) if p.method == "offline" else None) for p in wave]
        for point, rows, inputs in run_points(point_task, tasks, options, config.study):
            done[point.key()] = rows, inputs  # cached as soon as it is done
            cache.store(point.key(), {"rows": rows, "inputs": sorted(inputs)},
                        {f"u{i}": u for i, u in inputs.items()})
    table = pd.DataFrame([row for p in points for row in done[p.key()][0]], columns=list(front_columns(
        config.cathode)))
    table.insert(0, "run_id", [label for p in points for label in p.labels()])
    table["over_ceiling"] = table["fisher"] / _ceilings(table)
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


def _online_inputs(point: ParetoPoint, points: list[ParetoPoint],
                   done: dict[str, tuple[list[Row], dict[int, np.ndarray]]]) -> OnlineInputs:
    """The applied inputs of the online rows an offline point starts from, by row id, with their targets."""
    starts: OnlineInputs = {}
    for other in points:
        if other.key() in point.start_from:
            labels, targets = other.labels(), other.targets or (float("nan"),)
            starts |= {labels[i]: (targets[i], u) for i, u in done[other.key()][1].items()}
    return starts


def _ceilings(table: pd.DataFrame) -> pd.Series:
    """Each row's ceiling: the Fisher information of the ``ceiling`` row of its parameter and disturbance (NaN
    where the study has none)."""
    ceiling = table[table["method"] == "ceiling"].set_index(["param", "disturbance"])["fisher"]
    index = pd.MultiIndex.from_frame(table[["param", "disturbance"]])
    return pd.Series(ceiling.reindex(index).to_numpy(), index=table.index)


#: The columns of a point that ran that must be finite numbers (as the cathode's names them).
FINITE_WHEN_RUN = ("fisher_gain_pct", "fisher", "fisher_benchmark")


def load_cached(cache: EntryCache, point: ParetoPoint) -> tuple[list[Row], dict[int, np.ndarray]] | None:
    """A point's cached rows and inputs, or None if there are none or they were discarded
    (:meth:`EntryCache.load`, and not one row per target, or one, of exactly the front's columns with this point's
    parameter, method and target, text and numbers where they go, finite numbers where a row ran, an input of the
    experiment's length for every row listed): one warning line, and the point is computed again."""
    columns = front_columns(point.cathode)
    text = ("param", "method", "disturbance", "start", "note", "error")
    target_key = "max_rmse_kpa" if point.cathode else "max_rmse"
    finite = [key if point.cathode else key.removesuffix("_kpa") for key in FINITE_WHEN_RUN]
    targets = point.targets or (float("nan"),)

    def shapes(data: Any) -> dict[str, tuple[int, ...]]:
        if not isinstance(data, dict) or not isinstance(data.get("inputs"), list) or not all(
                isinstance(i, int) and not isinstance(i, bool) and 0 <= i < len(targets) for i in data["inputs"]):
            raise CacheEntryError("is not a record of rows and the indices of their inputs")
        shape = _built(point.setting, point.model_source).bench.shape
        return {f"u{i}": shape for i in data["inputs"]}

    def check(data: Any, arrays: dict[str, np.ndarray]) -> None:
        rows = data.get("rows")
        if not isinstance(rows, list) or len(rows) != len(targets):
            raise CacheEntryError(f"does not hold {len(targets)} row(s)")
        for row, target in zip(rows, targets, strict=True):
            if not isinstance(row, dict) or set(row) != set(columns):
                raise CacheEntryError(f"is not a row with exactly the columns {', '.join(columns)}")
            if not all(isinstance(row[key], str) for key in text) or not all(
                    isinstance(row[key], int | float) and not isinstance(row[key], bool)
                    for key in columns if key not in text):
                raise CacheEntryError("has a value of the wrong type")
            same = row["param"] == point.param and row["method"] == point.method and (
                row[target_key] == target if point.targets else row["q_I"] == point.q_I or point.method == "ceiling")
            if not same:
                raise CacheEntryError("belongs to another point (param, method, q_I or target differ)")
            if not row["error"] and not row["note"].startswith("unreachable") and not all(
                    np.isfinite(row[key]) for key in finite):
                raise CacheEntryError(f"has a value of {', '.join(finite)} that is not a finite number")

    found = cache.load(point.key(), shapes, max_bytes=2**16 * len(targets), check=check)
    if found is None:
        return None
    data, arrays = found
    return data["rows"], {i: arrays[f"u{i}"] for i in data["inputs"]}


def summary_markdown(config: ParetoConfig, table: pd.DataFrame) -> str:
    """``summary.md``: every point, grouped by parameter and disturbance, and the methods left out with why."""
    if config.cathode:
        units = "RMSE in kPa."
    else:
        units = (f"RMSE over every output and largest output-limit slack (max_slack) in {rmse_unit(config)} "
                 "(y / output_scale, the QP's output unit; q_R is per its square).")
    lines = [f"# {config.study}", "", config.description.strip(), "",
             f"Gain: Fisher information against the benchmark under the same disturbance; {units}", ""]
    for method, reason in left_out(config).items():
        lines += [f"Left out: {method}: {reason}.", ""]
    target = "max_rmse_kpa" if config.cathode else "max_rmse"
    shown = ["method", "q_I", "r", "horizon", target, _rmse_column(table), "fisher_gain_pct", "over_ceiling",
             "start", "note", "error"]
    for (param, dist), group in table.groupby(["param", "disturbance"], sort=False):
        lines += [f"## {param}, disturbance {dist}", "", *markdown_table(group[shown].fillna({"start": "", "note": "",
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
        for gain in ok[ok["method"] == "ceiling"]["fisher_gain_pct"]:
            ax.axhline(gain, color="0.4", linestyle="--", linewidth=1, label="ceiling")
        ax.set(title=f"{param}, {dist}", xlabel=f"tracking RMSE ({unit})", ylabel="FI gain vs benchmark (%)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
