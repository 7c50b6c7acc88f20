"""The validation study: do designed experiments really identify better, against classic signals and the ceiling?

For every experiment (the polarization-curve benchmark, DOE MPC designs, classic excitations of
:mod:`doe_mpc_cvx.maths.excitation`) of the benchmark's length and within the same limits, the study reports

* the Fisher information of each parameter (eq. 5) with the pressure-noise ``sigma``, ``log det FIM``, the gain
  over the benchmark on the same plant and *achieved / ceiling* (:mod:`doe_mpc_cvx.analysis.ceiling`: no
  admissible experiment exceeds 1);
* the identification check of :mod:`doe_mpc_cvx.analysis.identify`: ``M`` noisy repetitions identified by
  output-error least squares, empirical spread and bias next to the Cramer-Rao bound, and each design's spread
  relative to the benchmark's next to the factor its information predicts;
* tracking (RMSE against the benchmark's pressure response on the same plant, kPa) and the limits;
* plant-model mismatch: a DOE design built on the nominal guess run on a plant whose parameters differ, next to
  the oracle design (built on the true plant) and an adaptive one that re-estimates the parameters every
  ``update_every_s`` and re-targets its controller (:func:`run_adaptive`).

A study of another model kind (:class:`~doe_mpc_cvx.studies.validation_config.ModelValidationConfig`) reports the
same in the model's units and names (``fisher_tau``, ``tracking_rmse_T``), against the study's random steps or
PRBS, with the fits' mean standard error beside the spread (``std_error_<p>_rel_pct``). The ceiling needs one
input, one output and a linear model; otherwise its columns are left out and ``summary.md`` says why. A registered
model's functions need not pickle: its tasks reach the workers with every plant replaced by its place in the study,
which a worker rebuilds from the configuration once (:class:`_ByRecipe`).

The closed loops, ceilings and Monte Carlo chunks run on one pool (``monte_carlo.workers``); no result depends on
the worker count. Experiments are undisturbed (an unrate-limited input step is not admissible), so the ceiling
applies. The DOE closed loop runs on noise-free measurements; the Monte Carlo adds noise to the fixed experiment.

Entry points: :func:`validation_from_dict` and :func:`run_validation`, registered as the ``validation`` study kind.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import pickle
import shutil
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, Future
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import pandas as pd

from ..analysis.ceiling import InformationCeiling, information_ceiling, no_ceiling
from ..analysis.identify import (
    MonteCarloResult,
    fit_output_error,
    monte_carlo_experiments,
    plot_estimates,
    realisation_rng,
)
from ..control.closed_loop import ClosedLoopResult, output_response, run_closed_loop
from ..errors import CacheEntryError, ConfigError, DoeMpcError
from ..files import prepare_study_folder, write_if_changed
from ..keys import array_digest, data_digest, digest, model_fingerprint, plain
from ..maths.excitation import aprbs, chirp, limit_violation, multisine, prbs
from ..maths.sensitivity import DEFAULT_DT, output_sensitivities
from ..maths.signals import polarization_curve
from ..models import CathodeModel, Limits, LinearGreyBoxModel
from ..models.registry import model_source_digest
from ..plots import new_figure
from .cache import FIT_VERSION, EntryCache, MonteCarloCache
from .executors import open_executor, progress_bar
from .model_section import benchmark_input, build_model, limits_for, series, study_dt, time_unit
from .mpc import build_controller
from .outputs import FigureJob, markdown_table, stale_figures, up_to_date, write_keyed
from .runner import RunOptions, StudyReport, refusals
from .validation_config import (
    AprbsDesign,
    BenchmarkDesign,
    ChirpDesign,
    Design,
    DoeDesign,
    ModelValidationConfig,
    MultisineDesign,
    PolarizationDesign,
    PrbsDesign,
    ValidationConfig,
    _Levels,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from ..control.controller import DoeMpc

PARAMS = ("c", "V")
#: A validation study's configuration: the cathode's or another model kind's.
Config = ValidationConfig | ModelValidationConfig
#: An adaptive design's estimate: the sample ``k`` and the parameter values it switched to.
Estimate = tuple[float, ...]


# --- schema ----------------------------------------------------------------------------------------------------
def check_validation(cfg: Config) -> list[str]:
    """Build the benchmark, every fixed design's signal and every DOE design's controller (also the oracle's, on each
    mismatch case's plant) without running: one message per distinct refusal."""
    try:
        study = _Study(cfg, Path(cfg.study))
    except DoeMpcError as exc:
        return [str(exc)]

    def build(item: tuple[Design, LinearGreyBoxModel | None]) -> object:
        design, plant = item
        if plant is None:
            return study.controller(study.model, design) if isinstance(design, DoeDesign) else study.design_u(design)
        try:
            return study.controller(plant, design)  # type: ignore[arg-type]
        except DoeMpcError as exc:
            raise DoeMpcError(f"on the plant {_case(plant, study.model)}: {exc}") from None

    doe = {d.name: d for d in cfg.designs if isinstance(d, DoeDesign)}
    oracles = [(doe[case.design], plant) for case, plant in zip(cfg.mismatch.cases, study.plants[1:], strict=True)]
    return refusals([(d, None) for d in cfg.designs] + oracles, build, lambda item: item[0].name, "design")


# --- adaptive design -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AdaptiveResult:
    """An adaptive closed loop and the parameter estimates ``(k, *theta)`` it switched to."""

    result: ClosedLoopResult
    history: tuple[Estimate, ...]


def run_adaptive(
    model: LinearGreyBoxModel,
    plant: LinearGreyBoxModel,
    make_controller: Callable[[LinearGreyBoxModel], DoeMpc],
    reference: np.ndarray,
    n_steps: int,
    sigma: float | np.ndarray,
    update_every_s: float,
    seed: int,
    params: tuple[str, ...] = PARAMS,
    dt: float | None = None,
) -> AdaptiveResult:
    """DOE MPC that re-estimates ``params`` (the cathode's ``(c, V)``) from noisy outputs every ``update_every_s``
    (the model's time unit) and re-targets itself.

    The controller starts from ``model`` (the guess) and runs on ``plant`` with noise-free measurements, as in
    :func:`run_closed_loop`; the estimator sees the outputs plus ``N(0, sigma^2)`` noise drawn from ``seed`` (``dt``:
    the fits' sample time). At every update the outputs so far are fitted by output-error least squares from the
    current guess and the controller is re-targeted to the estimate (:meth:`DoeMpc.retarget`, no new compilation);
    an estimate that the model or the controller refuses is not taken up.
    """
    ctrl = make_controller(model)
    p = ctrl.n_outputs
    noise = sigma * realisation_rng(seed, 0).standard_normal(n_steps if p == 1 else (n_steps, p))
    every = max(1, round(update_every_s / ctrl.dt))
    params, guess = tuple(params), model
    history: list[Estimate] = []

    def retune(k: int, u: np.ndarray, y: np.ndarray) -> DoeMpc | None:
        nonlocal guess
        if k == 0 or k % every:
            return None
        theta0 = [guess.parameter(name) for name in params]
        fit = fit_output_error(guess, u, y + noise[:k], theta0, params, sigma, dt)
        if not fit.success:
            return None
        try:
            estimate = guess.with_parameters(**dict(zip(params, fit.theta.tolist(), strict=True)))
        except DoeMpcError:
            return None
        try:
            ctrl.retarget(estimate)
        except DoeMpcError:
            ctrl.retarget(guess)  # back to the estimate it had
            return None
        guess = estimate
        history.append((k, *fit.theta.tolist()))
        return ctrl

    result = run_closed_loop(model, ctrl, None, reference, n_steps, plant, retune=retune)
    return AdaptiveResult(result, tuple(history))


# --- the study -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ValidationExperiment:
    """One experiment of the study: its applied current on a plant, and how it was made (not the doe kind's
    :class:`~doe_mpc_cvx.studies.experiment.Experiment`, a point to run)."""

    name: str
    case: str
    plant: LinearGreyBoxModel
    u: np.ndarray
    adaptive_history: tuple[Estimate, ...] = ()
    loop_cached: bool = True  # its closed loop (if it has one) was read from the cache


@dataclass(frozen=True)
class _ClosedLoop:
    """A DOE closed loop of the study: ``design`` on ``plant``, its controller built on the nominal guess, on the
    plant itself (``oracle``) or re-estimated as it runs (``adaptive``)."""

    design: DoeDesign
    plant: LinearGreyBoxModel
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


class _ByRecipe(Executor):
    """``pool`` for a study of a registered model, whose functions need not pickle. A task is pickled with every
    plant of the study in it (wherever it is: in the arguments, the object of a bound method, the study itself)
    replaced by its place in :attr:`_Study.plants` (:class:`_PlantPickler`), and the study's configuration beside it:
    the worker rebuilds the study once (:func:`_study_in_worker`, after the worker's setups have loaded the
    ``--models`` files) and puts its own copies of the plants back (:func:`_with_plants`)."""

    def __init__(self, pool: Executor, study: _Study) -> None:
        self.pool, self.plants = pool, study.plants
        self.recipe = (study.cfg.model_dump_json(), str(study.folder), study.source)

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        task = io.BytesIO()
        _PlantPickler(task, self.plants).dump((fn, args, kwargs))
        return self.pool.submit(_with_plants, self.recipe, task.getvalue())  # Executor.map queues by submit


class _PlantPickler(pickle.Pickler):
    """Pickles each of ``plants`` as its index in the list."""

    def __init__(self, file: io.BytesIO, plants: list[LinearGreyBoxModel]) -> None:
        super().__init__(file)
        self.plants = plants

    def persistent_id(self, obj: Any) -> int | None:
        return next((i for i, plant in enumerate(self.plants) if obj is plant), None)


@functools.lru_cache(maxsize=2)
def _study_in_worker(config_json: str, folder: str, source: str | None) -> _Study:
    """A registered model's study rebuilt from its configuration, once per worker process; ``source`` is the
    digest of the model's code, so an edited models file builds it again."""
    return _Study(ModelValidationConfig.model_validate_json(config_json), Path(folder))


def _with_plants(recipe: tuple[str, str, str | None], task: bytes) -> Any:
    """Run a task of :class:`_ByRecipe` in a worker, with the plants of the study rebuilt from ``recipe``."""
    unpickler = pickle.Unpickler(io.BytesIO(task))
    unpickler.persistent_load = _study_in_worker(*recipe).plants.__getitem__  # type: ignore[method-assign]
    fn, args, kwargs = unpickler.load()
    return fn(*args, **kwargs)


class _Study:
    """Builds, runs and scores the experiments of one :class:`ValidationConfig` (the cathode) or
    :class:`ModelValidationConfig` (another model kind)."""

    def __init__(self, cfg: Config, folder: Path) -> None:
        self.cfg = cfg
        self.folder = folder
        self.cathode = isinstance(cfg, ValidationConfig)
        if isinstance(cfg, ValidationConfig):
            self.model: LinearGreyBoxModel = CathodeModel(**cfg.model.model_dump())
            self.limits = Limits(**cfg.limits.model_dump())
            self.dt, self.params, self.sigma = DEFAULT_DT, PARAMS, cfg.sigma
            b = cfg.benchmark
            self.benchmark_u = polarization_curve(self.model, b.high, b.step, b.dwell_s, b.rate_per_s, DEFAULT_DT)
            plants = [case.plant.model_dump(exclude_none=True) for case in cfg.mismatch.cases]
            self.source = None
        else:
            self.model = build_model(cfg.model)
            self.dt, self.limits = study_dt(cfg, self.model), limits_for(cfg, self.model)
            self.params = tuple(cfg.params or self.model.param_names)
            self.sigma = float(np.ravel(cfg.sigma)[0]) if np.size(cfg.sigma) == 1 else np.asarray(cfg.sigma)
            self.benchmark_u = series(benchmark_input(cfg, self.model, self.limits, self.dt))
            plants = [case.plant for case in cfg.mismatch.cases]
            self.source = model_source_digest(cfg.model.kind)
        #: the nominal model, then the plant of each mismatch case (a task names a plant by its place here)
        self.plants = [self.model, *(self.model.with_parameters(**values) for values in plants)]
        self.n = self.benchmark_u.shape[0]
        op = self.model.operating_point()
        self.n_inputs, self.n_outputs = op.u0.size, op.y0.size
        self.u0 = float(op.u0[0]) if self.n_inputs == 1 else op.u0
        u_min, u_max, rate = self.limits.inputs(self.n_inputs)
        #: each input's amplitude and rate limits (the excitation signals and the ceiling take one input's)
        self.input_limits = [Limits(float(a), float(b), float(r)) for a, b, r in zip(u_min, u_max, rate, strict=True)]
        self.bench = next(d for d in cfg.designs if isinstance(d, PolarizationDesign | BenchmarkDesign))
        self.ceiling_skipped = None if self.cathode else no_ceiling(self.model, self.n_inputs, self.n_outputs)
        for i, design in enumerate(cfg.designs):
            low, high = self.levels(design) if isinstance(design, _Levels) else (u_min[0], u_max[0])
            if not float(u_min[0]) <= low < high <= float(u_max[0]):
                raise ConfigError(f"designs[{i}] ({design.name}): the levels low {low:g}, high {high:g} must satisfy "
                                  f"{u_min[0]:g} <= low < high <= {u_max[0]:g} (the input limits)")

    @cached_property
    def reference(self) -> np.ndarray:
        """The benchmark's output response on the nominal model, the DOE loops' reference (simulated when a loop
        is computed: a rerun from the cache needs none)."""
        return output_response(self.model, self.benchmark_u, self.dt)

    @property
    def shown_param(self) -> str:
        """The parameter whose sensitivity ``excitations.png`` shows: the cathode's V, another model's first DOE
        design's parameter (or its first parameter)."""
        if self.cathode:
            return "V"
        return next((d.param for d in self.cfg.designs if isinstance(d, DoeDesign)), self.params[0])

    def key(self) -> str:
        """The digest of the configuration (the summary's and figures' key) and of a registered model's code."""
        data = self.cfg.model_dump(mode="json")
        return digest(data if self.source is None else data | {"model_source": self.source})

    # experiments
    def controller(self, model: LinearGreyBoxModel, design: DoeDesign) -> DoeMpc:
        return build_controller(model, self.cfg.controller, self.limits, param=design.param, q_I=design.q_I,
                                dt=self.dt)

    def levels(self, design: _Levels) -> tuple[float, float]:
        """An excitation's levels ``low, high`` (a registered model's default: the input limits)."""
        lim = self.input_limits[0]
        return (lim.u_min if design.low is None else design.low), (lim.u_max if design.high is None else design.high)

    def design_u(self, design: Design) -> np.ndarray:
        """The applied input of a fixed (open-loop) design: the benchmark or an excitation."""
        n, u0, lim, dt = self.n, self.u0, self.input_limits[0], self.dt
        if isinstance(design, PolarizationDesign | BenchmarkDesign):
            return self.benchmark_u
        low, high = self.levels(design)
        if isinstance(design, PrbsDesign):
            return prbs(n, u0, lim, low, high, design.bit_s, design.seed, dt)
        if isinstance(design, AprbsDesign):
            return aprbs(n, u0, lim, low, high, design.min_hold_s, design.max_hold_s, design.seed, dt)
        if isinstance(design, MultisineDesign):
            return multisine(n, u0, lim, low, high, design.f_min_hz, design.f_max_hz, design.n_tones, dt)
        assert isinstance(design, ChirpDesign)
        return chirp(n, u0, lim, low, high, design.f0_hz, design.f1_hz, dt)

    def open_loop(self, design: Design) -> np.ndarray:
        """:meth:`design_u`, cached under ``cache/inputs/`` (a rerun reads it: generating a PRBS or a chirp imports
        scipy.signal)."""
        if isinstance(design, PolarizationDesign | BenchmarkDesign):
            return self.benchmark_u
        inputs, key = self.entries("inputs"), digest(self._design_key(design))
        found = inputs.load(key, {"u": (self.n,)}, check=lambda _, arrays: _check_loop(arrays["u"]))
        if found is not None:
            return found[1]["u"]
        u = self.design_u(design)
        inputs.store(key, {}, {"u": u})
        return u

    def entries(self, kind: str) -> EntryCache:
        """The study's cache of ``kind`` (``inputs``, ``experiments``, ``ceilings``, ``monte_carlo``, ``summary``)."""
        return EntryCache(self.folder / "cache" / kind, root=self.folder)

    def closed_loop(self, loop: _ClosedLoop) -> np.ndarray:
        """Applied input of one DOE closed loop (for ``adaptive``: with the estimate columns beside it).

        Every variant tracks the benchmark's response on the nominal guess, so that only the controller's model
        differs: the nominal model (``guess``), the plant (``oracle``) or re-estimated (``adaptive``).
        """
        if loop.mode == "adaptive":
            mc = self.cfg.monte_carlo
            res = run_adaptive(self.model, loop.plant, lambda m: self.controller(m, loop.design), self.reference,
                               self.n, self.sigma, self.cfg.mismatch.update_every_s, mc.seed + 1, self.params,
                               self.dt)
            return np.column_stack([res.result.u, _history_column(res.history, self.n, len(self.params))])
        guess = loop.plant if loop.mode == "oracle" else self.model
        ctrl = self.controller(guess, loop.design)
        return run_closed_loop(guess, ctrl, None, self.reference, self.n, loop.plant).u

    def _loop_key(self, loop: _ClosedLoop) -> str:
        mode = loop.mode
        if mode == "adaptive":
            mode = (f"adaptive_{self.cfg.mismatch.update_every_s}_{self.cfg.sigma}_{self.cfg.monte_carlo.seed}"
                    f"_fits{FIT_VERSION}")
        key = {**self._design_key(loop.design), "controller": self.cfg.controller.model_dump(mode="json"),
               "mode": mode, "plant": model_fingerprint(loop.plant)}
        return digest(key)

    def _design_key(self, design: Design) -> dict[str, Any]:
        """What an experiment's input depends on: the design, the model, the limits and the benchmark (the keys of
        the cached inputs and, with the controller, mode and plant, of the closed loops); for a registered model
        also the sample time, the length and its code's digest."""
        cfg = self.cfg
        key = {"design": design.model_dump(mode="json"), "model": cfg.model.model_dump(mode="json"),
               "limits": self._limits_key, "benchmark": cfg.benchmark.model_dump(mode="json")}
        if not self.cathode:
            key |= {"dt": self.dt, "n": self.n, "model_source": self.source}
        return key

    @property
    def _limits_key(self) -> Any:
        """The limits as cache keys hold them: the study's section, or the model's own limits' numbers."""
        return plain(self.limits) if self.cfg.limits is None else self.cfg.limits.model_dump(mode="json")

    def closed_loops(self, loops: list[_ClosedLoop], executor: Executor | None, bar: Any = None
                     ) -> tuple[list[np.ndarray], list[bool]]:
        """:meth:`closed_loop` of each, from the cache or computed (on ``executor``: adaptive ones first, they are
        the longest) and cached; with, for each, whether it came from the cache. ``bar`` (a ``tqdm`` progress bar)
        gets one tick per loop."""
        bar = bar if bar is not None else _no_bar()
        entries, keys = self.entries("experiments"), [self._loop_key(loop) for loop in loops]

        def cached(key: str, loop: _ClosedLoop) -> np.ndarray | None:
            # the applied input; an adaptive loop's with the update flags (column ``flags``) and the estimates
            flags = self.n_inputs if loop.mode == "adaptive" else None
            shape = ((self.n, self.n_inputs + 1 + len(self.params)) if flags is not None else
                     (self.n,) if self.n_inputs == 1 else (self.n, self.n_inputs))
            found = entries.load(key, {"u": shape}, check=lambda _, arrays: _check_loop(arrays["u"], flags))
            return None if found is None else found[1]["u"]

        found = [cached(key, loop) for key, loop in zip(keys, loops, strict=True)]
        todo = [i for i, u in enumerate(found) if u is None]
        todo.sort(key=lambda i: loops[i].mode != "adaptive")
        if todo:  # simulated here once, not in every worker's copy of the study
            _ = self.reference
        _grow(bar, len(loops))
        bar.update(len(loops) - len(todo))
        computed = (executor or _InProcess()).map(self.closed_loop, [loops[i] for i in todo])
        for i, u in zip(todo, computed, strict=True):
            entries.store(keys[i], {}, {"u": u})
            found[i] = u
            bar.update()
        return [u for u in found if u is not None], [i not in todo for i in range(len(loops))]

    def experiments(self, executor: Executor | None = None, bar: Any = None) -> list[ValidationExperiment]:
        """Every experiment of the study: the designs on the nominal plant, then per mismatch case the benchmark
        (once per plant) and the guess, oracle and adaptive DOE designs; closed loops run on ``executor``."""
        doe = {d.name: d for d in self.cfg.designs if isinstance(d, DoeDesign)}
        plants = self.plants[1:]
        modes = ("guess", "oracle", "adaptive") if self.cfg.mismatch.adaptive else ("guess", "oracle")
        loops = [_ClosedLoop(d, self.model, "guess") for d in doe.values()]
        loops += [_ClosedLoop(doe[case.design], plant, mode)
                  for case, plant in zip(self.cfg.mismatch.cases, plants, strict=True) for mode in modes]
        arrays, cached = self.closed_loops(loops, executor, bar)
        runs, hits = iter(arrays), iter(cached)
        out = [ValidationExperiment(d.name, "nominal", self.model, next(runs), loop_cached=next(hits))
               if isinstance(d, DoeDesign) else ValidationExperiment(d.name, "nominal", self.model, self.open_loop(d))
               for d in self.cfg.designs]
        m = self.n_inputs
        for case, plant in zip(self.cfg.mismatch.cases, plants, strict=True):
            label = _case(plant, self.model)
            name = doe[case.design].name
            if not any(e.case == label and e.name == self.bench.name for e in out):
                out.append(ValidationExperiment(self.bench.name, label, plant, self.benchmark_u))
            for mode in modes:
                u, hit = next(runs), next(hits)
                if mode == "adaptive":
                    out.append(ValidationExperiment(f"{name} adaptive", label, plant, u[:, 0] if m == 1 else u[:, :m],
                                                    _history_from_column(u[:, m:]), loop_cached=hit))
                else:
                    out.append(ValidationExperiment(f"{name} {mode}", label, plant, u, loop_cached=hit))
        return out

    # scoring
    def violation(self, u: np.ndarray) -> float:
        """The largest violation of the amplitude or rate limits by an applied input (in its units; 0 if none)."""
        columns = u.reshape(self.n, -1)
        u0 = np.atleast_1d(self.u0)
        return max(limit_violation(columns[:, j], float(u0[j]), lim, self.dt)
                   for j, lim in enumerate(self.input_limits))

    def score(self, experiments: list[ValidationExperiment], executor: Executor | None = None,
              bar: Any = None) -> tuple[dict[tuple[str, str], InformationCeiling], list[MonteCarloResult]]:
        """The ceiling of every plant and parameter (none where :attr:`ceiling_skipped` says why) and the Monte
        Carlo identification of every experiment.

        On ``executor`` the ceilings are queued first and the Monte Carlo chunks of all experiments behind them,
        so both workers stay busy until the end.
        """
        pool = executor or _InProcess()
        # each plant's and parameter's cache key and ceiling (read from the cache or queued)
        ceilings: dict[tuple[str, str], tuple[str, InformationCeiling | Future[InformationCeiling]]] = {}
        for case in dict.fromkeys(e.case for e in experiments) if self.ceiling_skipped is None else ():
            group = [e for e in experiments if e.case == case]
            starts = [e.u for e in group if self.violation(e.u) <= 1e-9]
            for p in self.params:
                key = self._ceiling_key(group[0].plant, p, starts)
                ceilings[(case, p)] = key, self._cached_ceiling(key, p) or pool.submit(
                    information_ceiling, group[0].plant, p, self.n, self.limits, self.sigma, starts,
                    self.cfg.ceiling.n_random_starts, self.cfg.ceiling.seed, dt=self.dt,
                )
        mc = self.cfg.monte_carlo
        bar = bar if bar is not None else _no_bar()
        _grow(bar, len(experiments) * -(-mc.n_realisations // mc.chunk_size))
        results = monte_carlo_experiments([(e.plant, e.u) for e in experiments], mc.n_realisations, self.sigma,
                                          mc.seed, self.params, mc.guess_spread, mc.chunk_size, 1,
                                          MonteCarloCache(self.entries("monte_carlo"), self.source), self.dt,
                                          executor=executor, on_chunk=bar.update)
        return {case_p: self._store_ceiling(*found) for case_p, found in ceilings.items()}, results

    def _ceiling_key(self, plant: LinearGreyBoxModel, param: str, starts: list[np.ndarray]) -> str:
        """Cache key of a ceiling: keyed by the plant's numbers, the parameter, the length, limits, noise, the
        starting designs and the random starts (a registered model's: also its sample time and code)."""
        key = {"plant": model_fingerprint(plant), "param": param, "n": self.n,
               "limits": self._limits_key, "sigma": self.cfg.sigma,
               "starts": [array_digest(u) for u in starts], "ceiling": self.cfg.ceiling.model_dump(mode="json")}
        if not self.cathode:
            key |= {"dt": self.dt, "model_source": self.source}
        return digest(key)

    def _cached_ceiling(self, key: str, param: str) -> InformationCeiling | None:
        """A cached ceiling, or None if there is none or it was discarded (:meth:`EntryCache.load`, and not
        finite, a ceiling below its best design: one warning line)."""
        def check(_: Any, arrays: dict[str, np.ndarray]) -> None:
            if not all(np.isfinite(a).all() for a in arrays.values()):
                raise CacheEntryError("holds non-finite values")
            ceiling, best, window, n_lps = arrays["scalars"].tolist()
            if not 0 <= best <= ceiling * (1 + 1e-9) or window < 1 or n_lps < 0:
                raise CacheEntryError("has a best design above its ceiling or a window below 1")

        shapes = {"psi_max": (self.n,), "psi_min": (self.n,), "best_u": (self.n,), "scalars": (4,)}
        found = self.entries("ceilings").load(key, shapes, check=check)
        if found is None:
            return None
        arrays = found[1]
        ceiling, best, window, n_lps = arrays["scalars"].tolist()
        return InformationCeiling(param, float(self.sigma), arrays["psi_max"], arrays["psi_min"], ceiling,
                                  arrays["best_u"], best, int(window), int(n_lps))

    def _store_ceiling(self, key: str, found: InformationCeiling | Future[InformationCeiling]
                       ) -> InformationCeiling:
        """``found`` (a computed ceiling is written to the cache first)."""
        if isinstance(found, InformationCeiling):
            return found
        ceiling = found.result()
        scalars = np.array([ceiling.ceiling, ceiling.best, ceiling.window, ceiling.n_window_lps], dtype=float)
        self.entries("ceilings").store(key, {}, {"psi_max": ceiling.psi_max, "psi_min": ceiling.psi_min,
                                                  "best_u": ceiling.best_u, "scalars": scalars})
        return ceiling

    # tables
    def row(self, exp: ValidationExperiment, mc: MonteCarloResult, ceilings: dict[tuple[str, str], InformationCeiling],
            y: np.ndarray, bench: MonteCarloResult, y_bench: np.ndarray) -> dict[str, object]:
        """One line of ``summary.csv``; ``y`` is the experiment's outputs, ``bench`` and ``y_bench`` are the
        benchmark's identification and outputs on the same plant. Outputs are shown as ``y / output_scale`` (the
        cathode's pressure in kPa), inputs in their units; the columns name them by the cathode's units (``a``,
        ``kpa``) or another model's input and output names."""
        info = self.model.info  # type: ignore[attr-defined]
        inputs, outputs = (["a"], ["kpa"]) if self.cathode else (info.input_names, info.output_names)
        scale = np.asarray(self.model.output_scale, dtype=float)  # type: ignore[attr-defined]
        u, y, y_bench = exp.u.reshape(self.n, -1), y.reshape(self.n, -1), y_bench.reshape(self.n, -1)
        row: dict[str, object] = {"design": exp.name, "plant": exp.case, "n_steps": self.n}
        for j, out in enumerate(outputs):
            row[f"tracking_rmse_{out}"] = float(np.sqrt(np.mean((y[:, j] - y_bench[:, j]) ** 2)) / scale[j])
        row["limit_violation_a" if self.cathode else "limit_violation"] = self.violation(exp.u)
        for j, name in enumerate(inputs):
            row |= {f"u_min_{name}": float(u[:, j].min()), f"u_max_{name}": float(u[:, j].max())}
        for j, out in enumerate(outputs):
            row |= {f"y_min_{out}": float(y[:, j].min() / scale[j]), f"y_max_{out}": float(y[:, j].max() / scale[j])}
        row["log_det_fim"] = float(np.linalg.slogdet(mc.fim)[1])
        vs = self.bench.signal  # polarization (the cathode's) or benchmark
        for i, p in enumerate(self.params):
            fi = float(mc.fim[i, i])
            row |= {f"fisher_{p}": fi, f"fisher_gain_{p}_pct": 100.0 * (fi / bench.fim[i, i] - 1.0)}
            if (exp.case, p) in ceilings:
                ceil = ceilings[(exp.case, p)]
                row |= {f"ceiling_{p}": ceil.ceiling, f"achieved_over_ceiling_{p}": fi / ceil.ceiling}
            row |= {f"crb_{p}_rel_pct": 100.0 * mc.crb[i] / mc.theta_true[i],
                    f"std_{p}_rel_pct": 100.0 * mc.std[i] / mc.theta_true[i]}
            if not self.cathode:  # the mean standard error the fits reported, beside the spread and the bound
                row[f"std_error_{p}_rel_pct"] = 100.0 * mc.std_error_mean[i] / mc.theta_true[i]
            row |= {
                f"bias_{p}_rel_pct": 100.0 * mc.bias[i] / mc.theta_true[i],
                f"std_over_crb_{p}": float(mc.std_over_crb[i]),
                f"std_{p}_vs_{vs}": float(mc.std[i] / bench.std[i]),
                f"crb_{p}_vs_{vs}": float(mc.crb[i] / bench.crb[i]),
                f"fi_{p}_predicted_factor": float(np.sqrt(bench.fim[i, i] / fi)),
            }
        row |= {"n_realisations": mc.n_realisations, "fits_failed": mc.n_failed}
        if exp.adaptive_history:
            k, *theta = exp.adaptive_history[-1]
            values = ", ".join(f"{p}={v:.4g}" for p, v in zip(self.params, theta, strict=True))
            row["adaptive_final_estimate"] = f"{values} at {k * self.dt:g} {time_unit(self.model)}"
        return row


def _no_bar() -> Any:
    from tqdm import tqdm  # lazy: not imported by a library user who never runs a study

    return tqdm(disable=True)


def _grow(bar: Any, ticks: int) -> None:
    """Add ``ticks`` to a progress bar's total (the study learns its task counts as it goes)."""
    bar.total = (bar.total or 0) + ticks
    bar.refresh()


def _case(plant: LinearGreyBoxModel, guess: LinearGreyBoxModel) -> str:
    diffs = [f"{p}={plant.parameter(p):.4g}" for p in guess.param_names if plant.parameter(p) != guess.parameter(p)]
    return "nominal" if not diffs else " ".join(diffs)


def _history_column(history: tuple[Estimate, ...], n: int, n_params: int) -> np.ndarray:
    """Adaptive estimates as columns beside the input: rows ``k`` of an update hold ``(1, *theta)``."""
    out = np.zeros((n, 1 + n_params))
    for k, *theta in history:
        out[int(k)] = (1.0, *theta)
    return out


def _check_loop(u: np.ndarray, flags: int | None = None) -> None:
    """A cached input or closed loop: finite, update flags 0 or 1 in column ``flags`` (adaptive); a
    :class:`CacheEntryError` otherwise."""
    if not np.isfinite(u).all():
        raise CacheEntryError("holds non-finite values")
    if flags is not None and not np.isin(u[:, flags], (0.0, 1.0)).all():
        raise CacheEntryError("has update flags other than 0 and 1")


def _history_from_column(cols: np.ndarray) -> tuple[Estimate, ...]:
    return tuple((int(k), *(float(v) for v in cols[k, 1:])) for k in np.flatnonzero(cols[:, 0] > 0))


SUMMARY_MD_COLUMNS = (
    "design", "plant", "fisher_gain_c_pct", "achieved_over_ceiling_c", "fisher_gain_V_pct", "achieved_over_ceiling_V",
    "std_c_rel_pct", "crb_c_rel_pct", "std_over_crb_c", "std_V_rel_pct", "crb_V_rel_pct", "std_over_crb_V",
    "std_V_vs_polarization", "fi_V_predicted_factor", "tracking_rmse_kpa", "limit_violation_a",
)


def summary_markdown(study: _Study, table: pd.DataFrame, ceilings: dict[tuple[str, str], InformationCeiling],
                     ) -> str:
    """``summary.md``: the main columns of ``summary.csv`` and the ceilings with their best designs (or why there
    are none)."""
    cfg = study.cfg
    if study.cathode:
        noise, columns = f"sigma = {cfg.sigma:g} Pa", list(SUMMARY_MD_COLUMNS)
        spread = "std/CRB in % of the true value"
    else:
        info, scale = study.model.info, np.asarray(study.model.output_scale, dtype=float)  # type: ignore[attr-defined]
        units = [f"{u}/{s:g}" if s != 1 else u for u, s in zip(info.output_units or [""] * scale.size, scale,
                                                                  strict=True)]
        sigma = np.broadcast_to(study.sigma, scale.shape)
        names = info.output_names if scale.size > 1 else ("",)
        noise = "sigma = " + ", ".join(f"{name} {s:g} {unit}".strip()
                                       for name, s, unit in zip(names, sigma, units, strict=True))
        spread = (f"std (the estimates' spread), std_error (the mean standard error the fits reported) and CRB in % "
                  f"of the true value; {study.n} samples of {study.dt:g} {time_unit(study.model)}; tracking RMSE "
                  f"and output ranges in {', '.join(info.output_units) or 'output-scale units'} (y / output_scale)")
        per_param = [f"{kind}_{p}{end}" for p in study.params for kind, end in (
            ("fisher_gain", "_pct"), ("achieved_over_ceiling", ""), ("std", "_rel_pct"), ("std_error", "_rel_pct"),
            ("crb", "_rel_pct"), ("std_over_crb", ""), ("std", "_vs_benchmark"), ("fi", "_predicted_factor"))]
        columns = [c for c in ["design", "plant", *per_param] if c in table]
        columns += [c for c in table if c.startswith("tracking_rmse_") or c == "limit_violation"]
    ceiling = ("; achieved/ceiling is the Fisher information over the information ceiling of the same plant and "
               "length" if study.ceiling_skipped is None else "")
    lines = [f"# {cfg.study}", "", cfg.description.strip(), "",
             f"{noise}, {cfg.monte_carlo.n_realisations} noise realisations per experiment; {spread}{ceiling}.", "",
             *markdown_table(table[columns])]
    if study.ceiling_skipped is not None:
        return "\n".join([*lines, "", f"No information ceiling: {study.ceiling_skipped}."]) + "\n"
    lines += ["", "| plant | param | ceiling | best design found | best / ceiling | window | window LPs |",
              "|---|---|---|---|---|---|---|"]
    for (case, p), c in ceilings.items():
        lines.append(f"| {case} | {p} | {c.ceiling:.5g} | {c.best:.5g} | {c.gap:.4f} | {c.window} | {c.n_window_lps} |")
    return "\n".join(lines) + "\n"


def run_validation(cfg: Config, options: RunOptions) -> StudyReport:
    """Run a validated ``kind: validation`` study and write ``options.out_root/<study>/``.

    Writes ``summary.csv`` and ``summary.md`` (one row per experiment and plant), ``experiments.csv`` (the applied
    inputs), and the figures ``identification.png``, ``estimates.png``, ``excitations.png`` and (with a ceiling)
    ``ceiling.png``. Closed loops, inputs, Monte Carlo chunks and ceilings are cached under ``cache/``, so a rerun
    resumes, and the summary under the configuration's digest, so a complete rerun scores nothing; a bad cached
    file is discarded with one :class:`~doe_mpc_cvx.errors.CacheEntryWarning`. A figure is drawn only when missing
    or of another configuration.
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
        if pool is not None and not study.cathode:  # a registered model's functions need not pickle
            pool = _ByRecipe(pool, study)
        # figures are drawn where the study's files are: on the local workers, or here under Dask
        submit = (pool if local and pool is not None else _InProcess()).submit
        experiments = study.experiments(pool, bar)
        # the figures and the summary are functions of the configuration: keyed by its digest
        study_key = study.key()
        scored_figures = SCORED_FIGURES if study.ceiling_skipped is None else SCORED_FIGURES[:-1]
        figure_keys = {name: digest({"study": study_key, "figure": name})
                       for name in ("excitations.png", *scored_figures)}
        # queued before the scoring, which it does not need (a figure of the same configuration is kept)
        figures = [submit(job.run) for job in stale_figures([FigureJob(
            folder / "excitations.png", plot_excitations, ([e for e in experiments if e.case == "nominal"],
                                                           study.limits, study.shown_param, study.dt,
                                                           time_unit(study.model)),
            key=figure_keys["excitations.png"])], options.force, folder)]
        summary = None if options.force else _cached_summary(study, study_key)
        if summary is None or not all(e.loop_cached for e in experiments) or not all(
                up_to_date(folder / name, figure_keys[name], folder) for name in scored_figures):
            summary, n_cached = _score(study, experiments, pool, bar, submit, figure_keys, figures)
            study.entries("summary").store(study_key, dataclasses.asdict(summary))
        else:  # every experiment, its identification and the ceilings are as when the summary was written
            n_cached = summary.n_rows
        write_if_changed(folder / "summary.csv", summary.csv, root=folder)
        write_if_changed(folder / "summary.md", summary.markdown, root=folder)
        inputs = study.model.info.input_names if study.n_inputs > 1 else ("",)  # type: ignore[attr-defined]
        frame = pd.DataFrame({f"t_{time_unit(study.model)}": np.arange(study.n) * study.dt}
                             | {f"{e.name} [{e.case}] {name}".rstrip(): u
                                for e in experiments for name, u in zip(inputs, e.u.reshape(study.n, -1).T,
                                                                        strict=True)})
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
    for e, r in zip(experiments, results, strict=True):
        if not np.all(np.linalg.eigvalsh(r.fim) > 0):
            raise ConfigError(f"design {e.name} (plant {e.case}): its experiment carries no information on some of "
                              f"{', '.join(study.params)} (a singular Fisher-information matrix), so there is no "
                              "Cramer-Rao bound to compare with; a DOE design with q_R 0 stays at rest: give "
                              "controller.reversal_starts or q_R > 0, or identify fewer params")
    nominal = [(e, r) for e, r in zip(experiments, results, strict=True) if e.case == "nominal"]
    names = [e.name for e, _ in nominal]
    shown = {e.name: r for e, r in nominal if e.name == study.bench.name or e.name in
             {d.name for d in cfg.designs if isinstance(d, DoeDesign)}}
    scored = [FigureJob(folder / name, plot, args, key=figure_keys[name]) for name, plot, args in (
        ("identification.png", plot_identification, (names, [r for _, r in nominal])),
        ("estimates.png", plot_estimates, (shown,)),
        ("ceiling.png", plot_ceiling, (names, [r for _, r in nominal], ceilings, "nominal")),
    ) if name in figure_keys]
    figures += [submit(job.run) for job in stale_figures(scored, False, folder)]
    outputs = [output_response(e.plant, e.u, study.dt) for e in experiments]
    bench = {e.case: (r, y) for e, r, y in zip(experiments, results, outputs, strict=True)
             if e.name == study.bench.name}
    rows = [study.row(e, r, ceilings, y, *bench[e.case])
            for e, r, y in zip(experiments, results, outputs, strict=True)]
    table = pd.DataFrame(rows)
    cached = sum(e.loop_cached and r.from_cache for e, r in zip(experiments, results, strict=True))
    return _Summary(table.to_csv(index=False), summary_markdown(study, table, ceilings), len(rows)), cached


def _check_summary(record: Any, arrays: dict[str, np.ndarray]) -> None:
    if not isinstance(record, dict) or set(record) != {"csv", "markdown", "n_rows"} or not all(
            isinstance(record[k], str) for k in ("csv", "markdown")) or not isinstance(record["n_rows"], int):
        raise CacheEntryError("is not a record of the texts csv and markdown and the number n_rows")
    if not record["csv"].startswith("design,plant,") or record["csv"].count("\n") != record["n_rows"] + 1:
        raise CacheEntryError("csv is not a validation summary of n_rows rows")


def _cached_summary(study: _Study, key: str) -> _Summary | None:
    """The cached summary of the study with configuration key ``key``, or None if there is none or it was
    discarded (:meth:`EntryCache.load`, and not exactly the texts of a validation summary and its row count: one
    warning line)."""
    found = study.entries("summary").load(key, max_bytes=2**24, check=_check_summary)
    return None if found is None else _Summary(**found[0])


# --- figures ---------------------------------------------------------------------------------------------------
def plot_identification(names: list[str], results: list[MonteCarloResult]) -> Figure:
    """Empirical standard deviation (bars) and Cramer-Rao bound (markers) of each parameter, in % of its value."""
    params = results[0].params
    fig, axes = new_figure(1, len(params), figsize=(5.5 * max(2, len(params)), 3.8), squeeze=False)
    x = np.arange(len(names))
    for i, (ax, p) in enumerate(zip(axes[0], params, strict=True)):
        std = [100 * r.std[i] / r.theta_true[i] for r in results]
        crb = [100 * r.crb[i] / r.theta_true[i] for r in results]
        ax.bar(x, std, color="tab:blue", alpha=0.7, label="empirical std (M noise realisations)")
        ax.plot(x, crb, "o", color="tab:red", label="Cramer-Rao bound")
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(f"std of {p} estimate (% of {p})")
        ax.grid(alpha=0.3, which="both")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_excitations(experiments: list[ValidationExperiment], limits: Limits, param: str = "V",
                     dt: float = DEFAULT_DT, unit: str = "s") -> Figure:
    """Input of every experiment and the relative sensitivity ``theta dy/dtheta`` of ``param`` on its first
    output, ``y / output_scale`` (the cathode's ``V dp/dV`` in kPa); time in the model's ``unit``."""
    fig, axes = new_figure(len(experiments), 1, figsize=(9, 1.6 * len(experiments)), sharex=True, squeeze=False)
    for ax, e in zip(axes[:, 0], experiments, strict=True):
        info, n = e.plant.info, e.u.shape[0]  # type: ignore[attr-defined]
        u_min, u_max, _ = limits.inputs(e.u.reshape(n, -1).shape[1])
        t = np.arange(n) * dt
        ax.step(t, e.u, where="post", lw=0.8, **({"color": "tab:blue"} if e.u.ndim == 1 else {}))
        margin = 0.03 * float(np.max(u_max) - np.min(u_min))
        ax.set_ylim(float(np.min(u_min)) - margin, float(np.max(u_max)) + margin)
        ax.set_ylabel(f"{info.input_names[0]} ({info.input_units[0] if info.input_units else ''})")
        _, psi = output_sensitivities(e.plant, e.u, [param], dt)
        scale = float(np.asarray(e.plant.output_scale)[0])  # type: ignore[attr-defined]
        twin = ax.twinx()
        twin.plot(t + dt, psi[:, 0, 0] * e.plant.parameter(param) / scale, color="tab:orange", lw=0.6)
        out = info.output_names[0]
        twin.set_ylabel(f"{param} d{out}/d{param} ({info.output_units[0] if info.output_units else ''})",
                        fontsize=7, color="tab:orange")
        ax.set_title(e.name, fontsize=8, loc="left")
    axes[-1, 0].set_xlabel(f"t ({unit})")
    fig.tight_layout()
    return fig


def plot_ceiling(names: list[str], results: list[MonteCarloResult],
                 ceilings: dict[tuple[str, str], InformationCeiling], case: str) -> Figure:
    """Fisher information of each experiment (the diagonal of its Fisher-information matrix) as a fraction of the
    ceiling, with the best design found."""
    params = results[0].params
    fig, axes = new_figure(1, len(params), figsize=(5.5 * max(2, len(params)), 3.6), squeeze=False)
    for i, (ax, p) in enumerate(zip(axes[0], params, strict=True)):
        ceil = ceilings[(case, p)]
        values = [r.fim[i, i] / ceil.ceiling for r in results] + [ceil.gap]
        ax.barh([*names, "best found offline"], values, color=["tab:blue"] * len(names) + ["tab:green"])
        ax.axvline(1.0, color="tab:red", lw=1.2, label="ceiling (no admissible design exceeds it)")
        ax.set_xlim(0, 1.05)
        ax.set_xlabel(f"Fisher information of {p} / ceiling")
        ax.tick_params(axis="y", labelsize=8)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return fig
