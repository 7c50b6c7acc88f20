"""The schema of a Pareto study file (``kind: pareto``), checked before anything is built.

Imports no controller, solver or plotting module, so that ``doe-mpc validate`` refuses a mistaken file at once;
the study itself is :mod:`~doe_mpc_cvx.studies.pareto`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import Discriminator, Field, Tag

from ..control.settings import DEFAULTS
from ..errors import ConfigError
from ..maths.signals import MAX_SAMPLES
from .bounds import CrossFieldError, check_controller_size, integer, number
from .config import UNION_TAGS, PulseStarts, StudyName, validated
from .model_section import BenchmarkChoice, LimitsChoice, MultiModelConfig, ReferenceSteps, check_benchmark
from .multi_config import Horizon, Weight, _model_outline, check_model_section
from .schema import Strict, one_line

if TYPE_CHECKING:
    from .pareto import ParetoPoint


#: Bump when a point's numbers would change for the same configuration (invalidates ``cache/``).
PARETO_CACHE_VERSION = 3
FRONT_COLUMNS = ("param", "method", "disturbance", "q_I", "r", "horizon", "max_rmse_kpa", "tracking_rmse_kpa",
                 "fisher_gain_pct", "fisher", "fisher_benchmark", "over_ceiling", "max_slack_kpa", "solver_failures",
                 "start", "iterations", "note", "error")
#: The columns of a model other than the cathode: RMSE and slack in the outputs' QP units (``y / output_scale``).
MODEL_FRONT_COLUMNS = tuple(c.removesuffix("_kpa") for c in FRONT_COLUMNS)
Penalty = number(0.0, 1e12, "per input unit^2")
#: The keys that describe the experiment of a model other than the cathode (the cathode runs on its own).
EXPERIMENT_KEYS = ("dt", "n_steps", "benchmark", "reference", "limits")


def front_columns(cathode: bool) -> tuple[str, ...]:
    """The columns of ``fronts.csv``: :data:`FRONT_COLUMNS` (kPa) for the cathode, else :data:`MODEL_FRONT_COLUMNS`."""
    return FRONT_COLUMNS if cathode else MODEL_FRONT_COLUMNS


class StepDisturbance(Strict):
    """An input step of ``amplitude`` (the model's input unit: A for the cathode) from ``t`` (its time unit) on."""

    t: number(0.0, 1e9, "in the model's time unit") = 70.0
    amplitude: number(-1e12, 1e12, "in the model's input unit") = -50.0


class RmseLevels(Strict):
    """``<method>_q_I: {max_rmse: [e1, e2, ...]}``: one point per tracking RMSE target instead of per weight.

    An online method's point is the largest ``q_I`` whose closed loop tracks within ``e`` and, where the RMSE
    allows, within ``[(1 - tolerance) e, e]`` (the targets of a front share their runs,
    :func:`~doe_mpc_cvx.control.tuning.information_weights_for_rmse`); the offline optimum's is the epsilon form,
    the most information with the RMSE at most ``e`` exactly. A target below the RMSE that ``q_I = 0`` already
    has (a disturbed experiment's floor) is a row with a note and no numbers."""

    max_rmse: tuple[number(1e-6, 1e6, "in the RMSE's unit (kPa for the cathode)", low_open=True), ...] = Field(
        min_length=1)
    tolerance: number(0.005, 0.5, "(relative band below each max_rmse)") = 0.02


#: A front's weights: a list of ``q_I`` or ``{max_rmse: [...]}``, told apart by the form of the value.
Weights = Annotated[Annotated[tuple[Weight, ...], Tag(UNION_TAGS[0])] | Annotated[RmseLevels, Tag(UNION_TAGS[1])],
                    Discriminator(lambda value: UNION_TAGS[1] if isinstance(value, dict | RmseLevels) else
                                  UNION_TAGS[0])]


class FrontGrid(Strict):
    """The points of one parameter's fronts: ``q_I`` of the fold; ``q_I x r x horizon`` (r absolute; horizon
    default the study's) of the tangent methods, ``q_I x r`` of the offline optimum; each ``q_I`` a list of weights
    or ``{max_rmse: [...]}`` (:class:`RmseLevels`)."""

    fold_q_I: Weights = ()
    tangent_q_I: Weights = ()
    tangent_r: tuple[Penalty, ...] = ()
    tangent_horizon: tuple[Horizon, ...] = ()
    multistart_q_I: Weights = ()
    multistart_r: tuple[Penalty, ...] = ()
    multistart_horizon: tuple[Horizon, ...] = ()
    offline_q_I: Weights = ()
    offline_r: tuple[Penalty, ...] = (0.0,)


class OfflineChoice(Strict):
    """Settings of the offline optimum: triangle-wave starts (reversals), the move penalties every start passes
    through first (``r_homotopy``, :func:`~doe_mpc_cvx.analysis.offline.offline_optimum`), tolerance and iteration
    cap per start and stage."""

    reversals: tuple[integer(1, 100, "reversals"), ...] = (3, 4)
    r_homotopy: tuple[Penalty, ...] = ()
    tol: number(1e-12, 1.0, low_open=True) = 1e-6
    max_iter: integer(1, 1000, "iterations") = 60


class ParetoModel(Strict):
    """The model and its experiment, which every point of a study shares: the default cathode (its polarization
    curve, reference and limits), or ``model: {kind, values}`` (a registered kind, as in ``kind: multi``) with its
    ``benchmark`` (random steps or a PRBS), ``reference``, ``n_steps``, ``dt`` and ``limits`` in its own units."""

    model: MultiModelConfig = MultiModelConfig()
    dt: number(1e-6, 1e6, optional=True) = None
    n_steps: integer(2, MAX_SAMPLES, "samples", optional=True) = None
    benchmark: BenchmarkChoice | None = None
    reference: Literal["benchmark", "operating_point"] | ReferenceSteps = "benchmark"
    limits: LimitsChoice | None = None

    @property
    def cathode(self) -> bool:
        return self.model.kind == "cathode"


class ParetoConfig(ParetoModel):
    """A validated ``kind: pareto`` study: fronts of the parameters of the cathode (default) or of a registered
    model."""

    kind: Literal["pareto"]
    study: StudyName
    description: str = ""
    q_R: number(0.0, 1e6, "per squared output unit (kPa for the cathode)", low_open=True) = DEFAULTS["q_R"]
    horizon: Horizon = DEFAULTS["horizon"]
    reversal_starts: integer(0, 50, "starts") = 5
    pulse_starts: PulseStarts = DEFAULTS["pulse_starts"]
    disturbances: tuple[Literal["none"] | StepDisturbance, ...] = ("none",)
    fronts: dict[str, FrontGrid] = Field(min_length=1)
    offline: OfflineChoice = OfflineChoice()

    @property
    def runs(self) -> list[ParetoPoint]:
        """Every point of the study (:func:`~doe_mpc_cvx.studies.pareto.study_points`)."""
        from .pareto import study_points  # lazy: the points module builds controllers; not needed to parse a file

        return study_points(self)


def parse_pareto_study(raw: dict[str, Any], path: Path) -> ParetoConfig:
    """Validate a parsed ``kind: pareto`` study; raise :class:`ConfigError` with one line naming what to change."""
    config = validated(ParetoConfig, raw, path)
    check_model_section(raw.get("model"), config.model, path)
    given = [key for key in EXPERIMENT_KEYS if key in config.model_fields_set]
    if config.cathode and given:
        raise ConfigError(f"{path}: {given[0]}: the cathode's Pareto study runs on its polarization curve, its "
                          f"pressure response, limits and 0.1 s samples; {', '.join(EXPERIMENT_KEYS)} are for "
                          "another model (model: {kind: ...})")
    with one_line(f"{path}: "):
        param_names, n_inputs, cathode = _model_outline(config.model)
        for name, grid in config.fronts.items():
            if grid.multistart_q_I and not (config.reversal_starts or config.pulse_starts):
                raise ConfigError(f"fronts.{name}.multistart_q_I: the multi-start front needs extra starts: give "
                                  "reversal_starts >= 1 or pulse_starts (rise times), or use tangent_q_I")
            if name not in param_names:
                raise ConfigError(f"fronts.{name}: not a parameter of model {config.model.kind!r}; its parameters "
                                  f"are {', '.join(param_names)}")
        if cathode is not None:
            u_min, u_max, _ = cathode.default_limits().inputs(1)
            check_disturbances(config, float(u_max[0] - u_min[0]), "A (the cathode's current range)")
        else:
            _check_experiment(config, n_inputs)
    return config


def check_disturbances(config: ParetoConfig, span: float, unit: str) -> None:
    """Every step's amplitude within the inputs' range ``span`` (the smallest ``u_max - u_min``)."""
    for i, dist in enumerate(config.disturbances):
        if dist != "none" and abs(dist.amplitude) > span:
            raise CrossFieldError(f"disturbances.{i}.amplitude", dist.amplitude,
                                  f"must be a finite number in [{-span:g}, {span:g}] {unit}")


def _check_experiment(config: ParetoConfig, n_inputs: int) -> None:
    """The experiment of a model other than the cathode: a benchmark it can run, a controller of bounded size."""
    if config.benchmark is None:
        raise CrossFieldError("benchmark", None, f"model {config.model.kind!r} needs a benchmark experiment: "
                              "{kind: random_steps, seed, min_dwell_s, max_dwell_s} or {kind: prbs, bit_s, seed}")
    check_benchmark(config.benchmark, n_inputs, cathode=False)
    for name, grid in config.fronts.items():
        for key in ("tangent_horizon", "multistart_horizon"):
            for i, horizon in enumerate(getattr(grid, key)):
                check_controller_size(horizon, n_inputs, f"fronts.{name}.{key}.{i}")
    check_controller_size(config.horizon, n_inputs, "horizon")
