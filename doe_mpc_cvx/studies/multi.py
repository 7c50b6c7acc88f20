"""Several-parameter studies (``kind: multi`` YAML): D-, A-, E-optimal and trace designs against a benchmark.

A study names a model (``cathode``, ``quadtank`` or a registered kind, with its factory's values), a benchmark
experiment (the polarization curve, or random steps or a PRBS scaled to keep the outputs within their limits open
loop), a reference (the benchmark's response, the operating point or steps), the parameters whose
Fisher-information matrix is reported, and the runs (criterion, parameters optimised, ``q_I``), each of the
benchmark's length and limits. It writes ``summary.csv`` and ``summary.md`` (log det, trace and smallest eigenvalue
of the relative FIM, gains against the benchmark, tracking RMSE in the QP's output units, limits kept),
``timing.csv`` and figures (``timeseries.png``, ``logdet.png``). The FIM is computed from the input actually
applied, with the plant's exact (or nonlinear) sensitivities.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from ..control.closed_loop import run_closed_loop
from ..control.criteria import lookup
from ..errors import CacheEntryError, DoeMpcError
from ..files import prepare_study_folder, write_if_changed
from ..keys import digest
from ..maths.sensitivity import information_matrix, output_sensitivities
from ..maths.signals import MAX_SAMPLES
from ..models import Limits, LinearGreyBoxModel
from ..models.greybox import ModelInfo
from ..models.registry import model_source_digest
from ..plots import new_figure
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
    time_unit,
)
from .mpc import build_controller
from .multi_config import MultiStudyConfig
from .outputs import FigureJob, markdown_table, render_figures, up_to_date, write_summary
from .runner import RunOptions, StudyReport, refusals

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from ..control.controller import DoeMpc


def fim_stats(fim: np.ndarray) -> dict[str, float]:
    """log det, trace and smallest eigenvalue of a (relative) FIM."""
    return {"logdet": float(np.linalg.slogdet(fim)[1]), "trace": float(np.trace(fim)),
            "lambda_min": float(np.linalg.eigvalsh(fim)[0])}


@dataclass(frozen=True)
class _Setting:
    """What every design of a study shares: model, benchmark, reference, limits and the benchmark's information.

    Built from the configuration alone (:meth:`build`), so a worker process rebuilds it instead of receiving the
    model (user models hold local functions, which do not pickle).
    """

    config: MultiStudyConfig
    model: LinearGreyBoxModel
    u_bench: np.ndarray
    y_bench: np.ndarray
    reference: np.ndarray
    sigma: np.ndarray
    y_min: np.ndarray
    y_max: np.ndarray
    bench_fim: np.ndarray

    dt: float
    limits: Limits

    @classmethod
    def build(cls, config: MultiStudyConfig) -> _Setting:
        model = build_model(config.model)
        dt = study_dt(config, model)
        limits = limits_for(config, model)
        u_bench = benchmark_input(config, model, limits, dt)
        n = u_bench.shape[0]
        y_bench, psi_bench = output_sensitivities(model, series(u_bench), config.params, dt)
        y_bench = np.asarray(y_bench).reshape(n, -1)
        y0 = model.operating_point().y0
        sigma = np.asarray(model.output_scale, dtype=float)  # type: ignore[attr-defined]
        check_levels(reference_levels(config.reference, y0 / sigma), model, limits)
        reference = y_bench if config.reference == "benchmark" else reference_output(config.reference, model,
                                                                                      u_bench, dt)
        y_min, y_max = limits.outputs(reference.shape[1])
        setting = cls(config, model, u_bench, y_bench, reference, sigma, y_min, y_max, np.empty((0, 0)), dt, limits)
        return replace(setting, bench_fim=setting.fim_from(psi_bench))

    def fim_from(self, psi: np.ndarray) -> np.ndarray:
        """Relative FIM of the study's parameters from the total output sensitivities (N, P, p) of an experiment."""
        theta = np.array([self.model.parameter(p) for p in self.config.params])
        return information_matrix(np.asarray(psi).reshape(psi.shape[0], len(theta), -1), self.sigma, theta)

    def fim_of(self, u: np.ndarray) -> np.ndarray:
        """Relative FIM of the study's parameters for an applied input (N, m)."""
        _, psi = output_sensitivities(self.model, series(u), self.config.params, self.dt)
        return self.fim_from(psi)

    def within_limits(self, y: np.ndarray, tol: float) -> bool:
        return bool(np.all(y >= self.y_min - tol) and np.all(y <= self.y_max + tol))


@functools.lru_cache(maxsize=2)
def _built(config_json: str, source: str | None) -> _Setting:
    """:meth:`_Setting.build` once per process and study (a worker runs several designs); ``source`` is the digest
    of the model's code, so an edited model file builds it again."""
    return _Setting.build(MultiStudyConfig.model_validate_json(config_json))


def _setting(config: MultiStudyConfig) -> _Setting:
    return _built(config.model_dump_json(), model_source_digest(config.model.kind))


def study_key(config: MultiStudyConfig) -> str:
    """The cache key of a study: its whole configuration and, for a model kind that is not built in, the digest of
    the code that registered it (editing a ``--models`` file invalidates the study)."""
    data = config.model_dump(mode="json")
    source = model_source_digest(config.model.kind)
    return digest(data if source is None else data | {"model_source": source})


def _run_design(task: tuple[MultiStudyConfig, int]) -> tuple[int, dict[str, object], np.ndarray | None,
                                                             np.ndarray | None]:
    """One design ``(study, index)`` of the study (an executor's point, in a worker process): its index (outcomes
    come in any order), its summary row and its applied input and outputs."""
    config, index = task
    setting = _setting(config)
    run, c = config.runs[index], config.controller
    model, n = setting.model, setting.u_bench.shape[0]
    params = list(run.params or config.params)
    row: dict[str, object] = {"run": run.name, "criterion": run.criterion, "params": ",".join(params),
                              "q_I": run.q_I, "r": str(run.r or c.r), "error": ""}
    try:
        ctrl = _controller(setting, index)
        res = run_closed_loop(model, ctrl, reference=setting.reference, n_steps=n)
    except DoeMpcError as exc:
        return index, row | {"error": str(exc)}, None, None
    u, y = np.asarray(res.u).reshape(n, -1), np.asarray(res.y).reshape(n, -1)
    # the closed loop's sensitivities already are those of the applied input, when its parameters are the study's
    stats = fim_stats(setting.fim_from(res.psi) if params == list(config.params) else setting.fim_of(u))
    return index, row | stats | {
        "logdet_gain_vs_benchmark": stats["logdet"] - fim_stats(setting.bench_fim)["logdet"],
        "tracking_rmse": _fmt(res.tracking_rmse / setting.sigma),
        "outputs_within_limits": setting.within_limits(y, 1e-6),
        "solver_failures": res.solver_failures, "n_steps": res.n_steps,
        "solve_ms_median": float(np.median(res.solve_times_s) * 1e3),
    }, u, y


def _controller(setting: _Setting, index: int) -> DoeMpc:
    """The DOE MPC of design ``index`` (raises :class:`~doe_mpc_cvx.errors.ControllerError` if refused)."""
    config = setting.config
    run, c = config.runs[index], config.controller
    params = list(run.params or config.params)
    index_in_study = [config.params.index(p) for p in params] if set(params) <= set(config.params) else None
    prior: float | np.ndarray = c.prior if isinstance(c.prior, float) else 1.0
    if c.prior == "benchmark" and index_in_study is not None:
        prior = setting.bench_fim[np.ix_(index_in_study, index_in_study)]
    limits = setting.limits if config.limits is not None else None
    return build_controller(setting.model, c, limits, param=params, q_I=run.q_I, r=run.r or c.r, dt=setting.dt,
                            criterion=run.criterion, weights=run.weights, prior=prior)


def check_multi_study(config: MultiStudyConfig) -> list[str]:
    """Build the benchmark and every design's controller without running: one message per distinct refusal."""
    try:
        setting = _setting(config)
    except DoeMpcError as exc:
        return [str(exc)]
    return refusals(range(len(config.runs)), functools.partial(_controller, setting),
                    lambda i: config.runs[i].name, "design")


def _compute(config: MultiStudyConfig, options: RunOptions) -> _Computed:
    """The benchmark row and every design's row and trajectories (on ``options``' executor)."""
    setting = _setting(config)  # the same one the designs use when they run in this process
    y_bench, n = setting.y_bench, setting.u_bench.shape[0]
    rows: list[dict[str, object]] = [{
        "run": "benchmark", "criterion": "-", "params": ",".join(config.params), "q_I": 0.0, "r": "-",
        **fim_stats(setting.bench_fim),
        "logdet_gain_vs_benchmark": 0.0,
        "tracking_rmse": _fmt(np.sqrt(np.mean((y_bench - setting.reference) ** 2, axis=0)) / setting.sigma),
        "outputs_within_limits": setting.within_limits(y_bench, 1e-9),
        "solver_failures": 0, "n_steps": n, "solve_ms_median": np.nan, "error": "",
    }]
    found: dict[int, tuple[dict[str, object], np.ndarray | None, np.ndarray | None]] = {}
    # designs whose criterion weight varies (D, A, E) re-weight it at every step and cost several times the others:
    # queued first, they are not the last ones left running on one core while the others idle
    order = sorted(range(len(config.runs)), key=lambda i: not lookup(config.runs[i].criterion).varies)
    tasks = [(config, i) for i in order]
    for index, *outcome in run_points(_run_design, tasks, options, config.study):  # a core per design
        found[index] = tuple(outcome)  # type: ignore[assignment]
    outcomes = [found[i] for i in range(len(config.runs))]
    rows += [row for row, _, _ in outcomes]
    trajectories = {run.name: (u, y) for run, (_, u, y) in zip(config.runs, outcomes, strict=True) if u is not None}
    units = list(setting.model.info.output_units)  # type: ignore[attr-defined]
    return _Computed(rows, trajectories, units, time_unit(setting.model), setting.dt)


@dataclass(frozen=True)
class _Computed:
    """What a ``kind: multi`` study computes: its summary rows (the benchmark first), the applied inputs and
    outputs of every design that ran, and the output units (for ``summary.md``); cached as a whole."""

    rows: list[dict[str, object]]
    trajectories: dict[str, tuple[np.ndarray, np.ndarray]]
    output_units: list[str]
    time_unit: str
    dt: float


def _store(computed: _Computed, cache: EntryCache, key: str) -> None:
    """Cache a study's result as one entry: its rows, units and the trajectories' shapes, and the trajectories."""
    shapes = {name: [list(u.shape), list(y.shape)] for name, (u, y) in computed.trajectories.items()}
    arrays = {f"{kind}_{i}": values for i, (u, y) in enumerate(computed.trajectories.values())
              for kind, values in (("u", u), ("y", y))}
    data = {"rows": computed.rows, "trajectories": shapes, "output_units": computed.output_units,
            "time_unit": computed.time_unit, "dt": computed.dt}
    cache.store(key, data, arrays)


def _shapes(record: Any) -> dict[str, tuple[int, ...]]:
    """The arrays' shapes a record names (none if it names none that could be: :func:`_check_record` refuses it)."""
    shapes = record.get("trajectories") if isinstance(record, dict) else None
    if not isinstance(shapes, dict) or not all(
            isinstance(s, list) and len(s) == 2 and all(isinstance(d, list) and len(d) == 2 and all(
                isinstance(k, int) and not isinstance(k, bool) and 0 < k <= MAX_SAMPLES for k in d) for d in s)
            for s in shapes.values()):
        return {}
    return {f"{kind}_{i}": tuple(shape) for i, pair in enumerate(shapes.values())
            for kind, shape in zip(("u", "y"), pair, strict=True)}


#: The columns of a refused design's row, and of the benchmark's and a design's that ran.
ERROR_ROW_KEYS = {"run", "criterion", "params", "q_I", "r", "error"}
ROW_KEYS = ERROR_ROW_KEYS | {"logdet", "trace", "lambda_min", "logdet_gain_vs_benchmark", "tracking_rmse",
                             "outputs_within_limits", "solver_failures", "n_steps", "solve_ms_median"}


def _check_record(config: MultiStudyConfig, record: Any, arrays: dict[str, np.ndarray]) -> None:
    """A cached study's record: this study's runs in order with text, number and flag values, the trajectories of
    the runs without error, of the shapes named and finite (a :class:`CacheEntryError` otherwise)."""
    names = ["benchmark", *(run.name for run in config.runs)]
    if not isinstance(record, dict) or set(record) != {"rows", "trajectories", "output_units", "time_unit", "dt"}:
        raise CacheEntryError("is not a record with exactly the keys rows, trajectories, output_units, time_unit "
                              "and dt")
    rows, shapes, units = record["rows"], record["trajectories"], record["output_units"]
    if not isinstance(record["time_unit"], str) or len(record["time_unit"]) > 10:
        raise CacheEntryError("time_unit is not a short text")
    dt = record["dt"]
    if not isinstance(dt, int | float) or isinstance(dt, bool) or not 0 < dt < np.inf:
        raise CacheEntryError("dt is not a positive number")
    if not isinstance(rows, list) or [r.get("run") if isinstance(r, dict) else None for r in rows] != names:
        raise CacheEntryError(f"does not hold one row per run in order ({', '.join(names)})")
    if not all(set(r) == (ROW_KEYS if r.get("error") == "" else ERROR_ROW_KEYS) for r in rows):
        raise CacheEntryError("has a row without exactly the columns of a design that ran or was refused")
    if not all(isinstance(v, str | int | float | bool) for r in rows for v in r.values()):
        raise CacheEntryError("has a row value that is not text, a number or a flag")
    if not isinstance(units, list) or not all(isinstance(u, str) for u in units):
        raise CacheEntryError("output_units is not a list of text")
    expected = {r["run"] for r in rows[1:] if r.get("error") == ""}
    if not isinstance(shapes, dict) or set(shapes) != expected or len(_shapes(record)) != 2 * len(shapes):
        raise CacheEntryError("trajectories are not the (n, m) and (n, p) shapes of the runs without error")
    if not all(np.isfinite(a).all() for a in arrays.values()):
        raise CacheEntryError("has trajectories with non-finite values")


def _cached(config: MultiStudyConfig, cache: EntryCache, key: str) -> _Computed | None:
    """The cached result of a study, or None if there is none or it was discarded (:meth:`EntryCache.load` and
    :func:`_check_record`: one warning line, and the study is computed again)."""
    n_runs = 1 + len(config.runs)
    found = cache.load(key, _shapes, max_bytes=2**20 + 2**12 * n_runs,
                       check=lambda record, arrays: _check_record(config, record, arrays))
    if found is None:
        return None
    record, loaded = found
    trajectories = {name: (loaded[f"u_{i}"], loaded[f"y_{i}"]) for i, name in enumerate(record["trajectories"])}
    return _Computed(record["rows"], trajectories, record["output_units"], record["time_unit"], float(record["dt"]))


def run_multi_study(config: MultiStudyConfig, options: RunOptions) -> StudyReport:
    """Run every design of a ``kind: multi`` study (on ``options.jobs`` local processes) and write its outputs
    under ``options.out_root / study``.

    The study's result is cached as a whole under ``cache/``, keyed by :func:`~doe_mpc_cvx.keys.digest` of its
    whole configuration: a rerun with the same file reads it (unless ``options.force``), any change computes
    every design again. Its figures are keyed by the same digest and drawn only when missing or changed.
    """
    folder = prepare_study_folder(options.out_root, config.study)
    key, cache = study_key(config), EntryCache(folder / "cache", root=folder)
    computed = None if options.force else _cached(config, cache, key)
    from_cache = computed is not None
    if computed is None:
        computed = _compute(config, options)
        _store(computed, cache, key)
    table = pd.DataFrame(computed.rows)
    write_summary(folder, table, "run")
    markdown = _markdown(config, table, computed)
    write_if_changed(folder / "summary.md", markdown, root=folder)
    figure_keys = {name: digest({"study": key, "figure": name}) for name in FIGURES}
    if options.force or not all(up_to_date(folder / name, k, folder) for name, k in figure_keys.items()):
        setting = _setting(config)
        jobs = _figure_jobs(setting, computed.trajectories, table, folder)
        render_figures([replace(job, key=figure_keys[job.path.name]) for job in jobs], options.pool, root=folder,
                       force=options.force)
    errors = tuple(str(e) for e in table["error"] if e)
    n_runs = len(config.runs)
    return StudyReport(folder=folder, computed=0 if from_cache else n_runs, cached=n_runs if from_cache else 0,
                       failed=len(errors), errors=errors)


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.4g}" for v in np.atleast_1d(values))


def _markdown(config: MultiStudyConfig, table: pd.DataFrame, computed: _Computed) -> str:
    output_units = computed.output_units
    cols = ["run", "criterion", "params", "q_I", "r", "logdet", "logdet_gain_vs_benchmark", "trace", "lambda_min",
            "tracking_rmse", "outputs_within_limits", "solver_failures"]
    lines = [f"# {config.study}", "", config.description.strip(), "",
             f"Relative FIM of ({', '.join(config.params)}), noise one output-scale unit per output, "
             f"{int(table['n_steps'].iloc[0])} samples of {computed.dt:g} "
             f"{computed.time_unit}; tracking RMSE per output in "
             f"{', '.join(output_units) or 'output-scale units'}.",
             "", *markdown_table(table[cols])]
    errors = table[table["error"] != ""]
    lines += ["", *(f"- {r['run']}: {r['error']}" for _, r in errors.iterrows())]
    return "\n".join(lines) + "\n"


#: The figures of a ``kind: multi`` study.
FIGURES = ("timeseries.png", "logdet.png")


def _figure_jobs(setting: _Setting, trajectories: dict[str, tuple[np.ndarray, np.ndarray]], table: pd.DataFrame,
                 folder: Path) -> list[FigureJob]:
    done = table[table["error"] == ""]
    t = np.arange(setting.u_bench.shape[0]) * setting.dt
    return [FigureJob(folder / FIGURES[0], plot_trajectories,
                      (t, setting.model.info, setting.sigma, (setting.y_min, setting.y_max),  # type: ignore[attr-defined]
                       setting.reference, setting.y_bench, setting.u_bench, trajectories, time_unit(setting.model))),
            FigureJob(folder / FIGURES[1], plot_logdet, (setting.config.study, done["run"].tolist(),
                                                            done["logdet"].to_numpy(float)))]


def plot_trajectories(t: np.ndarray, info: ModelInfo, scale: np.ndarray, y_limits: tuple[np.ndarray, np.ndarray],
                      reference: np.ndarray, y_bench: np.ndarray, u_bench: np.ndarray,
                      trajectories: dict[str, tuple[np.ndarray, np.ndarray]], unit: str = "s") -> Figure:
    """Outputs (with reference, benchmark and the output limits ``y_limits``, each divided by ``scale``) and inputs
    of every design, one axis per channel, labelled with ``info``'s names and units."""
    p, m = y_bench.shape[1], u_bench.shape[1]
    fig, axes = new_figure(p + m, 1, figsize=(10, 2.2 * (p + m)), sharex=True)
    for j in range(p):
        ax = axes[j]
        ax.plot(t, reference[:, j] / scale[j], color="k", lw=0.8, ls="--", label="reference")
        ax.plot(t, y_bench[:, j] / scale[j], color="0.5", lw=1.0, label="benchmark")
        for name, (_, y) in trajectories.items():
            ax.plot(t, y[:, j] / scale[j], lw=0.7, label=name)
        for bound in (y_limits[0][j], y_limits[1][j]):
            ax.axhline(bound / scale[j], color="0.7", lw=0.6, ls=":")
        ax.set_ylabel(f"{info.output_names[j]} ({info.output_units[j] if info.output_units else ''})")
    for j in range(m):
        ax = axes[p + j]
        ax.step(t, u_bench[:, j], where="post", color="0.5", lw=1.0, label="benchmark")
        for name, (u, _) in trajectories.items():
            ax.step(t, u[:, j], where="post", lw=0.7, label=name)
        ax.set_ylabel(f"{info.input_names[j]} ({info.input_units[j] if info.input_units else ''})")
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1].set_xlabel(f"t ({unit})")
    fig.tight_layout()
    return fig


def plot_logdet(study: str, runs: list[str], logdet: np.ndarray) -> Figure:
    """The D-criterion of every design (the benchmark first, in grey)."""
    fig, ax = new_figure(figsize=(7, 3.2))
    ax.bar(runs, logdet, color=["0.5", *["tab:blue"] * (len(runs) - 1)])
    ax.set_ylabel("log det FIM (relative)")
    ax.set_ylim(float(logdet.min()) - 1.0, float(logdet.max()) + 0.5)
    ax.set_title(f"{study}: D-criterion of every design against the benchmark")
    fig.tight_layout()
    return fig
