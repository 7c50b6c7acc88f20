"""The schema of a validation study file (``kind: validation``), checked before anything is built.

A study of the cathode (``model:`` its keywords, or ``{kind: cathode, values: {...}}``) is a
:class:`ValidationConfig`: the polarization-curve benchmark, currents in A, times in s, ``sigma`` in Pa. A study of
any other model kind (``model: {kind: <name>, values: {...}}``, built in or registered with
:func:`~doe_mpc_cvx.models.registry.register_model`) is a :class:`ModelValidationConfig`: the parameters to identify,
a ``benchmark`` of random steps or a PRBS (:class:`~doe_mpc_cvx.studies.model_section.BenchmarkChoice`), the
model's units and time unit throughout.

Imports no controller, solver or plotting module, so that ``doe-mpc validate`` refuses a mistaken file at once;
the study itself is :mod:`~doe_mpc_cvx.studies.validation`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from ..errors import ConfigError
from ..maths.signals import MAX_SAMPLES
from .bounds import CrossFieldError, check_controller_size, integer, number
from .config import (
    BenchmarkConfig,
    ControllerConfig,
    Current,
    LimitsConfig,
    ModelConfig,
    ModelControllerConfig,
    PlantConfig,
    StudyName,
    check_experiment,
    split_model_section,
    validated,
)
from .model_section import BenchmarkChoice, Finite, LimitsChoice, MultiModelConfig, build_model, check_benchmark
from .multi_config import check_model_section
from .schema import Strict, one_line
from .studyfile import read_yaml


class PolarizationDesign(Strict):
    """The benchmark itself (its shape comes from the study's ``benchmark`` section)."""

    signal: Literal["polarization"]
    name: StudyName = "polarization"


Seed = integer(0, 2**32 - 1)
Hold = number(0.1, 1e5, "s")
Frequency = number(1e-6, 5.0, "Hz")  # 5 Hz: the Nyquist frequency of the 0.1 s samples


class DoeDesign(Strict):
    """A DOE MPC experiment for ``param`` with information weight ``q_I`` (other settings: ``controller``)."""

    signal: Literal["doe"]
    name: StudyName
    param: Literal["c", "V"]
    q_I: number(0.0, 1e9, "per kPa^2")


class _Levels(Strict):
    """A classic excitation (every design with levels) between the currents ``low < high`` (A), both within the
    study's input limits."""

    unit: ClassVar[str] = " A"
    low: Current = 50.0
    high: Current = 350.0

    @model_validator(mode="after")
    def _ordered(self) -> _Levels:
        if self.low is not None and self.high is not None and self.low >= self.high:
            raise CrossFieldError("low", self.low, f"must be below high = {self.high:g}{self.unit}")
        return self


class PrbsDesign(_Levels):
    signal: Literal["prbs"]
    name: StudyName = "prbs"
    low: Current = 100.0
    high: Current = 300.0
    bit_s: Hold = 4.0
    seed: Seed = 1


class AprbsDesign(_Levels):
    signal: Literal["aprbs"]
    name: StudyName = "aprbs"
    min_hold_s: Hold = 2.0
    max_hold_s: Hold = 10.0
    seed: Seed = 2


class MultisineDesign(_Levels):
    signal: Literal["multisine"]
    name: StudyName = "multisine"
    f_min_hz: Frequency = 0.01
    f_max_hz: Frequency = 0.1
    n_tones: integer(1, 1000, "tones") = 10


class ChirpDesign(_Levels):
    signal: Literal["chirp"]
    name: StudyName = "chirp"
    f0_hz: Frequency = 0.005
    f1_hz: Frequency = 0.2


Design = Annotated[
    PolarizationDesign | DoeDesign | PrbsDesign | AprbsDesign | MultisineDesign | ChirpDesign,
    Field(discriminator="signal"),
]


class BenchmarkDesign(Strict):
    """A registered model's benchmark experiment, the study's ``benchmark`` (random steps or a PRBS), which the
    other designs are compared with (the cathode's is ``polarization``)."""

    signal: Literal["benchmark"]
    name: StudyName = "benchmark"


#: A registered model's times (the model's time unit) and frequencies (per its time unit).
ModelTime = number(1e-9, 1e9, "(the model's time unit)")
ModelFrequency = number(1e-12, 1e12, "(per the model's time unit)")


class ModelDoeDesign(DoeDesign):
    """A DOE MPC experiment for ``param`` (one of the study's ``params``) with information weight ``q_I`` per
    output-scale unit^2 (other settings: ``controller``)."""

    param: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_.-]{0,63}$")
    q_I: number(0.0, 1e9, "per output-scale unit^2")


class _ModelLevels(Strict):
    """The levels of a registered model's excitation in its input unit (default: the input limits)."""

    unit: ClassVar[str] = ""
    low: Finite | None = None
    high: Finite | None = None


class ModelPrbsDesign(_ModelLevels, PrbsDesign):
    bit_s: ModelTime = 4.0


class ModelAprbsDesign(_ModelLevels, AprbsDesign):
    min_hold_s: ModelTime = 2.0
    max_hold_s: ModelTime = 10.0


class ModelMultisineDesign(_ModelLevels, MultisineDesign):
    f_min_hz: ModelFrequency = 0.01
    f_max_hz: ModelFrequency = 0.1


class ModelChirpDesign(_ModelLevels, ChirpDesign):
    f0_hz: ModelFrequency = 0.005
    f1_hz: ModelFrequency = 0.2


ModelDesign = Annotated[
    BenchmarkDesign | ModelDoeDesign | ModelPrbsDesign | ModelAprbsDesign | ModelMultisineDesign | ModelChirpDesign,
    Field(discriminator="signal"),
]


class MonteCarloConfig(Strict):
    """Noise realisations per experiment and how they run (see :func:`doe_mpc_cvx.analysis.identify.monte_carlo`).

    ``workers`` is the size of the study's one process pool, which runs the closed loops, the ceilings and the
    Monte Carlo chunks (default: the run's ``--jobs``; 1 runs everything in this process).
    """

    n_realisations: integer(2, 100_000, "realisations") = 200
    seed: Seed = 20230707
    guess_spread: number(0.0, 0.99) = 0.3
    chunk_size: integer(1, 100_000, "realisations") = 25
    workers: integer(1, 1024, "processes", optional=True) = None


class MismatchCase(Strict):
    """A DOE design of ``designs`` (by name) run on a plant whose parameters differ from the guess."""

    design: str
    plant: PlantConfig


class MismatchConfig(Strict):
    """Mismatch cases and the adaptive design's re-estimation period."""

    cases: tuple[MismatchCase, ...] = Field((), max_length=100)
    adaptive: bool = Field(True, strict=True)
    update_every_s: number(0.1, 1e5, "s") = 10.0


class ModelMismatchCase(MismatchCase):
    """A DOE design of ``designs`` run on a plant whose parameters (any of the registered model's) differ."""

    plant: dict[str, Finite] = Field(min_length=1, max_length=50)


class ModelMismatchConfig(MismatchConfig):
    """Mismatch cases of a registered model; ``update_every_s`` in its time unit."""

    cases: tuple[ModelMismatchCase, ...] = Field((), max_length=100)
    update_every_s: ModelTime = 10.0


class CeilingConfig(Strict):
    """Random admissible starts of the offline best design
    (:func:`doe_mpc_cvx.analysis.ceiling.information_ceiling`)."""

    n_random_starts: integer(0, 1000, "starts") = 2
    seed: Seed = 0


class _ValidationStudy(Strict):
    """What a validation study of every model has."""

    kind: Literal["validation"]
    study: StudyName
    description: str = ""
    monte_carlo: MonteCarloConfig = MonteCarloConfig()
    ceiling: CeilingConfig = CeilingConfig()


def _check_designs(designs: tuple[Any, ...], mismatch: MismatchConfig, benchmark: type, signal: str) -> None:
    """Unique design names, the benchmark among them, mismatch cases of DOE designs."""
    names = [d.name for d in designs]
    duplicate = next((n for n in names if names.count(n) > 1), None)
    if duplicate is not None:
        raise ValueError(f"design name {duplicate!r} is used twice; names must be unique")
    if not any(isinstance(d, benchmark) for d in designs):
        raise ValueError(f"designs must include the benchmark ({{signal: {signal}}}) to compare with")
    doe = {d.name for d in designs if isinstance(d, DoeDesign)}
    for case in mismatch.cases:
        if case.design not in doe:
            raise ValueError(f"mismatch case design {case.design!r} is not a doe design; these are: {sorted(doe)}")


class ValidationConfig(_ValidationStudy):
    """A validation study file (``kind: validation``) of the cathode."""

    model: ModelConfig = ModelConfig()
    benchmark: BenchmarkConfig = BenchmarkConfig()
    limits: LimitsConfig = LimitsConfig()
    controller: ControllerConfig = ControllerConfig()
    sigma: number(1e-3, 1e6, "Pa") = 100.0
    designs: tuple[Design, ...] = Field(max_length=100)
    mismatch: MismatchConfig = MismatchConfig()

    @model_validator(mode="after")
    def _consistent(self) -> ValidationConfig:
        check_experiment(self.model, self.benchmark, self.limits, self.controller)
        _check_controller_weight(self.controller.q_I)
        for i, design in enumerate(self.designs):
            if isinstance(design, _Levels) and not self.limits.u_min <= design.low < design.high <= self.limits.u_max:
                raise CrossFieldError(f"designs.{i}", f"low {design.low:g}, high {design.high:g}", (
                    f"the levels must lie within the input limits [{self.limits.u_min:g}, {self.limits.u_max:g}] A"))
        _check_designs(self.designs, self.mismatch, PolarizationDesign, "polarization")
        return self


def _check_controller_weight(q_I: float) -> None:
    if q_I != 0.0:
        raise CrossFieldError("controller.q_I", q_I, "a validation study weighs each DOE design itself: give q_I "
                              "under designs (signal: doe) and remove controller.q_I")


#: A noise standard deviation of a registered model's output (its arrays' units).
Noise = number(0.0, 1e300, low_open=True)


class ModelValidationConfig(_ValidationStudy):
    """A validation study file (``kind: validation``) of a registered model (``model: {kind: <name>, values}``).

    ``params`` (default all of the model's) are identified and each DOE design is for one of them; ``dt`` (default
    the model's ``ModelInfo.sample_time_s``), ``n_steps`` (default 600), the benchmark's and designs' times are in
    the model's time unit, levels and ``limits`` (default its ``ModelInfo`` limits) in its units, ``sigma`` (one
    standard deviation for every output or one per output) in the units of its output arrays, as
    :func:`~doe_mpc_cvx.analysis.identify.monte_carlo` takes it.
    """

    model: MultiModelConfig
    params: tuple[str, ...] | None = Field(None, min_length=1, max_length=50)
    dt: number(1e-6, 1e6, optional=True) = None
    n_steps: integer(1, MAX_SAMPLES, "samples", optional=True) = None
    benchmark: BenchmarkChoice = BenchmarkChoice(kind="random_steps")
    limits: LimitsChoice | None = None
    controller: ModelControllerConfig = ModelControllerConfig()
    sigma: Noise | tuple[Noise, ...]
    designs: tuple[ModelDesign, ...] = Field(max_length=100)
    mismatch: ModelMismatchConfig = ModelMismatchConfig()

    @model_validator(mode="after")
    def _consistent(self) -> ModelValidationConfig:
        _check_controller_weight(self.controller.q_I)
        _check_designs(self.designs, self.mismatch, BenchmarkDesign, "benchmark")
        return self


def check_model_validation(config: ModelValidationConfig) -> None:
    """What a registered model's study needs its model for: the parameters (``params``, each DOE design's
    ``param``, the mismatch plants' keys), one ``sigma`` per output, one input for the classic excitations, the
    benchmark and the controller's size. Raises :class:`ConfigError` (one line naming the key)."""
    model = build_model(config.model)
    kind, names = config.model.kind, tuple(model.param_names)
    op = model.operating_point()
    m, p = op.u0.size, op.y0.size
    for name in config.params or ():
        if name not in names:
            raise ConfigError(f"params: {name!r} is not a parameter of model {kind!r}; its parameters are "
                              f"{', '.join(names)}")
    params = config.params or names
    for i, design in enumerate(config.designs):
        if isinstance(design, DoeDesign) and design.param not in params:
            raise ConfigError(f"designs[{i}].param: {design.param!r} is not among the parameters identified "
                              f"(params: {', '.join(params)}); add it to params or design for one of them")
        if isinstance(design, _Levels) and m != 1:  # a classic excitation: one signal of one input
            raise ConfigError(f"designs[{i}].signal: a {design.signal} drives one input and model {kind!r} has {m}; "
                              "use doe designs and the benchmark (random_steps)")
    for i, case in enumerate(config.mismatch.cases):
        for key in case.plant:
            if key not in names:
                raise ConfigError(f"mismatch.cases[{i}].plant.{key}: not a parameter of model {kind!r}; its "
                                  f"parameters are {', '.join(names)}")
    if np.size(config.sigma) not in (1, p):
        raise ConfigError(f"sigma = {config.sigma!r}: give one standard deviation for every output or one per "
                          f"output (model {kind!r} has {p})")
    with one_line():
        check_benchmark(config.benchmark, m, cathode=False)
        check_controller_size(config.controller.horizon, m)


def load_validation_config(path: Path) -> ValidationConfig | ModelValidationConfig:
    """Read and validate a validation study file; raise :class:`ConfigError` with one line naming what to change."""
    return validation_from_dict(read_yaml(path), path)


def validation_from_dict(raw: Any, path: Path | str = "<config>") -> ValidationConfig | ModelValidationConfig:
    """Validate a parsed ``kind: validation`` mapping (the cathode's, or another model kind's); raise
    :class:`ConfigError` with one line."""
    path = Path(path)
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: the file must be a mapping with kind: validation, study and designs")
    tree, kind = split_model_section(raw, path, "")
    schema = ValidationConfig if kind in (None, "cathode") else ModelValidationConfig
    config = validated(schema, tree, path)
    if isinstance(config, ModelValidationConfig):
        check_model_section(raw.get("model"), config.model, path)
        with one_line(f"{path}: "):
            check_model_validation(config)
    return config
