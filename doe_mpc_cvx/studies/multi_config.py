"""The schema of a several-parameter study file (``kind: multi``) and its model, checked before anything is built.

Imports no controller, solver or plotting module, so that ``doe-mpc validate`` refuses a mistaken file at once;
the study itself is :mod:`~doe_mpc_cvx.studies.multi`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, ValidationError

from ..errors import ConfigError, DoeMpcError
from ..maths.signals import MAX_SAMPLES, polarization_length
from ..models import CathodeModel, Limits, LinearGreyBoxModel, registry
from ..models.quadtank import N_INPUTS as QUADTANK_INPUTS
from ..models.quadtank import NOMINAL as QUADTANK_NOMINAL
from ..models.quadtank import TANK_HEIGHT_CM, steady_levels
from ..models.quadtank import V0 as QUADTANK_V0
from .bounds import MAX_POINTS, CrossFieldError, check_controller_size, integer, number
from .config import ModelConfig, StudyName, one_line_error
from .schema import _Strict
from .studyfile import read_yaml

#: A model's value or a user model's limit: any finite number (the model itself refuses what it cannot take).
Finite = number(-1e300, 1e300)
ModelKind = Annotated[str, Field(strict=True, pattern=r"^[A-Za-z][A-Za-z0-9_.-]{0,63}$")]


class MultiModelConfig(_Strict):
    """``kind`` (``cathode``, ``quadtank`` or a kind registered with
    :func:`~doe_mpc_cvx.models.registry.register_model`) and the keywords of its factory (cathode: ``c, V, T,
    stoichiometry, n_cells, u0, p_atm`` in their physical ranges; quadtank: ``a1..a4, gamma1, gamma2``; a user
    model: its factory's parameters, refused where the model refuses them)."""

    kind: ModelKind = "cathode"
    values: dict[str, Finite] = Field({}, max_length=50)


class LimitsChoice(_Strict):
    """Limits in the model's own units (the arrays' units), replacing its ``ModelInfo`` limits: one value for every
    channel or one per channel; ``y_min``, ``y_max`` optional (soft)."""

    u_min: Finite | tuple[Finite, ...]
    u_max: Finite | tuple[Finite, ...]
    du_dt_max: Finite | tuple[Finite, ...]
    y_min: Finite | tuple[Finite, ...] | None = None
    y_max: Finite | tuple[Finite, ...] | None = None

    def limits(self) -> Limits:
        """These limits as :class:`~doe_mpc_cvx.models.Limits` (a ``ModelError`` if inconsistent)."""
        return Limits(**self.model_dump())


class ReferenceSteps(_Strict):
    """``reference: {steps: [[t, y_1, ..., y_p], ...]}``: each output level held from time ``t`` on (the operating
    point's before the first), in the model's time unit and output units (what tables show: ``y / output_scale``);
    a row of ``[t, y]`` sets every output to ``y``."""

    steps: tuple[tuple[Finite, ...], ...] = Field(min_length=1, max_length=100_000)


class BenchmarkChoice(_Strict):
    """``polarization_curve`` (the cathode's), ``random_steps`` (APRBS within the input limits, a level held
    ``min_dwell_s`` to ``max_dwell_s``) or ``prbs`` (one input: a PRBS of ``bit_s`` bits between the input limits);
    the amplitude is halved until the open-loop outputs stay within their limits. Times in the model's time unit."""

    kind: Literal["polarization_curve", "random_steps", "prbs"] = "polarization_curve"
    seed: integer(0, 2**32 - 1) = 0
    min_dwell_s: number(1e-3, 1e5, "s") = 20.0
    max_dwell_s: number(1e-3, 1e5, "s") = 80.0
    bit_s: number(1e-3, 1e5, "s") = 20.0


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
    try:
        config = MultiStudyConfig.model_validate(raw)
    except ValidationError as exc:
        raise one_line_error(path, "", exc, MultiStudyConfig) from None
    check_model_section(raw.get("model"), config.model, path)
    try:
        param_names, n_inputs, cathode = _model_outline(config.model)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    for where, names in (("params", config.params), *((f"runs[{i}].params", run.params or ())
                                                       for i, run in enumerate(config.runs))):
        for name in names:
            if name not in param_names:
                raise ConfigError(f"{path}: {where}: {name!r} is not a parameter of model {config.model.kind!r}; "
                                  f"its parameters are {', '.join(param_names)}")
    try:
        _check_sizes(config, n_inputs, cathode)
    except CrossFieldError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return config


def check_model_section(raw: Any, model: MultiModelConfig, path: Path, where: str = "model") -> None:
    """The built-in models' own ranges: the cathode's keywords as in a doe study (:class:`ModelConfig`), the
    quadruple tank's values; a user model's values are checked by building it."""
    if model.kind == "cathode":
        try:
            ModelConfig.model_validate(raw["values"] if model.values else {})
        except ValidationError as exc:
            raise one_line_error(path, f"{where}.values", exc, ModelConfig) from None
    elif model.kind == "quadtank":
        try:
            _check_quadtank_values(model.values)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None


def _model_outline(config: MultiModelConfig) -> tuple[tuple[str, ...], int, CathodeModel | None]:
    """What the schema checks of the study's model: its parameter names, its number of inputs and, for the cathode,
    the model. The quadruple tank is not built (its steady state needs scipy's root finder): its values are
    checked and its steady state, which exists for every value in range (:mod:`~doe_mpc_cvx.models.quadtank`), is
    checked to lie within the tanks. A user model is built (its factory refuses what it cannot take)."""
    if config.kind != "quadtank":
        model = build_model(config)
        cathode = model if isinstance(model, CathodeModel) else None
        return tuple(model.param_names), model.operating_point().u0.size, cathode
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
    if bench.kind == "prbs" and n_inputs != 1:
        raise CrossFieldError("benchmark.kind", bench.kind, f"a PRBS drives one input and this model has {n_inputs}; "
                              "use random_steps")
    if bench.kind == "polarization_curve":
        if cathode is None:
            raise CrossFieldError("benchmark.kind", bench.kind, "the polarization curve is the cathode's benchmark; "
                                  "use random_steps or prbs for this model")
        dt = config.dt or cathode.info.sample_time_s
        n = polarization_length(cathode.u0, 350.0, 50.0, 8.0, 10.0, dt)
        if n > MAX_SAMPLES:
            raise CrossFieldError("dt", dt, f"the polarization curve would have {n:.4g} samples of {dt:g}"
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


def build_model(config: MultiModelConfig, where: str = "model") -> LinearGreyBoxModel:
    """The study's model from its configuration (:func:`~doe_mpc_cvx.models.registry.build_model`: the registered
    kind's factory at ``values``); a bad keyword or value is a :class:`ConfigError` naming ``model.values.<key>``."""
    if config.kind == "quadtank":
        _check_quadtank_values(config.values)
    if config.kind == "cathode":
        try:  # the cathode's keywords are checked by ModelConfig; its messages name no key of its own
            return CathodeModel(**config.values)
        except (TypeError, DoeMpcError) as exc:
            raise ConfigError(f"{where}.values = {config.values!r}: {exc}") from None
    return registry.build_model(config.kind, config.values, where)
