"""One point of a study: its experiment built from the resolved configuration, run and compared with the benchmark.

Every experiment is compared with the polarization-curve benchmark of the same length under the same disturbance
(applied open loop to the benchmark's current); the Fisher information of both is computed from the current actually
applied, with the plant's exact sensitivity model. The types here are shared by the runner
(:mod:`~doe_mpc_cvx.studies.runner`, which runs a point), the cache, the executors and the outputs.
"""

from __future__ import annotations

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
from ..maths.signals import polarization_curve
from ..models import CathodeModel, Limits
from .config import (
    BenchmarkConfig,
    DisturbanceConfig,
    LimitsConfig,
    ModelConfig,
    PlantConfig,
    RmseTarget,
    RunConfig,
    read_profile,
)
from .mpc import controller_kwargs

if TYPE_CHECKING:
    from ..control.controller import DoeMpc

SUMMARY_COLUMNS = (
    "run_id", "param", "q_R", "q_I", "r", "r_min", "disturbance", "fisher", "fisher_benchmark", "fisher_gain_pct",
    "tracking_rmse_kpa", "max_slack_kpa", "n_steps", "solve_ms_median", "solve_ms_p95", "solver_failures",
    "hessian_min_eig", "error",
)


def reference_for(config: RunConfig, model: CathodeModel, benchmark_u: np.ndarray) -> np.ndarray:
    """Absolute pressure reference (Pa) for samples ``1 .. n`` and the horizon's preview (``t = (k+1) dt``)."""
    ref = config.reference
    if ref.kind == "benchmark":
        return _benchmark_response(config.model, config.benchmark, config.n_steps)
    t = (np.arange(benchmark_u.size + config.controller.horizon) + 1) * DEFAULT_DT
    if ref.kind == "steps":
        times, values = np.array(ref.steps, dtype=float).T
        index = np.searchsorted(times, t + 1e-9, side="right") - 1
        return np.where(index >= 0, values[np.maximum(index, 0)], model.operating_point().y0[0])
    times, values = read_profile(ref.path)
    return np.interp(t, times, values)


def _read_only(values: np.ndarray) -> np.ndarray:
    values.setflags(write=False)
    return values


@lru_cache(maxsize=16)
def _benchmark_current(model_config: ModelConfig, bench: BenchmarkConfig, n_steps: int | None) -> np.ndarray:
    """The benchmark's current, padded with its last value or cut to ``n_steps``, read-only. Memoised per process
    (like :func:`_benchmark_response` and :func:`_benchmark_fisher`): the points of a study share it."""
    model = CathodeModel(**model_config.model_dump())
    benchmark_u = polarization_curve(model, bench.high, bench.step, bench.dwell_s, bench.rate_per_s, DEFAULT_DT)
    n_steps = n_steps or benchmark_u.size
    benchmark_u = np.concatenate([benchmark_u, np.full(max(0, n_steps - benchmark_u.size), benchmark_u[-1])])
    return _read_only(benchmark_u[:n_steps])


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


def input_step(disturbance: DisturbanceConfig | None) -> InputStep | None:
    """The input step of a run's ``disturbance`` section (None: undisturbed)."""
    return None if disturbance is None else InputStep(t=disturbance.t, amplitude=disturbance.amplitude)


@dataclass(frozen=True)
class Experiment:
    """One resolved experiment, ready to run: models, controller settings, benchmark and reference (simulated
    when first used: a point read from the cache needs only the benchmark's length)."""

    config: RunConfig
    model: CathodeModel
    plant: CathodeModel
    limits: Limits
    benchmark_u: np.ndarray
    disturbance: InputStep | None

    @cached_property
    def reference(self) -> np.ndarray:
        """Absolute pressure reference (Pa) for samples ``1 .. n`` and the horizon's preview (:func:`reference_for`)."""
        return reference_for(self.config, self.model, self.benchmark_u)

    @classmethod
    def from_config(cls, config: RunConfig) -> Experiment:
        """Build the models, limits, benchmark (padded or cut to ``n_steps``), reference and disturbance."""
        model = CathodeModel(**config.model.model_dump())
        plant = model.with_parameters(**config.plant.model_dump(exclude_none=True))
        limits = Limits(**config.limits.model_dump())
        benchmark_u = _benchmark_current(config.model, config.benchmark, config.n_steps)
        return cls(config, model, plant, limits, benchmark_u, input_step(config.disturbance))

    def controller_settings(self) -> dict[str, object]:
        """The :class:`~doe_mpc_cvx.control.controller.DoeMpc` keywords of this experiment, all but ``q_I``."""
        return controller_kwargs(self.config.controller, self.limits)

    def information_weight(self) -> float:
        """``controller.q_I``; for ``{max_rmse: e}`` the weight whose run of this experiment tracks with an RMSE in
        ``[(1 - tolerance) e, e]`` kPa, found by short closed-loop runs
        (:func:`~doe_mpc_cvx.control.tuning.information_weight_for_rmse`)."""
        q_i = self.config.controller.q_I
        if not isinstance(q_i, RmseTarget):
            return q_i
        from ..control.tuning import information_weight_for_rmse  # lazy: builds controllers (cvxpy); only when run

        return information_weight_for_rmse(
            self.model, q_i.max_rmse, reference=self.reference, n_steps=self.benchmark_u.size,
            tolerance=q_i.tolerance, plant=self.plant, controller=self.controller_settings(),
            disturbance=self.disturbance).q_I

    def controller(self, q_I: float | None = None) -> DoeMpc:
        """The compiled DOE MPC of this experiment at ``q_I`` (default :meth:`information_weight`); raises
        :class:`~doe_mpc_cvx.errors.ControllerError`."""
        from ..control.controller import DoeMpc  # lazy: cvxpy, only when a point is computed (not read from a cache)

        q_i = self.information_weight() if q_I is None else q_I
        return DoeMpc(self.model, q_I=q_i, **self.controller_settings())  # type: ignore[arg-type]

    def benchmark_applied(self) -> np.ndarray:
        """The benchmark's current under this experiment's disturbance, open loop (read-only)."""
        return self._benchmark_fisher()[0]

    def benchmark_fisher(self) -> float:
        """The plant's Fisher information of the controller's parameter for :meth:`benchmark_applied` (eq. 5)."""
        return self._benchmark_fisher()[1]

    def _benchmark_fisher(self) -> tuple[np.ndarray, float]:
        c = self.config
        return _benchmark_fisher(c.model, c.plant, c.benchmark, c.n_steps, c.disturbance, c.limits,
                                 c.controller.param)


@dataclass(frozen=True)
class RunOutcome:
    """A finished point of a study: its configuration, summary row and, unless it failed, the closed loop.

    ``final`` is False for an unexpected failure (a bug or a crash of a dependency rather than a refused
    configuration): such a row is reported but not cached, so the next run tries the point again.
    """

    config: RunConfig
    row: dict[str, object]
    result: ClosedLoopResult | None
    benchmark_u: np.ndarray | None
    final: bool = True

    @property
    def run_id(self) -> str:
        """The point's name, from its configuration's digest (never from a cache file's content)."""
        return self.config.run_id()
