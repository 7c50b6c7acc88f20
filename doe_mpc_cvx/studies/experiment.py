"""One point of a study: its experiment built from the resolved configuration, run and compared with the benchmark.

Every experiment is compared with the polarization-curve benchmark of the same length under the same disturbance
(applied open loop to the benchmark's current); the Fisher information of both is computed from the current actually
applied, with the plant's exact sensitivity model. The types here are shared by the runner
(:mod:`~doe_mpc_cvx.studies.runner`), the cache, the executors and the outputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..control.closed_loop import (
    ClosedLoopResult,
    InputStep,
    applied_current,
    describe_disturbance,
    output_response,
    run_closed_loop,
)
from ..control.controller import DoeMpc
from ..errors import DoeMpcError
from ..maths.sensitivity import DEFAULT_DT, fisher_information
from ..maths.signals import polarization_curve
from ..models import CathodeModel, Limits
from .config import RunConfig, read_profile, value_label

SUMMARY_COLUMNS = (
    "run_id", "param", "q_R", "q_I", "r", "r_min", "disturbance", "fisher", "fisher_benchmark", "fisher_gain_pct",
    "tracking_rmse_kpa", "max_slack_kpa", "n_steps", "solve_ms_median", "solve_ms_p95", "solver_failures",
    "hessian_min_eig", "error",
)


def reference_for(config: RunConfig, model: CathodeModel, benchmark_u: np.ndarray) -> np.ndarray:
    """Absolute pressure reference (Pa) for samples ``1 .. n`` and the horizon's preview (``t = (k+1) dt``)."""
    ref = config.reference
    if ref.kind == "benchmark":
        return output_response(model, benchmark_u, DEFAULT_DT)
    t = (np.arange(benchmark_u.size + config.controller.horizon) + 1) * DEFAULT_DT
    if ref.kind == "steps":
        times, values = np.array(ref.steps, dtype=float).T
        index = np.searchsorted(times, t + 1e-9, side="right") - 1
        return np.where(index >= 0, values[np.maximum(index, 0)], model.operating_point().y0[0])
    times, values = read_profile(ref.path)
    return np.interp(t, times, values)


def _disturbance(config: RunConfig) -> InputStep | None:
    dist = config.disturbance
    return None if dist is None else InputStep(t=dist.t, amplitude=dist.amplitude)


@dataclass(frozen=True)
class Experiment:
    """One resolved experiment, ready to run: models, controller settings, benchmark and reference."""

    config: RunConfig
    model: CathodeModel
    plant: CathodeModel
    limits: Limits
    benchmark_u: np.ndarray
    reference: np.ndarray
    disturbance: InputStep | None

    @classmethod
    def from_config(cls, config: RunConfig) -> Experiment:
        """Build the models, limits, benchmark (padded or cut to ``n_steps``), reference and disturbance."""
        model = CathodeModel(**config.model.model_dump())
        plant = model.with_parameters(**config.plant.model_dump(exclude_none=True))
        limits = Limits(**config.limits.model_dump())
        bench = config.benchmark
        benchmark_u = polarization_curve(model, bench.high, bench.step, bench.dwell_s, bench.rate_per_s, DEFAULT_DT)
        n_steps = config.n_steps or benchmark_u.size
        benchmark_u = np.concatenate([benchmark_u, np.full(max(0, n_steps - benchmark_u.size), benchmark_u[-1])])
        benchmark_u = benchmark_u[:n_steps]
        reference = reference_for(config, model, benchmark_u)
        return cls(config, model, plant, limits, benchmark_u, reference, _disturbance(config))

    def controller(self) -> DoeMpc:
        """The compiled DOE MPC of this experiment (raises :class:`~doe_mpc_cvx.errors.ControllerError`)."""
        c = self.config.controller
        return DoeMpc(
            self.model, param=c.param, q_R=c.q_R, q_I=c.q_I, r=c.penalty(), horizon=c.horizon, sigma=c.sigma,
            limits=self.limits, solver=c.solver, slack_penalty=c.slack_penalty, backend=c.backend,
            convexify=c.convexify, iterations=c.iterations, reversal_starts=c.reversal_starts,
        )

    def benchmark_applied(self) -> np.ndarray:
        """The benchmark's current under this experiment's disturbance, open loop."""
        return applied_current(self.benchmark_u, self.disturbance, self.limits, DEFAULT_DT)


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


def _base_row(config: RunConfig) -> dict[str, object]:
    c = config.controller
    row: dict[str, object] = {key: float("nan") for key in SUMMARY_COLUMNS}
    return row | {
        "run_id": config.run_id(), "param": c.param, "q_R": c.q_R, "q_I": c.q_I,
        "r": value_label(config.value_at("controller.r")), "error": "",
        "disturbance": describe_disturbance(_disturbance(config)),
    }


def run_experiment(config: RunConfig) -> RunOutcome:
    """Run one point; a refused configuration (for instance r below r_min) becomes a row with its error."""
    row = _base_row(config)
    try:
        exp = Experiment.from_config(config)
        ctrl = exp.controller()
        row |= {"r": ctrl.r, "r_min": ctrl.r_min, "hessian_min_eig": float(ctrl.hessian_eigenvalues[0])}
        result = run_closed_loop(exp.model, ctrl, exp.disturbance, exp.reference, exp.benchmark_u.size, exp.plant)
    except DoeMpcError as exc:
        row["error"] = str(exc)
        return RunOutcome(config, row, None, None)
    bench_u = exp.benchmark_applied()
    fisher_bench = fisher_information(exp.plant, bench_u, config.controller.param)
    solve_ms = result.solve_times_s * 1e3
    row |= {
        "fisher": result.fisher,
        "fisher_benchmark": float(fisher_bench),
        "fisher_gain_pct": float(100.0 * (result.fisher / fisher_bench - 1.0)),
        "tracking_rmse_kpa": result.tracking_rmse_kpa,
        "max_slack_kpa": result.max_slack_kpa,
        "n_steps": result.n_steps,
        "solve_ms_median": float(np.median(solve_ms)),
        "solve_ms_p95": float(np.percentile(solve_ms, 95)),
        "solver_failures": result.solver_failures,
    }
    return RunOutcome(config, row, result, bench_u)


def run_point(config: RunConfig) -> RunOutcome:
    """:func:`run_experiment` for an executor: an unexpected exception becomes a non-final row, never a crash."""
    try:
        return run_experiment(config)
    except Exception as exc:
        row = _base_row(config) | {"error": f"internal error: {type(exc).__name__}: {exc}".splitlines()[0]}
        return RunOutcome(config, row, None, None, final=False)
