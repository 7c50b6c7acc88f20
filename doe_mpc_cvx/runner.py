"""Run a study: build each experiment from its resolved configuration, run it, compare it with the benchmark.

Every experiment is compared with the polarization-curve benchmark of the same length under the same disturbance
(applied open loop to the benchmark's current, DESIGN.md section 6); the Fisher information of both is computed
from the current actually applied, with the plant's exact sensitivity model.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import RunConfig, StudyConfig
from .errors import DoeMpcError
from .models import CathodeModel
from .mpc import DoeMpc, Limits
from .sensitivity import DEFAULT_DT, fisher_information
from .signals import polarization_curve
from .simulate import (
    ClosedLoopResult,
    InputStep,
    applied_current,
    describe_disturbance,
    output_response,
    run_closed_loop,
)

SUMMARY_COLUMNS = (
    "run_id", "param", "q_R", "q_I", "r", "r_min", "disturbance", "fisher", "fisher_benchmark", "fisher_gain_pct",
    "tracking_rmse_kpa", "max_slack_kpa", "n_steps", "solve_ms_median", "solve_ms_p95", "solver_failures",
    "hessian_min_eig", "error",
)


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
        model = CathodeModel(**config.model.model_dump())
        plant = model.with_parameters(**config.plant.model_dump(exclude_none=True))
        limits = Limits(**config.limits.model_dump())
        bench = config.benchmark
        benchmark_u = polarization_curve(model, bench.high, bench.step, bench.dwell_s, bench.rate_per_s, DEFAULT_DT)
        n_steps = config.n_steps or benchmark_u.size
        benchmark_u = np.concatenate([benchmark_u, np.full(max(0, n_steps - benchmark_u.size), benchmark_u[-1])])
        benchmark_u = benchmark_u[:n_steps]
        reference = output_response(model, benchmark_u, DEFAULT_DT)
        dist = config.disturbance
        disturbance = None if dist is None else InputStep(t=dist.t, amplitude=dist.amplitude)
        return cls(config, model, plant, limits, benchmark_u, reference, disturbance)

    def controller(self) -> DoeMpc:
        c = self.config.controller
        return DoeMpc(
            self.model, param=c.param, q_R=c.q_R, q_I=c.q_I, r=c.r, horizon=c.horizon, sigma=c.sigma,
            limits=self.limits, solver=c.solver, slack_penalty=c.slack_penalty, backend=c.backend,
        )

    def benchmark_applied(self) -> np.ndarray:
        """The benchmark's current under this experiment's disturbance, open loop."""
        return applied_current(self.benchmark_u, self.disturbance, self.limits, DEFAULT_DT)


@dataclass(frozen=True)
class RunOutcome:
    """A finished point of a study: its summary row and, unless it failed, the closed-loop result."""

    run_id: str
    row: dict[str, object]
    result: ClosedLoopResult | None
    benchmark_u: np.ndarray | None


def run_experiment(config: RunConfig) -> RunOutcome:
    """Run one point; a refused configuration (for instance r below r_min) becomes a row with its error."""
    c = config.controller
    row: dict[str, object] = {key: np.nan for key in SUMMARY_COLUMNS}
    row |= {"run_id": config.run_id(), "param": c.param, "q_R": c.q_R, "q_I": c.q_I, "r": c.r, "error": "",
            "disturbance": "none" if config.disturbance is None else describe_disturbance(
                InputStep(config.disturbance.t, config.disturbance.amplitude))}
    try:
        exp = Experiment.from_config(config)
        ctrl = exp.controller()
        row |= {"r": ctrl.r, "r_min": ctrl.r_min, "hessian_min_eig": float(ctrl.hessian_eigenvalues[0])}
        result = run_closed_loop(exp.model, ctrl, exp.disturbance, exp.reference, exp.benchmark_u.size, exp.plant)
    except DoeMpcError as exc:
        row["error"] = str(exc)
        return RunOutcome(config.run_id(), row, None, None)
    bench_u = exp.benchmark_applied()
    fisher_bench = fisher_information(exp.plant, bench_u, c.param)
    solve_ms = result.solve_times_s * 1e3
    row |= {
        "fisher": result.fisher,
        "fisher_benchmark": fisher_bench,
        "fisher_gain_pct": 100.0 * (result.fisher / fisher_bench - 1.0),
        "tracking_rmse_kpa": result.tracking_rmse_kpa,
        "max_slack_kpa": result.max_slack_kpa,
        "n_steps": result.n_steps,
        "solve_ms_median": float(np.median(solve_ms)),
        "solve_ms_p95": float(np.percentile(solve_ms, 95)),
        "solver_failures": result.solver_failures,
    }
    return RunOutcome(config.run_id(), row, result, bench_u)


def run_study(study: StudyConfig, out_root: Path, progress: bool = True) -> Path:
    """Run every experiment of a study and write its outputs under ``out_root / study``; return that folder."""
    from tqdm import tqdm

    from .outputs import write_study

    outcomes = [run_experiment(cfg) for cfg in tqdm(study.runs, desc=study.study, disable=not progress)]
    return write_study(study, outcomes, out_root / study.study)
