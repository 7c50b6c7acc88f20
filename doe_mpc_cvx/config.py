"""YAML study configuration: schema, validation and expansion into runs.

A study file holds one base run (model, plant mismatch, benchmark, limits, reference, disturbance, controller),
a list of ``runs`` that each override part of it, and a ``sweep`` grid over dotted keys
(``controller.q_I: [..]``, ``disturbance: [null, {t: 70, amplitude: -50}]``). Every combination of a run and a grid
point is one experiment. Unknown keys are refused; every mistake is reported as one line naming the file, the
key path, the value and what is allowed (:class:`~doe_mpc_cvx.errors.ConfigError`).
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, PositiveInt, ValidationError, model_validator

from .errors import ConfigError


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ModelConfig(_Strict):
    """Keywords of :class:`~doe_mpc_cvx.models.CathodeModel` (DESIGN.md section 2 defaults)."""

    c: PositiveFloat = 4.665e-7
    V: PositiveFloat = 0.01
    T: PositiveFloat = 343.15
    stoichiometry: PositiveFloat = 2.0
    n_cells: PositiveInt = 96
    u0: float = Field(50.0, ge=0.0)
    p_atm: PositiveFloat = 101325.0


class PlantConfig(_Strict):
    """The true plant's parameters where they differ from the controller's guess (plant-model mismatch)."""

    c: PositiveFloat | None = None
    V: PositiveFloat | None = None


class BenchmarkConfig(_Strict):
    """Polarization-curve staircase: from ``u0`` up to ``high`` in ``step`` levels and back (DESIGN.md section 6)."""

    high: PositiveFloat = 350.0
    step: PositiveFloat = 50.0
    dwell_s: float = Field(8.0, ge=0.0)
    rate_per_s: PositiveFloat = 10.0


class LimitsConfig(_Strict):
    """Bench limits in absolute units: current (A), current rate (A/s), cathode pressure (Pa)."""

    u_min: float = Field(0.0, ge=0.0)
    u_max: PositiveFloat = 350.0
    du_dt_max: PositiveFloat = 10.0
    y_min: PositiveFloat = 101325.0
    y_max: PositiveFloat = 160000.0

    @model_validator(mode="after")
    def _ordered(self) -> LimitsConfig:
        if self.u_min >= self.u_max:
            raise ValueError(f"u_min = {self.u_min} must be below u_max = {self.u_max}")
        if self.y_min >= self.y_max:
            raise ValueError(f"y_min = {self.y_min} must be below y_max = {self.y_max}")
        return self


class DisturbanceConfig(_Strict):
    """Input step unknown to the controller: ``amplitude`` A from ``t`` s on."""

    t: float = Field(70.0, ge=0.0)
    amplitude: float = -50.0


class ReferenceConfig(_Strict):
    """Pressure reference: the benchmark's own pressure response (default)."""

    kind: Literal["benchmark"] = "benchmark"


class ControllerConfig(_Strict):
    """:class:`~doe_mpc_cvx.mpc.DoeMpc` settings; weights in kPa units (DESIGN.md section 5)."""

    param: Literal["c", "V"] = "V"
    q_R: float = Field(1.0, ge=0.0)
    q_I: float = Field(0.0, ge=0.0)
    r: Literal["auto"] | PositiveFloat = "auto"
    horizon: int = Field(50, ge=1, le=2000)
    sigma: PositiveFloat = 1000.0
    solver: str = "CLARABEL"
    slack_penalty: PositiveFloat = 1e4
    backend: Literal["cvxpy", "daqp"] = "daqp"  # the fast path: same moves as cvxpy to 1e-6, ~100x faster


class RunConfig(_Strict):
    """Everything one experiment needs; a study's base and each of its runs resolve to one of these."""

    model: ModelConfig = ModelConfig()
    plant: PlantConfig = PlantConfig()
    benchmark: BenchmarkConfig = BenchmarkConfig()
    limits: LimitsConfig = LimitsConfig()
    reference: ReferenceConfig = ReferenceConfig()
    disturbance: DisturbanceConfig | None = None
    controller: ControllerConfig = ControllerConfig()
    n_steps: PositiveInt | None = None

    def digest(self) -> str:
        """A short stable hash of the resolved configuration (cache key and run-id suffix)."""
        text = json.dumps(self.model_dump(mode="json"), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:8]

    def run_id(self) -> str:
        """Readable, unique name: parameter, q_I, disturbance and the digest, e.g. ``V_qI5e+04_none_1a2b3c4d``."""
        ctrl = self.controller
        dist = "none" if self.disturbance is None else "step"
        return f"{ctrl.param}_qI{ctrl.q_I:g}_{dist}_{self.digest()}"


STUDY_KEYS = {"study", "description", "runs", "sweep"}


class StudyConfig(_Strict):
    """A validated study: its name, the base run and every expanded experiment (runs x sweep grid) in ``runs``."""

    study: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = ""
    base: RunConfig
    runs: tuple[RunConfig, ...]
    sweep_keys: tuple[str, ...] = ()


def _deep_merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _set_dotted(tree: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    out = copy.deepcopy(tree)
    node = out
    *parents, leaf = dotted.split(".")
    for part in parents:
        child = node.get(part)
        if child is None:
            child = {}
        if not isinstance(child, dict):
            raise KeyError(dotted)
        node[part] = child
        node = child
    node[leaf] = value
    return out


def _one_line(path: Path, where: str, error: ValidationError) -> ConfigError:
    first = error.errors()[0]
    loc = ".".join(str(p) for p in first["loc"] if not str(p).startswith("function-after"))
    key = ".".join(p for p in (where, loc) if p)
    value = first.get("input")
    shown = "" if isinstance(value, dict) else f" = {value!r}"
    message = first["msg"].removeprefix("Value error, ")
    return ConfigError(f"{path}: {key or '(top level)'}{shown}: {message}")


def load_study(path: str | Path) -> StudyConfig:
    """Read and validate a study file; raise :class:`ConfigError` with one line naming what to change."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file; give the path of a study YAML file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be read ({exc.strerror})") from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{path}: YAML syntax error{where}: {problem}") from None
    return study_from_dict(raw, path)


def study_from_dict(raw: Any, path: str | Path = "<config>") -> StudyConfig:
    """Validate a parsed study mapping and expand its runs and sweep (see module docstring)."""
    path = Path(path)
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: the file must be a mapping with at least the key 'study'")
    if "study" not in raw:
        raise ConfigError(f"{path}: missing key 'study' (the study's name, used for results/<study>/)")
    base_raw = {k: v for k, v in raw.items() if k not in STUDY_KEYS}
    try:
        base = RunConfig.model_validate(base_raw)
    except ValidationError as exc:
        raise _one_line(path, "", exc) from None
    runs_raw = raw.get("runs") or [{}]
    if not isinstance(runs_raw, list) or not all(isinstance(r, dict) for r in runs_raw):
        raise ConfigError(
            f"{path}: runs must be a list of mappings that override the base, e.g. - controller: {{q_I: 1}}"
        )
    sweep_raw = raw.get("sweep") or {}
    if not isinstance(sweep_raw, dict):
        raise ConfigError(f"{path}: sweep must map dotted keys to lists of values, e.g. controller.q_I: [0, 1]")
    for key, values in sweep_raw.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{path}: sweep.{key} = {values!r}: give a non-empty list of values")
    points: list[RunConfig] = []
    for i, override in enumerate(runs_raw):
        try:
            run = RunConfig.model_validate(_deep_merge(base_raw, override))
        except ValidationError as exc:
            raise _one_line(path, f"runs[{i}]", exc) from None
        for combo in itertools.product(*sweep_raw.values()):
            tree = run.model_dump(mode="python")
            for key, value in zip(sweep_raw, combo, strict=True):
                try:
                    tree = _set_dotted(tree, key, value)
                except KeyError:
                    raise ConfigError(f"{path}: sweep.{key}: not a key of the run configuration") from None
            try:
                points.append(RunConfig.model_validate(tree))
            except ValidationError as exc:
                raise _one_line(path, "sweep", exc) from None
    try:
        return StudyConfig(
            study=raw["study"],
            description=str(raw.get("description", "")),
            base=base,
            runs=tuple(points),
            sweep_keys=tuple(sweep_raw),
        )
    except ValidationError as exc:
        raise _one_line(path, "", exc) from None
