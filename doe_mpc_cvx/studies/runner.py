"""Run a DOE study: build each experiment from its resolved configuration, run it, compare it with the benchmark.

:func:`run_study` takes finished points from the study's cache (:mod:`~doe_mpc_cvx.studies.cache`), computes the
others on an executor (:mod:`~doe_mpc_cvx.studies.executors`) and writes the outputs
(:mod:`~doe_mpc_cvx.studies.outputs`). The experiment, its benchmark and the types the four share are in
:mod:`~doe_mpc_cvx.studies.experiment`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from concurrent.futures import Executor
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TypeVar

import numpy as np

from ..control.closed_loop import ClosedLoopResult, common_input_unit, describe_disturbance, run_closed_loop
from ..errors import DoeMpcError
from ..files import prepare_study_folder
from ..models.cathode import CATHODE_CURRENT_UNIT
from .cache import EntryCache, PointCache
from .config import ModelRunConfig, Point, RmseTarget, StudyConfig, value_label
from .executors import run_points
from .experiment import Experiment, RunOutcome, column, input_step, model_setting, summary_columns
from .outputs import write_study

T = TypeVar("T")


def input_unit(config: Point) -> str:
    """The unit of the point's inputs as its disturbance is described (``A`` for the cathode; a registered model's
    common input unit, none where its inputs have different ones or it cannot be built)."""
    if not isinstance(config, ModelRunConfig):
        return CATHODE_CURRENT_UNIT
    try:
        return common_input_unit(model_setting(config)[0].model)
    except DoeMpcError:
        return ""


def _base_row(config: Point) -> dict[str, object]:
    c = config.controller
    row: dict[str, object] = {key: float("nan") for key in summary_columns(config.cathode)}
    return row | {
        "run_id": config.run_id(), "param": c.param, "q_R": c.q_R, "q_I": value_label(config.value_at("controller.q_I"))
        if isinstance(c.q_I, RmseTarget) else c.q_I,
        "r": value_label(config.value_at("controller.r")), "error": "", "warning": "",
        "disturbance": describe_disturbance(input_step(config.disturbance), input_unit(config)),
    }


def run_experiment(config: Point) -> RunOutcome:
    """Run one point; a refused configuration (for instance r below r_min) becomes a row with its error."""
    row = _base_row(config)
    try:
        exp = Experiment.from_config(config)
        ctrl = exp.controller()
        row |= {"q_I": ctrl.q_I, "r": ctrl.r, "r_min": ctrl.r_min,
                "hessian_min_eig": float(ctrl.hessian_eigenvalues[0])}
        result = run_closed_loop(exp.model, ctrl, exp.disturbance, exp.reference, exp.n_steps, exp.plant)
    except DoeMpcError as exc:
        row["error"] = str(exc)
        return RunOutcome(config, row, None, None)
    bench_u, fisher_bench = exp.benchmark
    solve_ms = result.solve_times_s * 1e3
    row |= {
        "warning": "; ".join(run_warnings(exp, result)),
        "fisher": result.fisher,
        "fisher_benchmark": float(fisher_bench),
        "fisher_gain_pct": float(100.0 * (result.fisher / fisher_bench - 1.0)),
        # over every sample and output: kPa for the cathode, the outputs' display units (y / output_scale) else
        column("tracking_rmse_kpa", config.cathode): result.tracking_rmse_kpa if config.cathode else float(
            np.sqrt(np.mean(result.tracking_rmse_display**2))),
        column("max_slack_kpa", config.cathode): result.max_slack_kpa,
        "n_steps": result.n_steps,
        "solve_ms_median": float(np.median(solve_ms)),
        "solve_ms_p95": float(np.percentile(solve_ms, 95)),
        "solver_failures": result.solver_failures,
    }
    return RunOutcome(config, row, result, bench_u)


def run_warnings(exp: Experiment, result: ClosedLoopResult) -> list[str]:
    """What a point that ran should say besides its numbers, one short sentence each: a ``{max_rmse: e}`` target
    that is loose (even the largest admissible ``q_I`` tracks better) or whose band no weight met, a reference
    outside the output limits, a plant output that left them (by more than 1e-6, the solver's tolerance)."""
    found, search = [], exp.information_search
    scale, units, names = result.channels.output_scale, result.channels.output_units, result.channels.output_names
    unit = f" {units[0]}" if len(set(units)) == 1 and units[0] else ""
    if search is not None and not search.within_tolerance:
        target, tolerance = f"q_I: {{max_rmse: {search.max_rmse:g}}}", exp.config.controller.q_I.tolerance  # type: ignore[union-attr]
        band = f"[{(1 - tolerance) * search.max_rmse:.4g}, {search.max_rmse:g}]{unit}"
        found.append(f"{target} is loose: the largest admissible q_I, {search.q_I:g}, tracks with RMSE "
                     f"{search.rmse:.4g}{unit}, below {band}" if search.loose else
                     f"{target}: none of the {len(search.runs)} q_I tried tracks within {band}; q_I = "
                     f"{search.q_I:g}, the largest within max_rmse, tracks with {search.rmse:.4g}{unit}")
    n = result.n_steps
    y_min, y_max = (bound / scale for bound in exp.limits.outputs(scale.size))
    for what, values, tol in (("the reference", exp.reference[:n], 0.0), ("the plant's output", result.y, 1e-6)):
        values = np.reshape(values, (n, -1)) / scale  # display units
        for side, excess, bound, extreme in (("above the output limit y_max", values - y_max, y_max, np.max),
                                             ("below the output limit y_min", y_min - values, y_min, np.min)):
            j = int(np.argmax(np.max(excess, axis=0)))  # the channel that leaves its limit the most
            if np.max(excess[:, j]) > tol:
                channel = f" {names[j]}" if len(names) > 1 else ""
                found.append(f"{what}{channel} reaches {extreme(values[:, j]):.4g}{unit}, {side} = "
                             f"{bound[j]:.4g}{unit}")
    return found


def run_point(config: Point) -> RunOutcome:
    """:func:`run_experiment` for an executor: an unexpected exception becomes a non-final row, never a crash."""
    try:
        return run_experiment(config)
    except Exception as exc:
        row = _base_row(config) | {"error": f"internal error: {type(exc).__name__}: {exc}".splitlines()[0]}
        return RunOutcome(config, row, None, None, final=False)


def check_study(study: StudyConfig) -> list[str]:
    """Build every point's controller without running it (a ``{max_rmse: e}`` point's: run it at ``q_I = 0``, which
    tells whether the target is reachable); one message per distinct reason a point is refused."""
    def build(config: Point) -> None:
        exp = Experiment.from_config(config)
        if isinstance(config.controller.q_I, RmseTarget):
            exp.search_weight(max_runs=1)
        else:
            exp.controller()

    return [f"{study.source}: {line}" for line in refusals(study.runs, build, lambda c: c.run_id(), "point")]


def refusals(items: Iterable[T], build: Callable[[T], object], name: Callable[[T], str], noun: str) -> list[str]:
    """``build(item)`` of each item; one line per distinct :class:`~doe_mpc_cvx.errors.DoeMpcError` it raised,
    naming the items it refuses: ``3 points (a, b, c): reason`` (up to three names, then ``...``)."""
    refused: dict[str, list[str]] = {}
    for item in items:
        try:
            build(item)
        except DoeMpcError as exc:
            refused.setdefault(str(exc), []).append(name(item))
    lines = []
    for reason, names in refused.items():
        named = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
        which = f"{noun} {names[0]}" if len(names) == 1 else f"{len(names)} {noun}s ({named})"
        lines.append(f"{which}: {reason}")
    return lines


@dataclass(frozen=True)
class RunOptions:
    """How to run studies: results root, executor and its parallelism, cache use, progress bar."""

    out_root: Path = Path("results")
    jobs: int = os.cpu_count() or 1
    executor: Literal["local", "dask"] = "local"
    scheduler: str | None = None
    force: bool = False
    progress: bool = True
    pool: Executor | None = None  # local workers shared by a command's studies (None: each starts its own)


@dataclass(frozen=True)
class StudyReport:
    """What a study run did: where its outputs are and how many points were computed, cached or failed.

    ``errors`` holds the error of every point that failed or was refused (one entry per point, in study order);
    the command line lists each distinct one once with its count and exits non-zero if there is any. ``warnings``
    holds the warning of every point that ran but should say more than its numbers (its row's ``warning``); the
    command line lists each distinct one once, ``warning: ...``, and they do not change the exit status.
    """

    folder: Path
    computed: int
    cached: int
    failed: int
    errors: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()

    def describe(self, name: str) -> str:
        return (f"{name}: {self.computed} points computed, {self.cached} from cache, {self.failed} with errors; "
                f"results in {self.folder}/")

    def reasons(self, texts: tuple[str, ...] | None = None) -> list[tuple[str, int]]:
        """Each distinct error (or text of ``texts``, e.g. :attr:`warnings`) with the number of points that have
        it, in order of first appearance."""
        counts: dict[str, int] = {}
        for error in self.errors if texts is None else texts:
            counts[error] = counts.get(error, 0) + 1
        return list(counts.items())


def run_study(study: StudyConfig, options: RunOptions = RunOptions()) -> StudyReport:
    """Run every point of a study not in its cache, then write its outputs under ``options.out_root / study``."""
    folder = prepare_study_folder(options.out_root, study.study)
    cache = PointCache(EntryCache(folder / "cache", root=folder))
    done: dict[str, RunOutcome] = {}
    if not options.force:
        for config in study.runs:
            cached = cache.load(config)
            if cached is not None:
                done[config.run_id()] = cached
    n_cached = len(done)
    todo = list({c.run_id(): c for c in study.runs if c.run_id() not in done}.values())
    for outcome in run_points(run_point, todo, options, study.study):
        if outcome.final:
            cache.store(outcome)
        done[outcome.run_id] = outcome
    outcomes = [done[c.run_id()] for c in study.runs]
    write_study(study, outcomes, folder, options.pool, options.force)
    errors = tuple(str(o.row["error"]) for o in outcomes if o.row["error"])
    notes = tuple(str(o.row["warning"]) for o in outcomes if o.row["warning"])
    return StudyReport(folder, len(todo), n_cached, len(errors), errors, notes)
