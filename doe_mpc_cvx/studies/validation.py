"""The validation study: do designed experiments really identify better, against classic signals and the ceiling?

For every experiment (the polarization-curve benchmark, DOE MPC designs, classic excitations of
:mod:`doe_mpc_cvx.maths.excitation`) of the benchmark's length and within the same limits, the study reports

* the Fisher information of each parameter (eq. 5) with the pressure-noise ``sigma`` and the D-criterion
  ``log det FIM``, the gain over the benchmark on the same plant, and *achieved / ceiling*: the information as a
  fraction of the information ceiling of :mod:`doe_mpc_cvx.analysis.ceiling` (no admissible experiment can exceed 1);
* the identification check of :mod:`doe_mpc_cvx.analysis.identify`: ``M`` noisy repetitions identified by output-error
  least squares, empirical standard deviation and bias next to the Cramer-Rao bound, and the ratio of each
  design's empirical spread to the benchmark's next to the factor its information predicts;
* tracking (RMSE of the plant's pressure against the benchmark's pressure response on the same plant, kPa) and
  the limits (largest amplitude or rate violation, pressure range);
* plant-model mismatch: a DOE design built on the nominal guess run on a plant whose parameters differ, next to
  the oracle design (controller built on the true plant) and an adaptive design that re-estimates ``(c, V)`` from
  the noisy data every ``update_every_s`` and re-targets its controller (:func:`run_adaptive`).

The closed loops, then the ceilings and the Monte Carlo chunks of all experiments, run on one pool of worker
processes (``monte_carlo.workers``); every result is independent of the worker count.

Experiments are undisturbed (the input disturbance of the paper study is not admissible: it is an unrate-limited
step), so every applied current lies in the admissible polytope and the ceiling applies. The DOE closed loop runs
on noise-free measurements; the Monte Carlo adds noise to the pressure of the resulting fixed experiment.

Entry points: :func:`validation_from_dict` and :func:`run_validation`, registered as the ``validation`` study kind.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import pandas as pd

from ..analysis.ceiling import InformationCeiling, information_ceiling
from ..analysis.identify import (
    MonteCarloResult,
    fit_output_error,
    monte_carlo_experiments,
    plot_estimates,
    realisation_rng,
)
from ..control.closed_loop import ClosedLoopResult, output_response, run_closed_loop
from ..errors import CacheEntryError, DoeMpcError
from ..files import atomic_write, prepare_study_folder, save_npy, save_npz
from ..keys import array_digest, data_digest, digest, model_fingerprint
from ..maths.excitation import aprbs, chirp, limit_violation, multisine, prbs
from ..maths.sensitivity import DEFAULT_DT
from ..maths.signals import polarization_curve
from ..models import CathodeModel, Limits
from ..plots import new_figure, relative_sensitivity_kpa
from ..untrusted import discard, load_array, parse_json, parse_npz, read_capped
from .executors import open_executor, progress_bar
from .mpc import build_controller
from .outputs import FigureJob, markdown_table, stale_figures, up_to_date, write_keyed
from .runner import RunOptions, StudyReport, describe_refusals
from .validation_config import (
    AprbsDesign,
    ChirpDesign,
    Design,
    DoeDesign,
    MultisineDesign,
    PolarizationDesign,
    PrbsDesign,
    ValidationConfig,
)
from .validation_config import (  # the kind's parsers, also from here
    load_validation_config as load_validation_config,
)
from .validation_config import validation_from_dict as validation_from_dict

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from ..control.controller import DoeMpc

PARAMS = ("c", "V")


# --- schema ----------------------------------------------------------------------------------------------------
def check_validation(cfg: ValidationConfig) -> list[str]:
    """Build the benchmark, every fixed design's signal and every DOE design's controller without running: one
    message per distinct refusal."""
    try:
        study = _Study(cfg, Path(cfg.study))
    except DoeMpcError as exc:
        return [str(exc)]
    refused: dict[str, list[str]] = {}
    for design in cfg.designs:
        try:
            if isinstance(design, DoeDesign):
                study.controller(study.model, design)
            else:
                study.design_u(design)
        except DoeMpcError as exc:
            refused.setdefault(str(exc), []).append(design.name)
    return describe_refusals(refused, "design")


# --- adaptive design -------------------------------------------------------------------------------------------
@dataclass
class AdaptiveRetuner:
    """``retune`` hook of :func:`~doe_mpc_cvx.control.closed_loop.run_closed_loop` for the adaptive design.

    Every ``every`` samples it fits ``(c, V)`` to the noisy pressure so far (output-error least squares from the
    current guess) and returns the controller re-targeted to the new estimate (:meth:`DoeMpc.retarget`: the steps
    of a controller built on it, without a new compilation). It is stateful: ``model`` is the current guess and
    ``history`` the estimates ``(k, c, V)``.
    """

    model: CathodeModel
    controller: DoeMpc
    noise: np.ndarray
    every: int
    sigma: float
    history: list[tuple[int, float, float]] = field(default_factory=list)

    def __call__(self, k: int, u: np.ndarray, y: np.ndarray) -> DoeMpc | None:
        if k == 0 or k % self.every:
            return None
        theta0 = [self.model.parameter(p) for p in PARAMS]
        fit = fit_output_error(self.model, u, y + self.noise[:k], theta0, PARAMS, self.sigma)
        if not fit.success:
            return None
        self.model = self.model.with_parameters(**dict(zip(PARAMS, fit.theta.tolist(), strict=True)))
        self.history.append((k, *fit.theta.tolist()))
        return self.controller.retarget(self.model)


@dataclass(frozen=True)
class AdaptiveResult:
    """An adaptive closed loop and the parameter estimates ``(k, c, V)`` it switched to."""

    result: ClosedLoopResult
    history: tuple[tuple[int, float, float], ...]


def run_adaptive(
    model: CathodeModel,
    plant: CathodeModel,
    make_controller: Callable[[CathodeModel], DoeMpc],
    reference: np.ndarray,
    n_steps: int,
    sigma: float,
    update_every_s: float,
    seed: int,
) -> AdaptiveResult:
    """DOE MPC that re-estimates ``(c, V)`` from noisy pressure every ``update_every_s`` and re-targets itself.

    The controller starts from ``model`` (the guess) and runs on ``plant``; its measurements for control are
    noise-free as in :func:`run_closed_loop`, while the estimator sees the pressure plus ``N(0, sigma^2)`` noise
    drawn from ``seed``.
    """
    ctrl = make_controller(model)
    noise = sigma * realisation_rng(seed, 0).standard_normal(n_steps)
    every = max(1, round(update_every_s / ctrl.dt))
    retuner = AdaptiveRetuner(model, ctrl, noise, every, sigma)
    result = run_closed_loop(model, ctrl, None, reference, n_steps, plant, retune=retuner)
    return AdaptiveResult(result, tuple(retuner.history))


# --- the study -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ValidationExperiment:
    """One experiment of the study: its applied current on a plant, and how it was made (not the doe kind's
    :class:`~doe_mpc_cvx.studies.experiment.Experiment`, a point to run)."""

    name: str
    case: str
    plant: CathodeModel
    u: np.ndarray
    adaptive_history: tuple[tuple[int, float, float], ...] = ()
    loop_cached: bool = True  # its closed loop (if it has one) was read from the cache


@dataclass(frozen=True)
class _ClosedLoop:
    """A DOE closed loop of the study: ``design`` on ``plant``, its controller built on the nominal guess, on the
    plant itself (``oracle``) or re-estimated as it runs (``adaptive``)."""

    design: DoeDesign
    plant: CathodeModel
    mode: Literal["guess", "oracle", "adaptive"]


class _InProcess(Executor):
    """The executor interface run in this process, call by call (``monte_carlo.workers: 1``)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        future: Future[Any] = Future()
        future.set_result(fn(*args, **kwargs))
        return future

    def map(self, fn: Callable[..., Any], *iterables: Iterable[Any], timeout: float | None = None,
            chunksize: int = 1) -> Iterator[Any]:
        return map(fn, *iterables)


class _Study:
    """Builds, runs and scores the experiments of one :class:`ValidationConfig`."""

    def __init__(self, cfg: ValidationConfig, folder: Path) -> None:
        self.cfg = cfg
        self.folder = folder
        self.cache = folder / "cache"
        self.model = CathodeModel(**cfg.model.model_dump())
        self.limits = Limits(**cfg.limits.model_dump())
        b = cfg.benchmark
        self.benchmark_u = polarization_curve(self.model, b.high, b.step, b.dwell_s, b.rate_per_s, DEFAULT_DT)
        self.n = self.benchmark_u.size
        self.u0 = self.model.u0

    @cached_property
    def reference(self) -> np.ndarray:
        """The benchmark's pressure response on the nominal model, the DOE loops' reference (simulated when a loop
        is computed: a rerun from the cache needs none)."""
        return output_response(self.model, self.benchmark_u, DEFAULT_DT)

    # experiments
    def controller(self, model: CathodeModel, design: DoeDesign) -> DoeMpc:
        return build_controller(model, self.cfg.controller, self.limits, param=design.param, q_I=design.q_I)

    def design_u(self, design: Design) -> np.ndarray:
        """The applied current of a fixed (open-loop) design."""
        n, u0, lim = self.n, self.u0, self.limits
        if isinstance(design, PolarizationDesign):
            return self.benchmark_u
        if isinstance(design, PrbsDesign):
            return prbs(n, u0, lim, design.low, design.high, design.bit_s, design.seed, DEFAULT_DT)
        if isinstance(design, AprbsDesign):
            return aprbs(n, u0, lim, design.low, design.high, design.min_hold_s, design.max_hold_s, design.seed,
                         DEFAULT_DT)
        if isinstance(design, MultisineDesign):
            return multisine(n, u0, lim, design.low, design.high, design.f_min_hz, design.f_max_hz, design.n_tones,
                             DEFAULT_DT)
        if isinstance(design, ChirpDesign):
            return chirp(n, u0, lim, design.low, design.high, design.f0_hz, design.f1_hz, DEFAULT_DT)
        raise TypeError(f"{design.signal} designs are closed loops (closed_loop)")

    def open_loop(self, design: Design) -> np.ndarray:
        """:meth:`design_u`, cached under ``cache/inputs/`` (a rerun reads it: generating a PRBS or a chirp imports
        scipy.signal)."""
        if isinstance(design, PolarizationDesign):
            return self.benchmark_u
        path = self.cache / "inputs" / f"{digest(self._design_key(design))}.npy"
        u = load_array(path, (self.n,), _loop_problem)
        if u is None:
            u = self.design_u(design)
            save_npy(path, u, root=self.folder)
        return u

    def closed_loop(self, loop: _ClosedLoop) -> np.ndarray:
        """Applied current of one DOE closed loop (for ``adaptive``: with the estimate columns beside it).

        The pressure reference is the same for every variant: the benchmark's response on the nominal guess
        (the profile the user asked for), so that only the controller's model differs. ``guess`` builds the
        controller on the nominal model, ``oracle`` on the plant itself; ``adaptive`` starts from the guess and
        re-estimates (:func:`run_adaptive`).
        """
        if loop.mode == "adaptive":
            mc = self.cfg.monte_carlo
            res = run_adaptive(self.model, loop.plant, lambda m: self.controller(m, loop.design), self.reference,
                               self.n, self.cfg.sigma, self.cfg.mismatch.update_every_s, mc.seed + 1)
            return np.column_stack([res.result.u, _history_column(res.history, self.n)])
        guess = loop.plant if loop.mode == "oracle" else self.model
        ctrl = self.controller(guess, loop.design)
        return run_closed_loop(guess, ctrl, None, self.reference, self.n, loop.plant).u

    def _loop_path(self, loop: _ClosedLoop) -> Path:
        mode = loop.mode
        if mode == "adaptive":
            mode = f"adaptive_{self.cfg.mismatch.update_every_s}_{self.cfg.sigma}_{self.cfg.monte_carlo.seed}"
        key = {**self._design_key(loop.design), "controller": self.cfg.controller.model_dump(mode="json"),
               "mode": mode, "plant": model_fingerprint(loop.plant)}
        return self.cache / "experiments" / f"{digest(key)}.npy"

    def _design_key(self, design: Design) -> dict[str, Any]:
        """What an experiment's input depends on: the design, the model, the limits and the benchmark (the keys of
        the cached inputs and, with the controller, mode and plant, of the closed loops)."""
        cfg = self.cfg
        return {"design": design.model_dump(mode="json"), "model": cfg.model.model_dump(mode="json"),
                "limits": cfg.limits.model_dump(mode="json"), "benchmark": cfg.benchmark.model_dump(mode="json")}

    def closed_loops(self, loops: list[_ClosedLoop], executor: Executor | None, bar: Any = None
                     ) -> tuple[list[np.ndarray], list[bool]]:
        """:meth:`closed_loop` of each, from the cache or computed (on ``executor``: adaptive ones first, they are
        the longest) and cached; with, for each, whether it came from the cache. ``bar`` (a ``tqdm`` progress bar)
        gets one tick per loop."""
        bar = bar if bar is not None else _no_bar()
        paths = [self._loop_path(loop) for loop in loops]
        found = [load_array(path, self._loop_shape(loop), _loop_problem) for path, loop in zip(paths, loops,
                                                                                              strict=True)]
        todo = [i for i, u in enumerate(found) if u is None]
        todo.sort(key=lambda i: loops[i].mode != "adaptive")
        if todo:  # simulated here once, not in every worker's copy of the study
            _ = self.reference
        _grow(bar, len(loops))
        bar.update(len(loops) - len(todo))
        computed = (executor or _InProcess()).map(self.closed_loop, [loops[i] for i in todo])
        for i, u in zip(todo, computed, strict=True):
            save_npy(paths[i], u, root=self.folder)
            found[i] = u
            bar.update()
        return [u for u in found if u is not None], [i not in todo for i in range(len(loops))]

    def _loop_shape(self, loop: _ClosedLoop) -> tuple[int, ...]:
        """Shape of a cached closed loop: the applied current, with the estimate columns for ``adaptive``."""
        return (self.n, 4) if loop.mode == "adaptive" else (self.n,)

    def experiments(self, executor: Executor | None = None, bar: Any = None) -> list[ValidationExperiment]:
        """Every experiment of the study: the designs on the nominal plant, then per mismatch case the benchmark
        (once per plant) and the guess, oracle and adaptive DOE designs; closed loops run on ``executor``."""
        doe = {d.name: d for d in self.cfg.designs if isinstance(d, DoeDesign)}
        plants = [self.model.with_parameters(**case.plant.model_dump(exclude_none=True))
                  for case in self.cfg.mismatch.cases]
        modes = ("guess", "oracle", "adaptive") if self.cfg.mismatch.adaptive else ("guess", "oracle")
        loops = [_ClosedLoop(d, self.model, "guess") for d in doe.values()]
        loops += [_ClosedLoop(doe[case.design], plant, mode)
                  for case, plant in zip(self.cfg.mismatch.cases, plants, strict=True) for mode in modes]
        arrays, cached = self.closed_loops(loops, executor, bar)
        runs, hits = iter(arrays), iter(cached)
        out = [ValidationExperiment(d.name, "nominal", self.model, next(runs), loop_cached=next(hits))
               if isinstance(d, DoeDesign) else ValidationExperiment(d.name, "nominal", self.model, self.open_loop(d))
               for d in self.cfg.designs]
        for case, plant in zip(self.cfg.mismatch.cases, plants, strict=True):
            label = _case(plant, self.model)
            name = doe[case.design].name
            if not any(e.case == label and e.name == "polarization" for e in out):
                out.append(ValidationExperiment("polarization", label, plant, self.benchmark_u))
            for mode in modes:
                u, hit = next(runs), next(hits)
                if mode == "adaptive":
                    out.append(ValidationExperiment(f"{name} adaptive", label, plant, u[:, 0],
                                                    _history_from_column(u[:, 1:]), loop_cached=hit))
                else:
                    out.append(ValidationExperiment(f"{name} {mode}", label, plant, u, loop_cached=hit))
        return out

    # scoring
    def score(self, experiments: list[ValidationExperiment], executor: Executor | None = None,
              bar: Any = None) -> tuple[dict[tuple[str, str], InformationCeiling], list[MonteCarloResult]]:
        """The ceiling of every plant and parameter and the Monte Carlo identification of every experiment.

        On ``executor`` the ceilings are queued first and the Monte Carlo chunks of all experiments behind them,
        so both workers stay busy until the end.
        """
        pool = executor or _InProcess()
        ceilings: dict[tuple[str, str], InformationCeiling | Future[InformationCeiling]] = {}
        paths: dict[tuple[str, str], Path] = {}
        for case in dict.fromkeys(e.case for e in experiments):
            group = [e for e in experiments if e.case == case]
            starts = [e.u for e in group if limit_violation(e.u, self.u0, self.limits, DEFAULT_DT) <= 1e-9]
            for p in PARAMS:
                paths[(case, p)] = self._ceiling_path(group[0].plant, p, starts)
                cached = self._cached_ceiling(paths[(case, p)], p)
                ceilings[(case, p)] = cached or pool.submit(
                    information_ceiling, group[0].plant, p, self.n, self.limits, self.cfg.sigma, starts,
                    self.cfg.ceiling.n_random_starts, self.cfg.ceiling.seed, dt=DEFAULT_DT,
                )
        mc = self.cfg.monte_carlo
        bar = bar if bar is not None else _no_bar()
        _grow(bar, len(experiments) * -(-mc.n_realisations // mc.chunk_size))
        results = monte_carlo_experiments([(e.plant, e.u) for e in experiments], mc.n_realisations, self.cfg.sigma,
                                          mc.seed, PARAMS, mc.guess_spread, mc.chunk_size, 1,
                                          self.cache / "monte_carlo", executor=executor, on_chunk=bar.update)
        return {key: self._store_ceiling(paths[key], found) for key, found in ceilings.items()}, results

    def _ceiling_path(self, plant: CathodeModel, param: str, starts: list[np.ndarray]) -> Path:
        """Cache file of a ceiling: keyed by the plant's numbers, the parameter, the length, limits, noise, the
        starting designs and the random starts."""
        key = {"plant": model_fingerprint(plant), "param": param, "n": self.n,
               "limits": self.cfg.limits.model_dump(mode="json"), "sigma": self.cfg.sigma,
               "starts": [array_digest(u) for u in starts], "ceiling": self.cfg.ceiling.model_dump(mode="json")}
        return self.cache / "ceilings" / f"{digest(key)}.npz"

    def _cached_ceiling(self, path: Path, param: str) -> InformationCeiling | None:
        """A cached ceiling, or None if there is none or it was discarded (malformed, of the wrong shape, not
        finite, a ceiling below its best design: one warning line)."""
        shapes = {"psi_max": (self.n,), "psi_min": (self.n,), "best_u": (self.n,), "scalars": (4,)}
        try:
            data = read_capped(path, 2**16 + 8 * (3 * self.n + 4))
            if data is None:
                return None
            arrays = parse_npz(data, shapes)
            if not all(np.isfinite(a).all() for a in arrays.values()):
                raise CacheEntryError("holds non-finite values")
            ceiling, best, window, n_lps = arrays["scalars"].tolist()
            if not 0 <= best <= ceiling * (1 + 1e-9) or window < 1 or n_lps < 0:
                raise CacheEntryError("has a best design above its ceiling or a window below 1")
        except CacheEntryError as exc:
            discard(path, str(exc))
            return None
        return InformationCeiling(param, float(self.cfg.sigma), arrays["psi_max"], arrays["psi_min"], ceiling,
                                  arrays["best_u"], best, int(window), int(n_lps))

    def _store_ceiling(self, path: Path, found: InformationCeiling | Future[InformationCeiling]
                       ) -> InformationCeiling:
        """``found`` (a computed ceiling is written to the cache first)."""
        if isinstance(found, InformationCeiling):
            return found
        ceiling = found.result()
        scalars = np.array([ceiling.ceiling, ceiling.best, ceiling.window, ceiling.n_window_lps], dtype=float)
        save_npz(path, {"psi_max": ceiling.psi_max, "psi_min": ceiling.psi_min, "best_u": ceiling.best_u,
                        "scalars": scalars}, root=self.folder)
        return ceiling

    def row(self, exp: ValidationExperiment, mc: MonteCarloResult, ceilings: dict[tuple[str, str], InformationCeiling],
            y: np.ndarray, bench: MonteCarloResult, y_bench: np.ndarray) -> dict[str, object]:
        """One line of ``summary.csv``; ``y`` is the experiment's pressure, ``bench`` and ``y_bench`` are the
        benchmark's identification and pressure on the same plant."""
        row: dict[str, object] = {
            "design": exp.name, "plant": exp.case, "n_steps": exp.u.size,
            "tracking_rmse_kpa": float(np.sqrt(np.mean((y - y_bench) ** 2)) / 1000.0),
            "limit_violation_a": limit_violation(exp.u, self.u0, self.limits, DEFAULT_DT),
            "u_min_a": float(exp.u.min()), "u_max_a": float(exp.u.max()),
            "y_min_kpa": float(y.min() / 1000), "y_max_kpa": float(y.max() / 1000),
            "log_det_fim": float(np.linalg.slogdet(mc.fim)[1]),
        }
        for i, p in enumerate(PARAMS):
            ceil = ceilings[(exp.case, p)]
            fi = float(mc.fim[i, i])
            row |= {
                f"fisher_{p}": fi,
                f"fisher_gain_{p}_pct": 100.0 * (fi / bench.fim[i, i] - 1.0),
                f"ceiling_{p}": ceil.ceiling,
                f"achieved_over_ceiling_{p}": fi / ceil.ceiling,
                f"crb_{p}_rel_pct": 100.0 * mc.crb[i] / mc.theta_true[i],
                f"std_{p}_rel_pct": 100.0 * mc.std[i] / mc.theta_true[i],
                f"bias_{p}_rel_pct": 100.0 * mc.bias[i] / mc.theta_true[i],
                f"std_over_crb_{p}": float(mc.std_over_crb[i]),
                f"std_{p}_vs_polarization": float(mc.std[i] / bench.std[i]),
                f"crb_{p}_vs_polarization": float(mc.crb[i] / bench.crb[i]),
                f"fi_{p}_predicted_factor": float(np.sqrt(bench.fim[i, i] / fi)),
            }
        row |= {"n_realisations": mc.n_realisations, "fits_failed": mc.n_failed}
        if exp.adaptive_history:
            k, c, v = exp.adaptive_history[-1]
            row["adaptive_final_estimate"] = f"c={c:.4g}, V={v:.4g} at {k * DEFAULT_DT:g} s"
        return row


def _no_bar() -> Any:
    from tqdm import tqdm  # lazy: not imported by a library user who never runs a study

    return tqdm(disable=True)


def _grow(bar: Any, ticks: int) -> None:
    """Add ``ticks`` to a progress bar's total (the study learns its task counts as it goes)."""
    bar.total = (bar.total or 0) + ticks
    bar.refresh()


def _case(plant: CathodeModel, guess: CathodeModel) -> str:
    diffs = [f"{p}={plant.parameter(p):.4g}" for p in PARAMS if plant.parameter(p) != guess.parameter(p)]
    return "nominal" if not diffs else " ".join(diffs)


def _history_column(history: tuple[tuple[int, float, float], ...], n: int) -> np.ndarray:
    """Adaptive estimates as columns beside the current: rows ``k`` of an update hold ``(1, c, V)``."""
    out = np.zeros((n, 3))
    for k, c, v in history:
        out[k] = (1.0, c, v)
    return out


def _loop_problem(u: np.ndarray) -> str | None:
    """What is wrong with a cached closed loop (None if nothing): finite, update flags 0 or 1 (adaptive)."""
    if not np.isfinite(u).all():
        return "holds non-finite values"
    if u.ndim == 2 and not np.isin(u[:, 1], (0.0, 1.0)).all():
        return "has update flags other than 0 and 1"
    return None


def _history_from_column(cols: np.ndarray) -> tuple[tuple[int, float, float], ...]:
    return tuple((int(k), float(cols[k, 1]), float(cols[k, 2])) for k in np.flatnonzero(cols[:, 0] > 0))


SUMMARY_MD_COLUMNS = (
    "design", "plant", "fisher_gain_c_pct", "achieved_over_ceiling_c", "fisher_gain_V_pct", "achieved_over_ceiling_V",
    "std_c_rel_pct", "crb_c_rel_pct", "std_over_crb_c", "std_V_rel_pct", "crb_V_rel_pct", "std_over_crb_V",
    "std_V_vs_polarization", "fi_V_predicted_factor", "tracking_rmse_kpa", "limit_violation_a",
)


def summary_markdown(cfg: ValidationConfig, table: pd.DataFrame, ceilings: dict[tuple[str, str], InformationCeiling],
                     ) -> str:
    """``summary.md``: the main columns of ``summary.csv`` and the ceilings with their best designs."""
    lines = [f"# {cfg.study}", "", cfg.description.strip(), "",
             f"sigma = {cfg.sigma:g} Pa, {cfg.monte_carlo.n_realisations} noise realisations per experiment; "
             "std/CRB in % of the true value; achieved/ceiling is the Fisher information over the information "
             "ceiling of the same plant and length.", "",
             *markdown_table(table[list(SUMMARY_MD_COLUMNS)])]
    lines += ["", "| plant | param | ceiling | best design found | best / ceiling | window | window LPs |",
              "|---|---|---|---|---|---|---|"]
    for (case, p), c in ceilings.items():
        lines.append(f"| {case} | {p} | {c.ceiling:.5g} | {c.best:.5g} | {c.gap:.4f} | {c.window} | {c.n_window_lps} |")
    return "\n".join(lines) + "\n"


def run_validation(cfg: ValidationConfig, options: RunOptions) -> StudyReport:
    """Run a validated ``kind: validation`` study and write ``options.out_root/<study>/``.

    Writes ``summary.csv`` and ``summary.md`` (one row per experiment and plant), ``experiments.csv`` (the applied
    currents), and the figures ``identification.png``, ``estimates.png``, ``excitations.png`` and
    ``ceiling.png``. Closed loops, open-loop inputs, Monte Carlo chunks and ceilings are cached under ``cache/``, so
    a rerun resumes, and the summary under the configuration's digest, so a rerun with nothing missing scores
    nothing; a cached file that is malformed, truncated, not a regular file or of the wrong shape is discarded with one
    :class:`~doe_mpc_cvx.errors.CacheEntryWarning` and computed again. A figure is drawn only when missing or of
    another configuration (:func:`~doe_mpc_cvx.studies.outputs.up_to_date`).
    """
    folder = prepare_study_folder(options.out_root, cfg.study)
    if options.force and (folder / "cache").is_dir():  # --force: recompute everything, as for the other kinds
        shutil.rmtree(folder / "cache")
    study = _Study(cfg, folder)
    workers = cfg.monte_carlo.workers
    local = options.executor == "local"
    if local and workers is not None:  # an explicit worker count gets its own pool
        options = replace(options, pool=None)
    jobs = (workers or options.jobs) if local else options.jobs  # monte_carlo.workers, else --jobs
    with open_executor(options, jobs) as pool, progress_bar(options, None, cfg.study) as bar:
        # figures are drawn where the study's files are: on the local workers, or here under Dask
        submit = (pool if local and pool is not None else _InProcess()).submit
        experiments = study.experiments(pool, bar)
        # the figures and the summary are functions of the configuration: keyed by its digest
        study_key = digest(cfg.model_dump(mode="json"))
        figure_keys = {name: digest({"study": study_key, "figure": name})
                       for name in ("excitations.png", *SCORED_FIGURES)}
        # queued before the scoring, which it does not need (a figure of the same configuration is kept)
        figures = [submit(job.run) for job in stale_figures([FigureJob(
            folder / "excitations.png", plot_excitations, ([e for e in experiments if e.case == "nominal"],
                                                           study.limits), key=figure_keys["excitations.png"])],
            options.force, folder)]
        summary = None if options.force else _cached_summary(folder, study_key)
        if summary is None or not all(e.loop_cached for e in experiments) or not all(
                up_to_date(folder / name, figure_keys[name], folder) for name in SCORED_FIGURES):
            summary, n_cached = _score(study, experiments, pool, bar, submit, figure_keys, figures)
            _store_summary(folder, study_key, summary)
        else:  # every experiment, its identification and the ceilings are as when the summary was written
            n_cached = summary.n_rows
        atomic_write(folder / "summary.csv", lambda p: p.write_text(summary.csv), root=folder)
        atomic_write(folder / "summary.md", lambda p: p.write_text(summary.markdown), root=folder)
        frame = pd.DataFrame({"t_s": np.arange(study.n) * DEFAULT_DT}
                             | {f"{e.name} [{e.case}]": e.u for e in experiments})
        path, key = folder / "experiments.csv", data_digest(frame)
        if options.force or not up_to_date(path, key, folder):
            write_keyed(path, key, folder, lambda p: frame.to_csv(p, index=False))
        for figure in figures:
            figure.result()
    return StudyReport(folder=folder, computed=summary.n_rows - n_cached, cached=n_cached, failed=0)


#: The figures drawn from the identification and the ceilings.
SCORED_FIGURES = ("identification.png", "estimates.png", "ceiling.png")


@dataclass(frozen=True)
class _Summary:
    """The text of ``summary.csv`` and ``summary.md`` and the number of rows (cached under ``cache/summary/``)."""

    csv: str
    markdown: str
    n_rows: int


def _score(study: _Study, experiments: list[ValidationExperiment], pool: Executor | None, bar: Any,
           submit: Callable[..., Future[Any]], figure_keys: dict[str, str], figures: list[Future[Any]]
           ) -> tuple[_Summary, int]:
    """Score the experiments (ceilings, Monte Carlo), queue the scored figures and make the summary; with the
    number of rows whose closed loop and every Monte Carlo chunk were read from the cache."""
    cfg, folder = study.cfg, study.folder
    ceilings, results = study.score(experiments, pool, bar)
    nominal = [(e, r) for e, r in zip(experiments, results, strict=True) if e.case == "nominal"]
    names = [e.name for e, _ in nominal]
    shown = {e.name: r for e, r in nominal if e.name == "polarization" or e.name in
             {d.name for d in cfg.designs if isinstance(d, DoeDesign)}}
    scored = [FigureJob(folder / name, plot, args, key=figure_keys[name]) for name, plot, args in (
        ("identification.png", plot_identification, (names, [r for _, r in nominal])),
        ("estimates.png", plot_estimates, (shown,)),
        ("ceiling.png", plot_ceiling, (names, [r for _, r in nominal], ceilings, "nominal")),
    )]
    figures += [submit(job.run) for job in stale_figures(scored, False, folder)]
    pressures = [output_response(e.plant, e.u, DEFAULT_DT) for e in experiments]
    bench = {e.case: (r, y) for e, r, y in zip(experiments, results, pressures, strict=True)
             if e.name == "polarization"}
    rows = [study.row(e, r, ceilings, y, *bench[e.case])
            for e, r, y in zip(experiments, results, pressures, strict=True)]
    table = pd.DataFrame(rows)
    cached = sum(e.loop_cached and r.from_cache for e, r in zip(experiments, results, strict=True))
    return _Summary(table.to_csv(index=False), summary_markdown(cfg, table, ceilings), len(rows)), cached


def _summary_path(folder: Path, key: str) -> Path:
    return folder / "cache" / "summary" / f"{key}.json"


def _store_summary(folder: Path, key: str, summary: _Summary) -> None:
    text = json.dumps(dataclasses.asdict(summary))
    atomic_write(_summary_path(folder, key), lambda p: p.write_text(text), root=folder)


def _cached_summary(folder: Path, key: str) -> _Summary | None:
    """The cached summary of the study with configuration key ``key``, or None if there is none or it was
    discarded (not exactly the texts of a validation summary and its row count: one warning line)."""
    path = _summary_path(folder, key)
    try:
        data = read_capped(path, 2**24)
        if data is None:
            return None
        record = parse_json(data)
        if not isinstance(record, dict) or set(record) != {"csv", "markdown", "n_rows"} or not all(
                isinstance(record[k], str) for k in ("csv", "markdown")) or not isinstance(record["n_rows"], int):
            raise CacheEntryError("is not a record of the texts csv and markdown and the number n_rows")
        if not record["csv"].startswith("design,plant,") or record["csv"].count("\n") != record["n_rows"] + 1:
            raise CacheEntryError("csv is not a validation summary of n_rows rows")
    except CacheEntryError as exc:
        discard(path, str(exc))
        return None
    return _Summary(**record)


# --- figures ---------------------------------------------------------------------------------------------------
def plot_identification(names: list[str], results: list[MonteCarloResult]) -> Figure:
    """Empirical standard deviation (bars) and Cramer-Rao bound (markers) of each parameter, in % of its value."""
    fig, axes = new_figure(1, len(PARAMS), figsize=(11, 3.8))
    x = np.arange(len(names))
    for i, (ax, p) in enumerate(zip(axes, PARAMS, strict=True)):
        std = [100 * r.std[i] / r.theta_true[i] for r in results]
        crb = [100 * r.crb[i] / r.theta_true[i] for r in results]
        ax.bar(x, std, color="tab:blue", alpha=0.7, label="empirical std (M noise realisations)")
        ax.plot(x, crb, "o", color="tab:red", label="Cramer-Rao bound")
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(f"std of {p} estimate (% of {p})")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_excitations(experiments: list[ValidationExperiment], limits: Limits) -> Figure:
    """Current of every experiment and its relative V sensitivity ``V dp/dV`` (kPa)."""
    fig, axes = new_figure(len(experiments), 1, figsize=(9, 1.6 * len(experiments)), sharex=True, squeeze=False)
    for ax, e in zip(axes[:, 0], experiments, strict=True):
        t = np.arange(e.u.size) * DEFAULT_DT
        ax.step(t, e.u, where="post", color="tab:blue", lw=0.8)
        ax.set_ylim(limits.u_min - 10, limits.u_max + 10)
        ax.set_ylabel("I (A)")
        twin = ax.twinx()
        twin.plot(t + DEFAULT_DT, relative_sensitivity_kpa(e.plant, e.u, "V", DEFAULT_DT), color="tab:orange",
                  lw=0.6)
        twin.set_ylabel("V dp/dV (kPa)", fontsize=7, color="tab:orange")
        ax.set_title(e.name, fontsize=8, loc="left")
    axes[-1, 0].set_xlabel("t (s)")
    fig.tight_layout()
    return fig


def plot_ceiling(names: list[str], results: list[MonteCarloResult],
                 ceilings: dict[tuple[str, str], InformationCeiling], case: str) -> Figure:
    """Fisher information of each experiment (the diagonal of its Fisher-information matrix) as a fraction of the
    ceiling, with the best design found."""
    fig, axes = new_figure(1, len(PARAMS), figsize=(11, 3.6))
    for i, (ax, p) in enumerate(zip(axes, PARAMS, strict=True)):
        ceil = ceilings[(case, p)]
        values = [r.fim[i, i] / ceil.ceiling for r in results] + [ceil.gap]
        ax.barh([*names, "best found offline"], values, color=["tab:blue"] * len(names) + ["tab:green"])
        ax.axvline(1.0, color="tab:red", lw=1.2, label="ceiling (no admissible design exceeds it)")
        ax.set_xlim(0, 1.05)
        ax.set_xlabel(f"Fisher information of {p} / ceiling")
        ax.tick_params(axis="y", labelsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return fig
