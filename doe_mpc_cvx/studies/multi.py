"""Several-parameter studies (``kind: multi`` YAML): D-, A-, E-optimal and trace designs against a benchmark.

A study names a model (``cathode`` with its keywords, or ``quadtank``), a benchmark experiment (the polarization
curve, or classic random steps scaled to stay within the output limits open loop), a reference, the parameters
whose Fisher-information matrix is reported, and the runs (criterion, parameters optimised, ``q_I``). Every run
has the benchmark's length and limits. It writes ``results/<study>/summary.csv`` and ``summary.md`` (log det,
trace and smallest eigenvalue of the relative FIM, gains against the benchmark, tracking RMSE in the QP's output
units, limits kept) and figures (``timeseries.png``, ``logdet.png``). The FIM is computed from the input actually
applied, with the plant's exact (or nonlinear) sensitivities.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import pandas as pd
from pydantic import Field, ValidationError

from ..control.closed_loop import run_closed_loop
from ..control.controller import CRITERIA, DoeMpc
from ..errors import ConfigError, DoeMpcError
from ..files import atomic_write, prepare_study_folder
from ..maths.sensitivity import information_matrix, output_sensitivities
from ..maths.signals import MAX_SAMPLES, polarization_curve, polarization_length, random_steps
from ..models import CathodeModel, LinearGreyBoxModel
from ..models.greybox import ModelInfo
from ..models.quadtank import NOMINAL as QUADTANK_NOMINAL
from ..models.quadtank import quadruple_tank
from ..plots import new_figure
from .bounds import MAX_POINTS, CrossFieldError, check_controller_size, integer, number
from .config import ModelConfig, StudyName, one_line_error
from .executors import run_points
from .mpc import build_controller
from .outputs import FigureJob, markdown_table, render_figures
from .runner import RunOptions, StudyReport, describe_refusals
from .schema import _Strict
from .studyfile import read_yaml

if TYPE_CHECKING:
    from matplotlib.figure import Figure


class MultiModelConfig(_Strict):
    """``kind`` and the model's keywords (cathode: ``c, V, T, stoichiometry, n_cells, u0, p_atm``; quadtank:
    parameter values ``a1..a4, gamma1, gamma2``)."""

    kind: Literal["cathode", "quadtank"] = "cathode"
    values: dict[str, number(0.0, 1e6)] = Field({}, max_length=50)


class BenchmarkChoice(_Strict):
    """``polarization_curve`` (cathode) or ``random_steps`` (APRBS within the input limits, amplitude halved until
    the open-loop outputs stay within their limits)."""

    kind: Literal["polarization_curve", "random_steps"] = "polarization_curve"
    seed: integer(0, 2**32 - 1) = 0
    min_dwell_s: number(1e-3, 1e5, "s") = 20.0
    max_dwell_s: number(1e-3, 1e5, "s") = 80.0


InputPenalty = number(0.0, 1e12)


class ControllerChoice(_Strict):
    """Settings shared by the runs; ``prior: benchmark`` linearises D, A, E around the benchmark's information
    (see :class:`~doe_mpc_cvx.control.controller.DoeMpc`), a number ``s`` around ``s I``. ``backend``: ``daqp``
    (default, every kind's: :data:`~doe_mpc_cvx.studies.mpc.DEFAULT_BACKEND`), whose moves equal ``cvxpy``'s to
    1e-6 for every criterion and model (tests/test_fastqp.py), or ``cvxpy``; ``auto`` is accepted and means ``daqp``.
    ``convexify``: ``tangent`` (default) or the paper's ``fold`` (see
    :class:`~doe_mpc_cvx.control.controller.DoeMpc`)."""

    q_R: number(0.0, 1e6, "per output-scale unit^2") = 1.0
    horizon: integer(1, 500, "samples") = 50
    r: Literal["auto", "spectral"] | InputPenalty = "auto"
    solver: str = Field("CLARABEL", pattern=r"^[A-Za-z0-9_]{1,40}$")
    prior: number(1e-12, 1e12) | Literal["benchmark"] = 1.0
    backend: Literal["auto", "cvxpy", "daqp"] = "daqp"
    convexify: Literal["fold", "tangent"] = "tangent"


class MultiRun(_Strict):
    """One design: its name, criterion, the parameters it optimises (default: the study's), ``q_I`` and optionally
    its own input penalty ``r``."""

    name: StudyName
    criterion: Literal["trace", "D", "A", "E"] = "D"
    params: tuple[str, ...] | None = None
    q_I: number(0.0, 1e9)
    weights: tuple[number(0.0, 1e6, low_open=True), ...] | None = None
    r: Literal["auto", "spectral"] | InputPenalty | None = None


class MultiStudyConfig(_Strict):
    """A validated ``kind: multi`` study."""

    kind: Literal["multi"]
    study: StudyName
    description: str = ""
    model: MultiModelConfig = MultiModelConfig()
    params: tuple[str, ...] = Field(min_length=1, max_length=50)
    dt: number(1e-3, 3600.0, "s") = 0.1
    n_steps: integer(1, MAX_SAMPLES, "samples", optional=True) = None
    benchmark: BenchmarkChoice = BenchmarkChoice()
    reference: Literal["benchmark", "operating_point"] = "benchmark"
    controller: ControllerChoice = ControllerChoice()
    runs: tuple[MultiRun, ...] = Field(min_length=1, max_length=MAX_POINTS)


def parse_multi_study(raw: dict[str, Any], path: Path) -> MultiStudyConfig:
    """Validate a parsed ``kind: multi`` study; raise :class:`ConfigError` with one line naming what to change."""
    try:
        config = MultiStudyConfig.model_validate(raw)
    except ValidationError as exc:
        raise one_line_error(path, "", exc, MultiStudyConfig) from None
    if config.model.kind == "cathode":  # the cathode's keywords in their physical ranges, as in a doe study
        try:
            ModelConfig.model_validate(raw["model"]["values"] if config.model.values else {})
        except ValidationError as exc:
            raise one_line_error(path, "model.values", exc, ModelConfig) from None
    try:
        model = build_model(config.model)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    for name in config.params + tuple(p for run in config.runs for p in (run.params or ())):
        if name not in model.param_names:
            raise ConfigError(f"{path}: parameter {name!r} is not one of the model's {list(model.param_names)}")
    try:
        _check_sizes(config, model)
    except CrossFieldError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return config


def _check_sizes(config: MultiStudyConfig, model: LinearGreyBoxModel) -> None:
    """The benchmark's length and the controller's build memory, before anything is built."""
    bench = config.benchmark
    if bench.min_dwell_s > bench.max_dwell_s:
        raise CrossFieldError("benchmark.min_dwell_s", bench.min_dwell_s,
                              f"must be at most benchmark.max_dwell_s = {bench.max_dwell_s:g}")
    if bench.kind == "polarization_curve":
        if not isinstance(model, CathodeModel):
            raise CrossFieldError("benchmark.kind", bench.kind, "the polarization curve is the cathode's benchmark; "
                                  "use random_steps for this model")
        n = polarization_length(model.u0, 350.0, 50.0, 8.0, 10.0, config.dt)
        if n > MAX_SAMPLES:
            raise CrossFieldError("dt", config.dt, f"the polarization curve would have {n:.4g} samples of {config.dt:g}"
                                  f" s, more than {MAX_SAMPLES:,}; raise dt")
    check_controller_size(config.controller.horizon, model.operating_point().u0.size)


def load_multi_config(path: str | Path) -> MultiStudyConfig:
    """Read and validate a ``kind: multi`` study file."""
    return parse_multi_study(read_yaml(path), Path(path))


def build_model(config: MultiModelConfig) -> LinearGreyBoxModel:
    """The study's model from its configuration; a bad keyword or value is a :class:`ConfigError`."""
    if config.kind == "quadtank":
        for name, value in config.values.items():
            if name not in QUADTANK_NOMINAL:
                raise ConfigError(f"model.values.{name}: not a quadruple-tank parameter; they are "
                                  f"{', '.join(QUADTANK_NOMINAL)}")
            if not 0 < value < (1 if name.startswith("gamma") else 1e3):
                raise ConfigError(f"model.values.{name} = {value!r}: must lie in (0, 1) for a valve ratio, in "
                                  "(0, 1000) cm^2 for an outlet area")
    try:
        if config.kind == "cathode":
            return CathodeModel(**config.values)
        return quadruple_tank(config.values)
    except (TypeError, DoeMpcError) as exc:
        raise ConfigError(f"model.values = {config.values!r}: {exc}") from None


def benchmark_input(config: MultiStudyConfig, model: LinearGreyBoxModel) -> np.ndarray:
    """The benchmark's input (N, m), of the study's length, within the limits (see :class:`BenchmarkChoice`)."""
    bench, dt = config.benchmark, config.dt
    if bench.kind == "polarization_curve":
        u = polarization_curve(model, dt=dt)[:, None]  # type: ignore[arg-type]
        n = config.n_steps or u.shape[0]
        return np.concatenate([u, np.repeat(u[-1:], max(0, n - u.shape[0]), axis=0)])[:n]
    limits = model.default_limits()  # type: ignore[attr-defined]
    op = model.operating_point()
    m, p = op.u0.size, op.y0.size
    u_min, u_max, rate = limits.inputs(m)
    y_min, y_max = limits.outputs(p)
    n = config.n_steps or 600
    for shrink in 0.5 ** np.arange(8):  # largest amplitude whose open-loop response stays within the limits
        low, high = op.u0 - shrink * (op.u0 - u_min), op.u0 + shrink * (u_max - op.u0)
        u = random_steps(n, low, high, bench.min_dwell_s, bench.max_dwell_s, rate, op.u0, bench.seed, dt=dt)
        y, _ = output_sensitivities(model, u, model.param_names[:1], dt)
        if np.all(y >= y_min) and np.all(y <= y_max):
            return u
    raise ConfigError("benchmark.random_steps: no amplitude keeps the outputs within their limits")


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

    @classmethod
    def build(cls, config: MultiStudyConfig) -> _Setting:
        model = build_model(config.model)
        u_bench = benchmark_input(config, model)
        n = u_bench.shape[0]
        y_bench, psi_bench = output_sensitivities(model, _series(u_bench), config.params, config.dt)
        reference = y_bench if config.reference == "benchmark" else np.tile(model.operating_point().y0, (n, 1))
        y_min, y_max = model.default_limits().outputs(reference.shape[1])  # type: ignore[attr-defined]
        sigma = np.asarray(model.output_scale, dtype=float)  # type: ignore[attr-defined]
        setting = cls(config, model, u_bench, y_bench, reference, sigma, y_min, y_max, np.empty((0, 0)))
        return dataclasses.replace(setting, bench_fim=setting.fim_from(psi_bench))

    def fim_from(self, psi: np.ndarray) -> np.ndarray:
        """Relative FIM of the study's parameters from the total output sensitivities (N, P, p) of an experiment."""
        theta = np.array([self.model.parameter(p) for p in self.config.params])
        return information_matrix(np.asarray(psi).reshape(psi.shape[0], len(theta), -1), self.sigma, theta)

    def fim_of(self, u: np.ndarray) -> np.ndarray:
        """Relative FIM of the study's parameters for an applied input (N, m)."""
        _, psi = output_sensitivities(self.model, _series(u), self.config.params, self.config.dt)
        return self.fim_from(psi)

    def within_limits(self, y: np.ndarray, tol: float) -> bool:
        return bool(np.all(y >= self.y_min - tol) and np.all(y <= self.y_max + tol))


@functools.lru_cache(maxsize=2)
def _setting(config_json: str) -> _Setting:
    """:meth:`_Setting.build` once per process and study (a worker runs several designs; the nonlinear benchmark
    and its sensitivities cost about a second)."""
    return _Setting.build(MultiStudyConfig.model_validate_json(config_json))


def _series(u: np.ndarray) -> np.ndarray:
    return u if u.shape[1] > 1 else u[:, 0]


def _run_design(config: MultiStudyConfig, index: int) -> tuple[dict[str, object], np.ndarray | None,
                                                                np.ndarray | None]:
    """One design of the study (in a worker process): its summary row and its applied input and outputs."""
    setting = _setting(config.model_dump_json())
    run, c = config.runs[index], config.controller
    model, n = setting.model, setting.u_bench.shape[0]
    params = list(run.params or config.params)
    row: dict[str, object] = {"run": run.name, "criterion": run.criterion, "params": ",".join(params),
                              "q_I": run.q_I, "r": str(run.r or c.r), "error": ""}
    try:
        ctrl = _controller(setting, index)
        res = run_closed_loop(model, ctrl, reference=setting.reference, n_steps=n)
    except DoeMpcError as exc:
        return row | {"error": str(exc)}, None, None
    u, y = np.asarray(res.u).reshape(n, -1), np.asarray(res.y).reshape(n, -1)
    # the closed loop's sensitivities already are those of the applied input, when its parameters are the study's
    stats = fim_stats(setting.fim_from(res.psi) if params == list(config.params) else setting.fim_of(u))
    return row | stats | {
        "logdet_gain_vs_benchmark": stats["logdet"] - fim_stats(setting.bench_fim)["logdet"],
        "tracking_rmse": _fmt(res.tracking_rmse / setting.sigma),
        "outputs_within_limits": setting.within_limits(y, 1e-6),
        "solver_failures": res.solver_failures, "n_steps": res.n_steps,
        "solve_ms_median": float(np.median(res.solve_times_s) * 1e3),
    }, u, y


def _design_task(task: tuple[MultiStudyConfig, int]) -> tuple[int, dict[str, object], np.ndarray | None,
                                                            np.ndarray | None]:
    """:func:`_run_design` as an executor's point: ``(index, row, u, y)``, so that outcomes in any order find
    their design."""
    return (task[1], *_run_design(*task))


def _controller(setting: _Setting, index: int) -> DoeMpc:
    """The DOE MPC of design ``index`` (raises :class:`~doe_mpc_cvx.errors.ControllerError` if refused)."""
    config = setting.config
    run, c = config.runs[index], config.controller
    params = list(run.params or config.params)
    index_in_study = [config.params.index(p) for p in params] if set(params) <= set(config.params) else None
    prior: float | np.ndarray = c.prior if isinstance(c.prior, float) else 1.0
    if c.prior == "benchmark" and index_in_study is not None:
        prior = setting.bench_fim[np.ix_(index_in_study, index_in_study)]
    return build_controller(setting.model, c, param=params, q_I=run.q_I, r=run.r or c.r, dt=config.dt,
                            criterion=run.criterion, weights=run.weights, prior=prior)


def check_multi_study(config: MultiStudyConfig) -> list[str]:
    """Build the benchmark and every design's controller without running: one message per distinct refusal."""
    try:
        setting = _setting(config.model_dump_json())
    except DoeMpcError as exc:
        return [str(exc)]
    refused: dict[str, list[str]] = {}
    for index, run in enumerate(config.runs):
        try:
            _controller(setting, index)
        except DoeMpcError as exc:
            refused.setdefault(str(exc), []).append(run.name)
    return describe_refusals(refused, "design")


def run_multi_study(config: MultiStudyConfig, options: RunOptions) -> StudyReport:
    """Run every design of a ``kind: multi`` study (on ``options.jobs`` local processes) and write its outputs
    under ``options.out_root / study``."""
    folder = prepare_study_folder(options.out_root, config.study)
    setting = _setting(config.model_dump_json())  # the same one the designs use when they run in this process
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
    tasks = [(config, i) for i in range(len(config.runs))]
    for index, *outcome in run_points(_design_task, tasks, options, config.study):  # a core per design
        found[index] = tuple(outcome)  # type: ignore[assignment]
    outcomes = [found[i] for i in range(len(config.runs))]
    rows += [row for row, _, _ in outcomes]
    trajectories = {run.name: (u, y) for run, (_, u, y) in zip(config.runs, outcomes, strict=True) if u is not None}
    table = pd.DataFrame(rows)
    atomic_write(folder / "summary.csv", lambda path: table.to_csv(path, index=False), root=folder)
    markdown = _markdown(config, table, setting.model.info)  # type: ignore[attr-defined]
    atomic_write(folder / "summary.md", lambda path: path.write_text(markdown), root=folder)
    render_figures(_figure_jobs(setting, trajectories, table, folder), options.pool, root=folder)
    errors = tuple(str(e) for e in table["error"] if e)
    # nothing is cached: every design is computed on every run (a design that failed too)
    return StudyReport(folder=folder, computed=len(config.runs), cached=0, failed=len(errors), errors=errors)


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.4g}" for v in np.atleast_1d(values))


def _markdown(config: MultiStudyConfig, table: pd.DataFrame, info: ModelInfo) -> str:
    cols = ["run", "criterion", "params", "q_I", "r", "logdet", "logdet_gain_vs_benchmark", "trace", "lambda_min",
            "tracking_rmse", "outputs_within_limits", "solver_failures"]
    lines = [f"# {config.study}", "", config.description.strip(), "",
             f"Relative FIM of ({', '.join(config.params)}), noise one output-scale unit per output, "
             f"{int(table['n_steps'].iloc[0])} samples of {config.dt:g} s; tracking RMSE per output in "
             f"{', '.join(info.output_units) or 'output-scale units'}.",
             "", *markdown_table(table[cols])]
    errors = table[table["error"] != ""]
    lines += ["", *(f"- {r['run']}: {r['error']}" for _, r in errors.iterrows())]
    return "\n".join(lines) + "\n"


def _figure_jobs(setting: _Setting, trajectories: dict[str, tuple[np.ndarray, np.ndarray]], table: pd.DataFrame,
                 folder: Path) -> list[FigureJob]:
    done = table[table["error"] == ""]
    channels = Channels(setting.model.info, setting.sigma, setting.y_min, setting.y_max)  # type: ignore[attr-defined]
    t = np.arange(setting.u_bench.shape[0]) * setting.config.dt
    return [FigureJob(folder / "timeseries.png", plot_trajectories,
                      (t, channels, setting.reference, setting.y_bench, setting.u_bench, trajectories)),
            FigureJob(folder / "logdet.png", plot_logdet, (setting.config.study, done["run"].tolist(),
                                                            done["logdet"].to_numpy(float)))]


@dataclass(frozen=True)
class Channels:
    """Names and units of a model's channels, its output scale and output limits (what a figure labels)."""

    info: ModelInfo
    scale: np.ndarray
    y_min: np.ndarray
    y_max: np.ndarray


def plot_trajectories(t: np.ndarray, channels: Channels, reference: np.ndarray, y_bench: np.ndarray,
                      u_bench: np.ndarray, trajectories: dict[str, tuple[np.ndarray, np.ndarray]]) -> Figure:
    """Outputs (with reference, benchmark and limits) and inputs of every design, one axis per channel."""
    info, scale = channels.info, channels.scale
    p, m = y_bench.shape[1], u_bench.shape[1]
    fig, axes = new_figure(p + m, 1, figsize=(10, 2.2 * (p + m)), sharex=True)
    for j in range(p):
        ax = axes[j]
        ax.plot(t, reference[:, j] / scale[j], color="k", lw=0.8, ls="--", label="reference")
        ax.plot(t, y_bench[:, j] / scale[j], color="0.5", lw=1.0, label="benchmark")
        for name, (_, y) in trajectories.items():
            ax.plot(t, y[:, j] / scale[j], lw=0.7, label=name)
        for bound in (channels.y_min[j], channels.y_max[j]):
            ax.axhline(bound / scale[j], color="0.7", lw=0.6, ls=":")
        ax.set_ylabel(f"{info.output_names[j]} ({info.output_units[j] if info.output_units else ''})")
    for j in range(m):
        ax = axes[p + j]
        ax.step(t, u_bench[:, j], where="post", color="0.5", lw=1.0, label="benchmark")
        for name, (u, _) in trajectories.items():
            ax.step(t, u[:, j], where="post", lw=0.7, label=name)
        ax.set_ylabel(f"{info.input_names[j]} ({info.input_units[j] if info.input_units else ''})")
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1].set_xlabel("t (s)")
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


__all__ = ["CRITERIA", "MultiStudyConfig", "check_multi_study", "load_multi_config", "parse_multi_study",
           "run_multi_study"]
