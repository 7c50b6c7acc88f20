"""The schema of a several-parameter study file (``kind: multi``) and its model, checked before anything is built.

Imports no controller, solver or plotting module, so that ``doe-mpc validate`` refuses a mistaken file at once;
the study itself is :mod:`~doe_mpc_cvx.studies.multi`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from ..control.criteria import Criterion
from ..control.settings import DEFAULTS, Convexify
from ..errors import ConfigError
from ..maths.signals import MAX_SAMPLES, polarization_length
from ..models import CathodeModel
from ..models.quadtank import N_INPUTS as QUADTANK_INPUTS
from ..models.quadtank import NOMINAL as QUADTANK_NOMINAL
from ..models.quadtank import TANK_HEIGHT_CM, steady_levels
from ..models.quadtank import V0 as QUADTANK_V0
from .bounds import MAX_POINTS, CrossFieldError, check_controller_size, integer, number
from .config import Backend, ModelConfig, ScaledTrackingWeight, SolverName, StudyName, validated
from .model_section import (
    BenchmarkChoice,
    LimitsChoice,
    MultiModelConfig,
    ReferenceSteps,
    build_model,
    check_benchmark,
    check_quadtank_values,
)
from .schema import Strict, one_line
from .studyfile import read_yaml

#: ``r`` of the multi kind: ``auto``, ``spectral`` or a number.
Penalty = Literal["auto", "spectral"] | number(0.0, 1e12)
#: ``horizon`` of the multi and Pareto kinds (the doe kind's goes to 2000).
Horizon = integer(1, 500, "samples")
#: ``q_I`` of the multi and Pareto kinds.
Weight = number(0.0, 1e9)


class ControllerChoice(Strict):
    """Settings shared by the runs: each option means what :class:`~doe_mpc_cvx.control.settings.ControllerSettings`
    says, with its default. ``prior: benchmark`` linearises D, A, E around the benchmark's information (see
    :class:`~doe_mpc_cvx.control.controller.DoeMpc`), a number ``s`` around ``s I``."""

    q_R: ScaledTrackingWeight = DEFAULTS["q_R"]
    horizon: Horizon = DEFAULTS["horizon"]
    r: Penalty = DEFAULTS["r"]
    solver: SolverName = DEFAULTS["solver"]
    prior: number(1e-12, 1e12) | Literal["benchmark"] = 1.0
    backend: Backend = DEFAULTS["backend"]
    convexify: Convexify = DEFAULTS["convexify"]


class MultiRun(Strict):
    """One design: its name, criterion, the parameters it optimises (default: the study's), ``q_I`` and optionally
    its own input penalty ``r``."""

    name: StudyName
    criterion: Criterion = "D"
    params: tuple[str, ...] | None = None
    q_I: Weight
    weights: tuple[number(0.0, 1e6, low_open=True), ...] | None = None
    r: Penalty | None = None


class MultiStudyConfig(Strict):
    """A validated ``kind: multi`` study. ``dt`` is in the model's time unit (default: its
    ``ModelInfo.sample_time_s``); ``limits`` replace the model's."""

    kind: Literal["multi"]
    study: StudyName
    description: str = ""
    model: MultiModelConfig = MultiModelConfig()
    params: tuple[str, ...] = Field(min_length=1, max_length=50)
    dt: number(1e-6, 1e6, optional=True) = None
    n_steps: integer(1, MAX_SAMPLES, "samples", optional=True) = None
    benchmark: BenchmarkChoice = BenchmarkChoice()
    reference: Literal["benchmark", "operating_point"] | ReferenceSteps = "benchmark"
    limits: LimitsChoice | None = None
    controller: ControllerChoice = ControllerChoice()
    runs: tuple[MultiRun, ...] = Field(min_length=1, max_length=MAX_POINTS)


def parse_multi_study(raw: dict[str, Any], path: Path) -> MultiStudyConfig:
    """Validate a parsed ``kind: multi`` study; raise :class:`ConfigError` with one line naming what to change."""
    config = validated(MultiStudyConfig, raw, path)
    check_model_section(raw.get("model"), config.model, path)
    with one_line(f"{path}: "):
        param_names, n_inputs, cathode = _model_outline(config.model)
        for where, names in (("params", config.params), *((f"runs[{i}].params", run.params or ())
                                                           for i, run in enumerate(config.runs))):
            for name in names:
                if name not in param_names:
                    raise ConfigError(f"{where}: {name!r} is not a parameter of model {config.model.kind!r}; its "
                                      f"parameters are {', '.join(param_names)}")
        _check_sizes(config, n_inputs, cathode)
    return config


def check_model_section(raw: Any, model: MultiModelConfig, path: Path, where: str = "model") -> None:
    """The built-in models' own ranges: the cathode's keywords as in a doe study (:class:`ModelConfig`), the
    quadruple tank's values; a user model's values are checked by building it."""
    if model.kind == "cathode":
        validated(ModelConfig, raw["values"] if model.values else {}, path, f"{where}.values")
    elif model.kind == "quadtank":
        with one_line(f"{path}: "):
            check_quadtank_values(model.values)


def _model_outline(config: MultiModelConfig) -> tuple[tuple[str, ...], int, CathodeModel | None]:
    """What the schema checks of the study's model: its parameter names, its number of inputs and, for the cathode,
    the model. The quadruple tank is not built (its steady state needs scipy's root finder): its steady state,
    which exists for every value in range (:func:`check_model_section` checked them), must lie within the tanks. A
    user model is built (its factory refuses what it cannot take)."""
    if config.kind != "quadtank":
        model = build_model(config)
        cathode = model if isinstance(model, CathodeModel) else None
        return tuple(model.param_names), model.operating_point().u0.size, cathode
    with np.errstate(over="ignore"):
        levels = steady_levels({**QUADTANK_NOMINAL, **config.values}, QUADTANK_V0)
    if not np.all(levels <= TANK_HEIGHT_CM):  # also refuses an overflow to inf or NaN
        shown = ", ".join(f"{level:.4g}" for level in levels)
        raise ConfigError(f"model.values = {config.values!r}: at the pumps' {QUADTANK_V0[0]:g} V the steady levels "
                          f"would be {shown} cm, above the tanks' {TANK_HEIGHT_CM:g} cm: give larger outlet areas "
                          "a1..a4")
    return tuple(QUADTANK_NOMINAL), QUADTANK_INPUTS, None


def _check_sizes(config: MultiStudyConfig, n_inputs: int, cathode: CathodeModel | None) -> None:
    """The benchmark's length and the controller's build memory, before anything is built."""
    bench = config.benchmark
    check_benchmark(bench, n_inputs, cathode is not None)
    if bench.kind == "polarization_curve" and cathode is not None:
        dt = config.dt or cathode.info.sample_time_s
        n = polarization_length(cathode.u0, 350.0, 50.0, 8.0, 10.0, dt)
        if n > MAX_SAMPLES:
            raise CrossFieldError("dt", dt, f"the polarization curve would have {n:.4g} samples of {dt:g}"
                                  f" s, more than {MAX_SAMPLES:,}; raise dt")
    check_controller_size(config.controller.horizon, n_inputs)


def load_multi_config(path: str | Path) -> MultiStudyConfig:
    """Read and validate a ``kind: multi`` study file."""
    return parse_multi_study(read_yaml(path), Path(path))
