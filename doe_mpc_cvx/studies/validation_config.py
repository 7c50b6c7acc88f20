"""The schema of a validation study file (``kind: validation``), checked before anything is built.

Imports no controller, solver or plotting module, so that ``doe-mpc validate`` refuses a mistaken file at once;
the study itself is :mod:`~doe_mpc_cvx.studies.validation`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, model_validator

from ..errors import ConfigError
from .bounds import CrossFieldError, integer, number
from .config import (
    BenchmarkConfig,
    ControllerConfig,
    Current,
    LimitsConfig,
    ModelConfig,
    PlantConfig,
    StudyName,
    cathode_section,
    check_experiment,
    one_line_error,
)
from .schema import _Strict
from .studyfile import read_yaml


class PolarizationDesign(_Strict):
    """The benchmark itself (its shape comes from the study's ``benchmark`` section)."""

    signal: Literal["polarization"]
    name: StudyName = "polarization"


Seed = integer(0, 2**32 - 1)
Hold = number(0.1, 1e5, "s")
Frequency = number(1e-6, 5.0, "Hz")  # 5 Hz: the Nyquist frequency of the 0.1 s samples


class DoeDesign(_Strict):
    """A DOE MPC experiment for ``param`` with information weight ``q_I`` (other settings: ``controller``)."""

    signal: Literal["doe"]
    name: StudyName
    param: Literal["c", "V"]
    q_I: number(0.0, 1e9, "per kPa^2")


class _Levels(_Strict):
    """A classic excitation between the currents ``low < high`` (A), both within the study's input limits."""

    low: Current = 50.0
    high: Current = 350.0

    @model_validator(mode="after")
    def _ordered(self) -> _Levels:
        if self.low >= self.high:
            raise CrossFieldError("low", self.low, f"must be below high = {self.high:g} A")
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


class MonteCarloConfig(_Strict):
    """Noise realisations per experiment and how they run (see :func:`doe_mpc_cvx.analysis.identify.monte_carlo`).

    ``workers`` is the size of the study's one process pool, which runs the closed loops, the ceilings and the
    Monte Carlo chunks (default: the run's ``--jobs``; 1 runs everything in this process).
    """

    n_realisations: integer(2, 100_000, "realisations") = 200
    seed: Seed = 20230707
    guess_spread: number(0.0, 0.99) = 0.3
    chunk_size: integer(1, 100_000, "realisations") = 25
    workers: integer(1, 1024, "processes", optional=True) = None


class MismatchCase(_Strict):
    """A DOE design of ``designs`` (by name) run on a plant whose parameters differ from the guess."""

    design: str
    plant: PlantConfig


class MismatchConfig(_Strict):
    """Mismatch cases and the adaptive design's re-estimation period."""

    cases: tuple[MismatchCase, ...] = Field((), max_length=100)
    adaptive: bool = Field(True, strict=True)
    update_every_s: number(0.1, 1e5, "s") = 10.0


class CeilingConfig(_Strict):
    """Random admissible starts of the offline best design
    (:func:`doe_mpc_cvx.analysis.ceiling.information_ceiling`)."""

    n_random_starts: integer(0, 1000, "starts") = 2
    seed: Seed = 0


class ValidationConfig(_Strict):
    """A validation study file (``kind: validation``)."""

    kind: Literal["validation"]
    study: StudyName
    description: str = ""
    model: ModelConfig = ModelConfig()
    benchmark: BenchmarkConfig = BenchmarkConfig()
    limits: LimitsConfig = LimitsConfig()
    controller: ControllerConfig = ControllerConfig()
    sigma: number(1e-3, 1e6, "Pa") = 100.0
    monte_carlo: MonteCarloConfig = MonteCarloConfig()
    designs: tuple[Design, ...] = Field(max_length=100)
    mismatch: MismatchConfig = MismatchConfig()
    ceiling: CeilingConfig = CeilingConfig()

    @model_validator(mode="after")
    def _consistent(self) -> ValidationConfig:
        check_experiment(self.model, self.benchmark, self.limits, self.controller)
        if self.controller.q_I != 0.0:
            raise CrossFieldError("controller.q_I", self.controller.q_I, "a validation study weighs each DOE design "
                                  "itself: give q_I under designs (kind: doe_mpc) and remove controller.q_I")
        for i, design in enumerate(self.designs):
            if isinstance(design, _Levels) and not self.limits.u_min <= design.low < design.high <= self.limits.u_max:
                raise CrossFieldError(f"designs.{i}", f"low {design.low:g}, high {design.high:g}", (
                    f"the levels must lie within the input limits [{self.limits.u_min:g}, {self.limits.u_max:g}] A"))
        names = [d.name for d in self.designs]
        duplicate = next((n for n in names if names.count(n) > 1), None)
        if duplicate is not None:
            raise ValueError(f"design name {duplicate!r} is used twice; names must be unique")
        if not any(isinstance(d, PolarizationDesign) for d in self.designs):
            raise ValueError("designs must include the benchmark ({signal: polarization}) to compare with")
        doe = {d.name for d in self.designs if isinstance(d, DoeDesign)}
        for case in self.mismatch.cases:
            if case.design not in doe:
                raise ValueError(f"mismatch case design {case.design!r} is not a doe design; these are: {sorted(doe)}")
        return self


def load_validation_config(path: Path) -> ValidationConfig:
    """Read and validate a validation study file; raise :class:`ConfigError` with one line naming what to change."""
    return validation_from_dict(read_yaml(path), path)


def validation_from_dict(raw: Any, path: Path | str = "<config>") -> ValidationConfig:
    """Validate a parsed ``kind: validation`` mapping; raise :class:`ConfigError` with one line."""
    path = Path(path)
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: the file must be a mapping with kind: validation, study and designs")
    raw = cathode_section(raw, path, "")
    try:
        return ValidationConfig.model_validate(raw)
    except ValidationError as exc:
        raise one_line_error(path, "", exc, ValidationConfig) from None
