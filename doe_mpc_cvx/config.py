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
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import pandas as pd
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PositiveFloat,
    PositiveInt,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from . import __version__
from .errors import ConfigError
from .mpc import RMinFactor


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
    """Pressure reference: the benchmark's own pressure response (default), steps, or a CSV profile.

    ``kind`` may be left out: it is ``steps`` when ``steps`` is given, ``csv`` when ``path`` is given and
    ``benchmark`` otherwise. ``steps`` are ``[t_s, pressure_Pa]`` pairs, each pressure held from its time on (the
    operating-point pressure before the first); a CSV profile has the columns ``t_s,y_Pa`` and is interpolated
    linearly, held at its ends. A relative ``path`` is resolved against the study file's folder.
    """

    kind: Literal["benchmark", "steps", "csv"] = "benchmark"
    steps: tuple[tuple[float, PositiveFloat], ...] | None = None
    path: Path | None = None

    @model_validator(mode="before")
    @classmethod
    def _infer_kind(cls, data: Any) -> Any:
        if isinstance(data, dict) and "kind" not in data:
            kind = "steps" if "steps" in data else "csv" if "path" in data else "benchmark"
            data = {**data, "kind": kind}
        return data

    @field_validator("path")
    @classmethod
    def _resolve(cls, path: Path | None, info: ValidationInfo) -> Path | None:
        if path is None:
            return None
        base = Path((info.context or {}).get("base_dir", "."))
        path = (base / path.expanduser()).resolve()
        read_profile(path)
        return path

    @model_validator(mode="after")
    def _consistent(self) -> ReferenceConfig:
        given = {"steps": self.steps is not None, "csv": self.path is not None}
        if self.kind == "benchmark" and any(given.values()):
            raise ValueError("kind benchmark takes neither steps nor path")
        if self.kind == "steps":
            if not self.steps or given["csv"]:
                raise ValueError("kind steps needs a non-empty list of [t_s, pressure_Pa] pairs and no path")
            times = [t for t, _ in self.steps]
            if any(b <= a for a, b in itertools.pairwise(times)) or times[0] < 0:
                raise ValueError(f"step times {times} must be >= 0 and strictly increasing")
        if self.kind == "csv" and (not given["csv"] or given["steps"]):
            raise ValueError("kind csv needs a path to a CSV file with columns t_s,y_Pa and no steps")
        return self

    def fingerprint(self) -> dict[str, Any]:
        """The reference as hashed into a run's digest: a CSV profile by its content, not its location."""
        data = self.model_dump(mode="json")
        if self.path is not None:
            data["path"] = hashlib.sha256(self.path.read_bytes()).hexdigest()
        return data


def read_profile(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a CSV pressure profile with columns ``t_s,y_Pa`` (strictly increasing times, positive pressures).

    Raises ``ValueError`` with a message saying what to change (pydantic turns it into a one-line error).
    """
    if not path.is_file():
        raise ValueError(f"no such CSV file {path}; give a file with columns t_s,y_Pa (relative to the study file)")
    try:
        frame = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} is not a readable CSV file ({str(exc).splitlines()[0]})") from None
    if list(frame.columns) != list(PROFILE_COLUMNS):
        raise ValueError(f"{path} has columns {list(frame.columns)}; it needs exactly {list(PROFILE_COLUMNS)}")
    values = frame.apply(pd.to_numeric, errors="coerce").to_numpy(dtype=float)
    if len(values) == 0 or not np.all(np.isfinite(values)):
        raise ValueError(f"{path}: every row needs numeric t_s and y_Pa, and there must be at least one row")
    t, y = values[:, 0], values[:, 1]
    if np.any(np.diff(t) <= 0) or np.any(y <= 0):
        raise ValueError(f"{path}: t_s must be strictly increasing and y_Pa positive (absolute pressure)")
    return t, y


PROFILE_COLUMNS = ("t_s", "y_Pa")


class RFactorConfig(_Strict):
    """``r: {r_min_factor: f}``: the input-increment penalty as ``f`` times ``r_min`` (``f > 1``)."""

    r_min_factor: float = Field(gt=1.0)


class ControllerConfig(_Strict):
    """:class:`~doe_mpc_cvx.mpc.DoeMpc` settings; weights in kPa units (DESIGN.md section 5).

    ``r`` is ``auto`` (just above ``r_min``), a positive number (refused at run time if not above ``r_min``) or
    ``{r_min_factor: f}`` (``f`` times ``r_min``, ``f > 1``).
    """

    param: Literal["c", "V"] = "V"
    q_R: float = Field(1.0, ge=0.0)
    q_I: float = Field(0.0, ge=0.0)
    r: Literal["auto"] | PositiveFloat | RFactorConfig = "auto"
    horizon: int = Field(50, ge=1, le=2000)
    sigma: PositiveFloat = 1000.0
    solver: str = "CLARABEL"
    slack_penalty: PositiveFloat = 1e4
    backend: Literal["cvxpy", "daqp"] = "daqp"  # the fast path: same moves as cvxpy to 1e-6, ~100x faster

    @field_validator("r", mode="before")
    @classmethod
    def _r_spelling(cls, value: Any) -> Any:
        def positive_number(x: Any, floor: float) -> bool:
            return isinstance(x, int | float) and not isinstance(x, bool) and x > floor

        factor = isinstance(value, dict) and set(value) == {"r_min_factor"} and positive_number(
            value["r_min_factor"], 1.0)
        if value == "auto" or positive_number(value, 0.0) or factor:
            return value
        raise ValueError("r must be auto, a positive number, or {r_min_factor: f} with f > 1")

    def penalty(self) -> float | Literal["auto"] | RMinFactor:
        """``r`` as :class:`~doe_mpc_cvx.mpc.DoeMpc` takes it."""
        return RMinFactor(self.r.r_min_factor) if isinstance(self.r, RFactorConfig) else self.r


#: Bump when a code change alters the numbers of a run with the same configuration: cached points are keyed by
#: ``(CACHE_VERSION, package version, resolved configuration)`` and are recomputed after a bump.
CACHE_VERSION = 3  # 3: FFT responses and the exact chain-LP ceiling (validation numbers moved by <= 4e-6)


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
        """A short stable hash of the resolved configuration, the package version and :data:`CACHE_VERSION`."""
        data = self.model_dump(mode="json") | {"reference": self.reference.fingerprint()}
        payload = {"cache_version": CACHE_VERSION, "package": __version__, "config": data}
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:8]

    def run_id(self) -> str:
        """Readable, unique name: parameter, q_I, disturbance and the digest, e.g. ``V_qI5e+04_none_1a2b3c4d``."""
        ctrl = self.controller
        dist = "none" if self.disturbance is None else "step"
        return f"{ctrl.param}_qI{ctrl.q_I:g}_{dist}_{self.digest()}"

    def value_at(self, dotted: str) -> Any:
        """The resolved value at a dotted key (``controller.q_I``), JSON-like (mappings, lists, None)."""
        node: Any = self.model_dump(mode="json")
        for part in dotted.split("."):
            node = node[part]
        return node


def value_label(value: Any) -> str:
    """A short label of a configuration value for tables and figures: ``none``, ``r_min_factor=1.5``, ``auto``."""
    if value is None:
        return "none"
    if isinstance(value, dict):
        return ",".join(f"{k}={value_label(v)}" for k, v in value.items())
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


FigureName = Literal["runs", "paper", "benchmark", "pareto", "heatmap", "best"]
FIGURES: tuple[FigureName, ...] = get_args(FigureName)


class OutputsConfig(_Strict):
    """What a study writes besides ``summary.csv`` and ``summary.md``.

    ``figures``: ``runs`` (each run in the Fig. 2 layout), ``paper`` (``fig2_<disturbance>.png``), ``benchmark``
    (``fig3_benchmark.png``), ``pareto``, ``heatmap`` and ``best`` (per parameter and disturbance).
    ``best_max_rmse_kpa``: the best run is the largest gain among runs that track within this RMSE (default: any).
    """

    timeseries: bool = True
    figures: tuple[FigureName, ...] = FIGURES
    best_max_rmse_kpa: PositiveFloat | None = None


STUDY_KEYS = {"study", "kind", "description", "runs", "sweep", "outputs", "seed"}


class StudyConfig(_Strict):
    """A validated study: its name, the base run and every expanded experiment (runs x sweep grid) in ``runs``.

    ``seed`` is the study's random seed; no step of a DOE study draws random numbers today (model, plant,
    disturbance and solver are deterministic), so it is recorded but changes no number.
    """

    study: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    kind: Literal["doe"] = "doe"
    description: str = ""
    base: RunConfig
    runs: tuple[RunConfig, ...]
    sweep_keys: tuple[str, ...] = ()
    outputs: OutputsConfig = OutputsConfig()
    seed: int = Field(0, ge=0)
    source: Path | None = None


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


def _submodel(model: type[BaseModel], loc: Sequence[Any]) -> type[BaseModel] | None:
    """The schema class at a location inside ``model`` (through optional and union fields), or None."""
    for part in loc:
        field = model.model_fields.get(str(part))
        if field is None:
            return None
        pending, found = [field.annotation], None
        while pending and found is None:
            kind = pending.pop()
            if isinstance(kind, type) and issubclass(kind, BaseModel):
                found = kind
            pending.extend(get_args(kind))
        if found is None:
            return None
        model = found
    return model


def one_line_error(path: Path, where: str, error: ValidationError, root: type[BaseModel]) -> ConfigError:
    """One line naming the file, the key path, the value and what is allowed, for a pydantic error."""
    first = error.errors()[0]
    parts = [p for p in first["loc"] if not str(p).startswith("function-")]
    key = ".".join(str(p) for p in (where, *parts) if p != "")
    value = first.get("input")
    shown = f" = {value!r}" if len(repr(value)) <= 60 else ""  # whole sections are too long to repeat
    message = first["msg"].removeprefix("Value error, ")
    if first["type"] == "extra_forbidden":
        parent = _submodel(root, parts[:-1])
        allowed = sorted(parent.model_fields) if parent is not None else []
        if parent is RunConfig and not where:
            allowed = sorted({*allowed, *STUDY_KEYS})
        shown, message = "", "unknown key" + (f"; allowed: {', '.join(allowed)}" if allowed else "")
    return ConfigError(f"{path}: {key or '(top level)'}{shown}: {message}")


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a study file into a mapping; raise :class:`ConfigError` (one line) if it is missing or not YAML."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file; give the path of a study YAML file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot be read ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{path}: YAML syntax error{where}: {problem}") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: the file must be a mapping with at least the key 'study'")
    return raw


def load_study(path: str | Path) -> StudyConfig:
    """Read and validate a DOE study file; raise :class:`ConfigError` with one line naming what to change."""
    return study_from_dict(read_yaml(path), path)


def _validate_run(tree: dict[str, Any], path: Path, where: str) -> RunConfig:
    try:
        return RunConfig.model_validate(tree, context={"base_dir": path.parent})
    except ValidationError as exc:
        raise one_line_error(path, where, exc, RunConfig) from None


def _sweep_grid(raw: Any, path: Path) -> dict[str, list[Any]]:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: sweep = {raw!r}: map dotted keys to lists of values, e.g. controller.q_I: [0, 1]")
    for key, values in raw.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{path}: sweep.{key} = {values!r}: give a non-empty list of values")
    return raw


def study_from_dict(raw: Any, path: str | Path = "<config>") -> StudyConfig:
    """Validate a parsed study mapping and expand its runs and sweep (see module docstring).

    Parameters
    ----------
    raw
        The parsed YAML mapping.
    path
        The study file: named in every error, and relative CSV reference paths are resolved against its folder.
    """
    path = Path(path)
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: the file must be a mapping with at least the key 'study'")
    if "study" not in raw:
        raise ConfigError(f"{path}: missing key 'study' (the study's name, used for results/<study>/)")
    base_raw = {k: v for k, v in raw.items() if k not in STUDY_KEYS}
    base = _validate_run(base_raw, path, "")
    runs_raw = raw.get("runs") or [{}]
    if not isinstance(runs_raw, list) or not all(isinstance(r, dict) for r in runs_raw):
        raise ConfigError(
            f"{path}: runs must be a list of mappings that override the base, e.g. - controller: {{q_I: 1}}"
        )
    sweep = _sweep_grid(raw.get("sweep"), path)
    points: list[RunConfig] = []
    for i, override in enumerate(runs_raw):
        run = _validate_run(_deep_merge(base_raw, override), path, f"runs[{i}]")
        for combo in itertools.product(*sweep.values()):
            tree = run.model_dump(mode="python")
            for key, value in zip(sweep, combo, strict=True):
                try:
                    tree = _set_dotted(tree, key, value)
                except KeyError:
                    raise ConfigError(f"{path}: sweep.{key}: not a key of the run configuration") from None
            points.append(_validate_run(tree, path, "sweep"))
    try:
        return StudyConfig(
            study=raw["study"],
            kind=raw.get("kind", "doe"),
            description=str(raw.get("description", "")),
            base=base,
            runs=tuple(points),
            sweep_keys=tuple(sweep),
            outputs=raw.get("outputs") or {},
            seed=raw.get("seed", 0),
            source=path,
        )
    except ValidationError as exc:
        raise one_line_error(path, "", exc, StudyConfig) from None
