"""The schema of a several-parameter study file (``kind: multi``) and its model, checked before anything is built.

Imports no controller, solver or plotting module, so that ``doe-mpc validate`` refuses a mistaken file at once;
the study itself is :mod:`~doe_mpc_cvx.studies.multi`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, ValidationError

from ..errors import ConfigError, DoeMpcError
from ..maths.signals import MAX_SAMPLES, polarization_length
from ..models import CathodeModel, LinearGreyBoxModel
from ..models.quadtank import N_INPUTS as QUADTANK_INPUTS
from ..models.quadtank import NOMINAL as QUADTANK_NOMINAL
from ..models.quadtank import TANK_HEIGHT_CM, quadruple_tank, steady_levels
from ..models.quadtank import V0 as QUADTANK_V0
from .bounds import MAX_POINTS, CrossFieldError, check_controller_size, integer, number
from .config import ModelConfig, StudyName, one_line_error
from .schema import _Strict
from .studyfile import read_yaml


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
        param_names, n_inputs, cathode = _model_outline(config.model)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    for name in config.params + tuple(p for run in config.runs for p in (run.params or ())):
        if name not in param_names:
            raise ConfigError(f"{path}: parameter {name!r} is not one of the model's {list(param_names)}")
    try:
        _check_sizes(config, n_inputs, cathode)
    except CrossFieldError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return config


def _model_outline(config: MultiModelConfig) -> tuple[tuple[str, ...], int, CathodeModel | None]:
    """What the schema checks of the study's model: its parameter names, its number of inputs and, for the cathode,
    the model. The quadruple tank is not built (its steady state needs scipy's root finder): its values are
    checked and its steady state, which exists for every value in range (:mod:`~doe_mpc_cvx.models.quadtank`), is
    checked to lie within the tanks."""
    if config.kind == "cathode":
        model = build_model(config)
        return model.param_names, model.operating_point().u0.size, model  # type: ignore[return-value]
    _check_quadtank_values(config.values)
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
    if bench.min_dwell_s > bench.max_dwell_s:
        raise CrossFieldError("benchmark.min_dwell_s", bench.min_dwell_s,
                              f"must be at most benchmark.max_dwell_s = {bench.max_dwell_s:g}")
    if bench.kind == "polarization_curve":
        if cathode is None:
            raise CrossFieldError("benchmark.kind", bench.kind, "the polarization curve is the cathode's benchmark; "
                                  "use random_steps for this model")
        n = polarization_length(cathode.u0, 350.0, 50.0, 8.0, 10.0, config.dt)
        if n > MAX_SAMPLES:
            raise CrossFieldError("dt", config.dt, f"the polarization curve would have {n:.4g} samples of {config.dt:g}"
                                  f" s, more than {MAX_SAMPLES:,}; raise dt")
    check_controller_size(config.controller.horizon, n_inputs)


def load_multi_config(path: str | Path) -> MultiStudyConfig:
    """Read and validate a ``kind: multi`` study file."""
    return parse_multi_study(read_yaml(path), Path(path))


def _check_quadtank_values(values: dict[str, float]) -> None:
    for name, value in values.items():
        if name not in QUADTANK_NOMINAL:
            raise ConfigError(f"model.values.{name}: not a quadruple-tank parameter; they are "
                              f"{', '.join(QUADTANK_NOMINAL)}")
        if not 0 < value < (1 if name.startswith("gamma") else 1e3):
            raise ConfigError(f"model.values.{name} = {value!r}: must lie in (0, 1) for a valve ratio, in "
                              "(0, 1000) cm^2 for an outlet area")


def build_model(config: MultiModelConfig) -> LinearGreyBoxModel:
    """The study's model from its configuration; a bad keyword or value is a :class:`ConfigError`."""
    if config.kind == "quadtank":
        _check_quadtank_values(config.values)
    try:
        if config.kind == "cathode":
            return CathodeModel(**config.values)
        return quadruple_tank(config.values)
    except (TypeError, DoeMpcError) as exc:
        raise ConfigError(f"model.values = {config.values!r}: {exc}") from None
