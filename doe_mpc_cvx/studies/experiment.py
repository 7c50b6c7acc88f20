"""One point of a study: its experiment built from the resolved configuration, run and compared with the benchmark.

Every experiment is compared with its benchmark of the same length under the same disturbance (applied open loop to
the benchmark's input): the cathode's polarization curve, or for a registered model its excitation (random steps
or a PRBS, :func:`~doe_mpc_cvx.studies.model_section.benchmark_input`); the Fisher information of both is computed
from the input actually applied, with the plant's exact sensitivity model (sigma = 1 output unit). The types here
are shared by the runner (:mod:`~doe_mpc_cvx.studies.runner`, which runs a point), the cache, the executors and the
outputs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import TYPE_CHECKING

import numpy as np

from ..control.closed_loop import (
    ClosedLoopResult,
    InputStep,
    applied_current,
    output_response,
)
from ..maths.sensitivity import DEFAULT_DT, fisher_information
from ..maths.signals import hold_last, polarization_curve
from ..models import CathodeModel, Limits, LinearGreyBoxModel
from ..models.registry import model_source_digest
from .bounds import MAX_Q_I
from .config import (
    BenchmarkConfig,
    DisturbanceConfig,
    LimitsConfig,
    ModelConfig,
    ModelDisturbanceConfig,
    ModelParts,
    ModelRunConfig,
    PlantConfig,
    Point,
    RmseTarget,
    model_parts,
    read_profile,
)
from .model_section import ReferenceSteps, benchmark_input, reference_output, reference_steps, series
from .mpc import controller_kwargs

if TYPE_CHECKING:
    from ..control.controller import DoeMpc
    from ..control.tuning import InformationWeight

#: The wall-clock columns of a point's row (a ``multi`` design's has the first): the only numbers that change between
#: identical runs, so every writer puts them in ``timing.csv`` (not committed) instead of ``summary.csv``.
TIMING_COLUMNS = ("solve_ms_median", "solve_ms_p95")
#: The columns of a point's row (and of its cache record); ``summary.csv`` has them but :data:`TIMING_COLUMNS`.
SUMMARY_COLUMNS = (
    "run_id", "param", "q_R", "q_I", "r", "r_min", "disturbance", "fisher", "fisher_benchmark", "fisher_gain_pct",
    "tracking_rmse_kpa", "max_slack_kpa", "n_steps", *TIMING_COLUMNS, "solver_failures",
    "hessian_min_eig", "error", "warning",
)
#: The summary columns of a registered model's study: the cathode's, the tracking RMSE and the largest slack in the
#: outputs' display units (``y / output_scale``) instead of kPa.
MODEL_SUMMARY_COLUMNS = tuple(name.removesuffix("_kpa") for name in SUMMARY_COLUMNS)


def column(name: str, cathode: bool) -> str:
    """A summary column's name (given as the cathode's) in a study of the cathode or of another model:
    ``tracking_rmse_kpa`` or ``tracking_rmse``."""
    return name if cathode else name.removesuffix("_kpa")


def summary_columns(cathode: bool) -> tuple[str, ...]:
    """The summary columns of a study of the cathode (:data:`SUMMARY_COLUMNS`) or of another model
    (:data:`MODEL_SUMMARY_COLUMNS`)."""
    return SUMMARY_COLUMNS if cathode else MODEL_SUMMARY_COLUMNS


def _read_only(values: np.ndarray) -> np.ndarray:
    values.setflags(write=False)
    return values


@lru_cache(maxsize=16)
def _benchmark_current(model_config: ModelConfig, bench: BenchmarkConfig, n_steps: int | None) -> np.ndarray:
    """The benchmark's current, padded with its last value or cut to ``n_steps``, read-only. Memoised per process
    (like :func:`_benchmark_response` and :func:`_benchmark_fisher`): the points of a study share it."""
    model = CathodeModel(**model_config.model_dump())
    benchmark_u = polarization_curve(model, bench.high, bench.step, bench.dwell_s, bench.rate_per_s, DEFAULT_DT)
    return _read_only(hold_last(benchmark_u, n_steps or benchmark_u.size))


@lru_cache(maxsize=16)
def _benchmark_response(model_config: ModelConfig, bench: BenchmarkConfig, n_steps: int | None) -> np.ndarray:
    """The model's pressure response to :func:`_benchmark_current`, read-only: a simulation of the whole
    experiment, once per process."""
    model = CathodeModel(**model_config.model_dump())
    return _read_only(output_response(model, _benchmark_current(model_config, bench, n_steps), DEFAULT_DT))


@lru_cache(maxsize=64)
def _benchmark_fisher(model_config: ModelConfig, plant_config: PlantConfig, bench: BenchmarkConfig,
                      n_steps: int | None, disturbance: DisturbanceConfig | None, limits: LimitsConfig, param: str
                      ) -> tuple[np.ndarray, float]:
    """The benchmark's current under the disturbance, open loop, and the plant's Fisher information of ``param``
    for it (memoised per process)."""
    benchmark_u = _benchmark_current(model_config, bench, n_steps)
    applied = applied_current(benchmark_u, input_step(disturbance), Limits(**limits.model_dump()), DEFAULT_DT)
    plant = CathodeModel(**model_config.model_dump()).with_parameters(**plant_config.model_dump(exclude_none=True))
    return _read_only(applied), float(fisher_information(plant, applied, param))


@lru_cache(maxsize=16)
def _model_setting(key: str, source: str | None) -> tuple[ModelParts, np.ndarray]:
    """A registered model's point's parts (:func:`~doe_mpc_cvx.studies.config.model_parts`) and its benchmark
    input (read-only, (N,) for one input), from the JSON of the point's model, plant, limits, sample time,
    benchmark and length: built once per process for the points that share them; ``source`` is the digest of the
    model's code, so an edited model file builds them again."""
    config = ModelRunConfig.model_validate_json(key)
    parts = model_parts(config)
    u = benchmark_input(config, parts.model, parts.limits, parts.dt)
    return parts, _read_only(series(u).copy())


def model_setting(config: ModelRunConfig) -> tuple[ModelParts, np.ndarray]:
    """:func:`_model_setting` of a registered model's point."""
    key = config.model_dump_json(include={"model", "plant", "limits", "dt", "benchmark", "n_steps"})
    return _model_setting(key, model_source_digest(config.model.kind))


def input_step(disturbance: DisturbanceConfig | ModelDisturbanceConfig | None) -> InputStep | None:
    """The input step of a run's ``disturbance`` section (None: undisturbed)."""
    return None if disturbance is None else InputStep(t=disturbance.t, amplitude=disturbance.amplitude)


@dataclass(frozen=True)
class Experiment:
    """One resolved experiment, ready to run: models, controller settings, benchmark and reference (simulated
    when first used: a point read from the cache needs only the benchmark's length). ``dt`` is in the model's time
    unit; ``benchmark_u`` is (N,) for one input, else (N, m)."""

    config: Point
    model: LinearGreyBoxModel
    plant: LinearGreyBoxModel
    limits: Limits
    benchmark_u: np.ndarray
    disturbance: InputStep | None
    dt: float = DEFAULT_DT

    @property
    def n_steps(self) -> int:
        """The experiment's length in samples (the benchmark's)."""
        return int(self.benchmark_u.shape[0])

    @cached_property
    def reference(self) -> np.ndarray:
        """Absolute output reference for samples ``1 .. n`` and the horizon's preview (``t = (k+1) dt``): the
        cathode's pressure (Pa: the benchmark's response, steps or a profile file), or a registered model's response
        to the benchmark, its operating point or steps
        (:func:`~doe_mpc_cvx.studies.model_section.reference_output`; (N,) for one output)."""
        c, ref = self.config, self.config.reference
        if not isinstance(c, ModelRunConfig):
            if ref.kind == "benchmark":
                return _benchmark_response(c.model, c.benchmark, c.n_steps)
            t = (np.arange(self.n_steps + c.controller.horizon) + 1) * DEFAULT_DT
            if ref.kind == "steps":
                return reference_steps(ReferenceSteps(steps=ref.steps), self.model.operating_point().y0, np.ones(1),
                                       t.size, DEFAULT_DT)[:, 0]
            times, values = read_profile(ref.path)
            return np.interp(t, times, values)
        y = reference_output(ref.kind if ref.steps is None else ReferenceSteps(steps=ref.steps), self.model,
                             self.benchmark_u, self.dt, preview=self.config.controller.horizon)
        return _read_only(y[:, 0].copy() if y.shape[1] == 1 else y)

    @classmethod
    def from_config(cls, config: Point) -> Experiment:
        """Build the models, limits, benchmark (padded or cut to ``n_steps``), reference and disturbance."""
        if isinstance(config, ModelRunConfig):
            parts, benchmark_u = model_setting(config)
            return cls(config, parts.model, parts.plant, parts.limits, benchmark_u, input_step(config.disturbance),
                       parts.dt)
        model = CathodeModel(**config.model.model_dump())
        plant = model.with_parameters(**config.plant.model_dump(exclude_none=True))
        limits = Limits(**config.limits.model_dump())
        benchmark_u = _benchmark_current(config.model, config.benchmark, config.n_steps)
        return cls(config, model, plant, limits, benchmark_u, input_step(config.disturbance))

    def controller_settings(self) -> dict[str, object]:
        """The :class:`~doe_mpc_cvx.control.controller.DoeMpc` keywords of this experiment, all but ``q_I``."""
        kwargs = controller_kwargs(self.config.controller, self.limits)
        return kwargs if self.config.cathode else kwargs | {"dt": self.dt}

    @cached_property
    def information_search(self) -> InformationWeight | None:
        """For ``q_I: {max_rmse: e}``, the search of the weight whose run of this experiment tracks with an RMSE in
        ``[(1 - tolerance) e, e]`` (kPa for the cathode, the display units of another model), within the schema's
        bound :data:`~doe_mpc_cvx.studies.bounds.MAX_Q_I` (:meth:`search_weight`); None for a fixed ``q_I``."""
        return self.search_weight()

    def search_weight(self, max_runs: int = 25) -> InformationWeight | None:
        """:func:`~doe_mpc_cvx.control.tuning.information_weight_for_rmse` of this experiment's ``{max_rmse: e}``
        (None for a fixed ``q_I``), in at most ``max_runs`` closed-loop runs: 1 runs ``q_I = 0`` only, which refuses
        an unreachable target (what ``validate`` checks)."""
        q_i = self.config.controller.q_I
        if not isinstance(q_i, RmseTarget):
            return None
        from ..control.tuning import information_weight_for_rmse  # lazy: builds controllers (cvxpy); only when run

        return information_weight_for_rmse(
            self.model, q_i.max_rmse, reference=self.reference, n_steps=self.n_steps,
            tolerance=q_i.tolerance, plant=self.plant, controller=self.controller_settings(),
            disturbance=self.disturbance, max_runs=max_runs, q_max=MAX_Q_I)

    def controller(self, q_I: float | None = None) -> DoeMpc:
        """The compiled DOE MPC of this experiment at ``q_I`` (default ``controller.q_I``, for ``{max_rmse: e}`` the
        weight :attr:`information_search` found); raises :class:`~doe_mpc_cvx.errors.ControllerError`."""
        from ..control.controller import DoeMpc  # lazy: cvxpy, only when a point is computed (not read from a cache)

        if q_I is None:
            q_I = self.information_search.q_I if self.information_search is not None else self.config.controller.q_I
        return DoeMpc(self.model, q_I=q_I, **self.controller_settings())  # type: ignore[arg-type]

    @cached_property
    def benchmark(self) -> tuple[np.ndarray, float]:
        """The benchmark's input under this experiment's disturbance, open loop (read-only), and the plant's Fisher
        information of the controller's parameter for it (eq. 5)."""
        c = self.config
        if isinstance(c, ModelRunConfig):
            applied = applied_current(self.benchmark_u, self.disturbance, self.limits, self.dt)
            return _read_only(applied), float(fisher_information(self.plant, applied, c.controller.param, dt=self.dt))
        return _benchmark_fisher(c.model, c.plant, c.benchmark, c.n_steps, c.disturbance, c.limits,
                                 c.controller.param)


@dataclass(frozen=True)
class RunOutcome:
    """A finished point of a study: its configuration, summary row and, unless it failed, the closed loop.

    ``final`` is False for an unexpected failure (a bug or a crash of a dependency rather than a refused
    configuration): such a row is reported but not cached, so the next run tries the point again.
    """

    config: Point
    row: dict[str, object]
    result: ClosedLoopResult | None
    benchmark_u: np.ndarray | None
    final: bool = True

    @property
    def run_id(self) -> str:
        """The point's name, from its configuration's digest (never from a cache file's content)."""
        return self.config.run_id()

    def __getstate__(self) -> dict[str, object]:
        """A registered model's plant holds the user's functions, which do not pickle: its outcome travels between
        processes (a worker's point, a figure drawn on a worker) without it, and :meth:`__setstate__` builds it
        again from the configuration (memoised per process, :func:`model_setting`; every process loads the
        ``--models`` files)."""
        state = dict(self.__dict__)
        if isinstance(self.config, ModelRunConfig) and self.result is not None:
            state["result"] = dataclasses.replace(self.result, plant=None)
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        result = state["result"]
        if isinstance(result, ClosedLoopResult) and result.plant is None:
            plant = model_setting(state["config"])[0].plant  # type: ignore[arg-type]
            state = state | {"result": dataclasses.replace(result, plant=plant)}
        self.__dict__.update(state)
