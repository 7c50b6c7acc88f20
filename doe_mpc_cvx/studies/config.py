"""YAML study configuration: schema, validation and expansion into runs.

A study file holds one base run (model, plant mismatch, benchmark, limits, reference, disturbance, controller),
a list of ``runs`` that each override part of it, and a ``sweep`` grid over dotted keys
(``controller.q_I: [..]``, ``disturbance: [null, {t: 70, amplitude: -50}]``). Every combination of a run and a grid
point is one experiment. Unknown keys are refused; every mistake is reported as one line naming the file, the
key path, the value and what is allowed (:class:`~doe_mpc_cvx.errors.ConfigError`).

The model is the cathode (its keywords, or ``model: {kind: cathode, values: {...}}``: a point is a
:class:`RunConfig`) or a registered kind (``model: {kind: <name>, values: {...}}``: a :class:`ModelRunConfig`, in
the model's own units; its sections come from :mod:`~doe_mpc_cvx.studies.model_section`, and what needs the model
built is checked by :func:`check_model_point` when the file is read).
"""

from __future__ import annotations

import copy
import hashlib
import io
import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, Self, TypeVar, get_args

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    Field,
    PrivateAttr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from ..control.penalty import RMinFactor
from ..control.settings import BACKENDS, DEFAULTS, Convexify
from ..errors import ConfigError, SignalError
from ..keys import digest
from ..maths.sensitivity import DEFAULT_DT
from ..maths.signals import MAX_SAMPLES, polarization_length
from ..models import CathodeModel, Limits, LinearGreyBoxModel
from ..models.cathode import CATHODE_RANGES
from ..models.registry import model_source_digest
from .bench_config import BenchConfig
from .bounds import MAX_POINTS, MAX_Q_I, CrossFieldError, check_controller_size, checked_number, integer, number
from .model_section import (
    EXCITATION_SAMPLES,
    BenchmarkChoice,
    Finite,
    LimitsChoice,
    MultiModelConfig,
    ReferenceSteps,
    build_model,
    check_benchmark,
    check_levels,
    limits_for,
    output_bounds,
    reference_steps,
    steps_levels,
    study_dt,
    time_unit,
)
from .schema import Strict, one_line
from .studyfile import read_capped, read_yaml

#: A current in the cathode's range (A).
Current = number(*CATHODE_RANGES["u0"])


class ModelConfig(Strict):
    """Keywords of :class:`~doe_mpc_cvx.models.CathodeModel` (its defaults), each in the physical range the model
    itself checks (:data:`~doe_mpc_cvx.models.cathode.CATHODE_RANGES`)."""

    c: number(*CATHODE_RANGES["c"]) = 4.665e-7
    V: number(*CATHODE_RANGES["V"]) = 0.01
    T: number(*CATHODE_RANGES["T"]) = 343.15
    stoichiometry: number(*CATHODE_RANGES["stoichiometry"]) = 2.0
    n_cells: integer(*CATHODE_RANGES["n_cells"]) = 96
    u0: Current = 50.0
    p_atm: number(*CATHODE_RANGES["p_atm"]) = 101325.0


class PlantConfig(Strict):
    """The true plant's parameters where they differ from the controller's guess (plant-model mismatch), in the
    model's ranges."""

    c: number(*CATHODE_RANGES["c"], optional=True) = None
    V: number(*CATHODE_RANGES["V"], optional=True) = None


class BenchmarkConfig(Strict):
    """Polarization-curve staircase: from ``u0`` up to ``high`` in ``step`` levels and back (the paper's Fig. 3).

    With the operating point it must give an experiment of at most :data:`~doe_mpc_cvx.maths.signals.MAX_SAMPLES`
    samples (checked with the model, see :func:`check_experiment`)."""

    high: number(0.0, 1e4, "A", low_open=True) = 350.0
    step: number(1e-3, 1e4, "A") = 50.0
    dwell_s: number(0.0, 1e5, "s") = 8.0
    rate_per_s: number(1e-3, 1e6, "A/s") = 10.0


Pressure = number(1e3, 1e7, "Pa")


class LimitsConfig(Strict):
    """Bench limits in absolute units: current (A, 0 to 10 kA), current rate (A/s, 1e-3 to 1e6), cathode pressure
    (Pa, 1 kPa to 10 MPa)."""

    u_min: Current = 0.0
    u_max: number(0.0, 1e4, "A", low_open=True) = 350.0
    du_dt_max: number(1e-3, 1e6, "A/s") = 10.0
    y_min: Pressure = 101325.0
    y_max: Pressure = 160000.0

    @model_validator(mode="after")
    def _ordered(self) -> LimitsConfig:
        if self.u_min >= self.u_max:
            raise ValueError(f"u_min = {self.u_min} must be below u_max = {self.u_max}")
        if self.y_min >= self.y_max:
            raise ValueError(f"y_min = {self.y_min} must be below y_max = {self.y_max}")
        return self


class DisturbanceConfig(Strict):
    """Input step unknown to the controller: ``amplitude`` A from ``t`` s on; ``t`` must lie inside the experiment
    and ``|amplitude|`` within the input range ``u_max - u_min`` (checked with the run, :func:`check_experiment`)."""

    t: number(0.0, 1e6, "s") = 70.0
    amplitude: number(-1e4, 1e4, "A") = -50.0


class ReferenceConfig(Strict):
    """Pressure reference: the benchmark's own pressure response (default), steps, or a CSV profile.

    ``kind`` may be left out: it is ``steps`` when ``steps`` is given, ``csv`` when ``path`` is given and
    ``benchmark`` otherwise. ``steps`` are ``[t_s, pressure_Pa]`` pairs, each pressure held from its time on (the
    operating-point pressure before the first); a CSV profile has the columns ``t_s,y_Pa`` and is interpolated
    linearly, held at its ends. A relative ``path`` is resolved against the study file's folder.
    """

    kind: Literal["benchmark", "steps", "csv"] = "benchmark"
    steps: tuple[tuple[number(0.0, 1e6, "s"), Pressure], ...] | None = None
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

    The file must be a regular file of at most :data:`MAX_PROFILE_BYTES`. Raises ``ValueError`` with a message
    naming the file and what to change, never quoting its content (pydantic turns it into a one-line error).
    """
    expected = f"a CSV file whose first line is the header {','.join(PROFILE_COLUMNS)} (time in s, pressure in Pa)"
    if not path.exists():
        raise ValueError(f"no such CSV file {path}; give {expected}, relative to the study file")
    try:
        text = read_capped(path, MAX_PROFILE_BYTES, expected).decode("utf-8")
    except ConfigError as exc:
        raise ValueError(str(exc)) from None
    except UnicodeDecodeError:
        raise ValueError(f"{path} is not UTF-8 text; give {expected}") from None
    import pandas as pd  # lazy: half a second of import, only for a reference profile file

    try:
        frame = pd.read_csv(io.StringIO(text))
    except (pd.errors.ParserError, pd.errors.EmptyDataError):
        raise ValueError(f"{path} is not a CSV table of two columns; give {expected}") from None
    if list(frame.columns) != list(PROFILE_COLUMNS):
        raise ValueError(f"{path} does not have exactly the columns {','.join(PROFILE_COLUMNS)}; give {expected}")
    values = frame.apply(pd.to_numeric, errors="coerce").to_numpy(dtype=float)
    if len(values) == 0 or not np.all(np.isfinite(values)):
        raise ValueError(f"{path}: every row needs finite numeric t_s and y_Pa, and there must be at least one row")
    t, y = values[:, 0], values[:, 1]
    if np.any(np.diff(t) <= 0) or np.any(y < 1e3) or np.any(y > 1e7):  # the bounds of reference.steps, limits.y_*
        raise ValueError(f"{path}: t_s must be strictly increasing and y_Pa an absolute pressure in [1e3, 1e7] Pa")
    return t, y


PROFILE_COLUMNS = ("t_s", "y_Pa")
#: Largest CSV reference profile read (bytes): about a million rows.
MAX_PROFILE_BYTES = 32_000_000


class RFactorConfig(Strict):
    """``r: {r_min_factor: f}``: the input-increment penalty as ``f`` times ``r_min`` (``f > 1``)."""

    r_min_factor: number(1.0, 1e6, low_open=True)


class RmseTarget(Strict):
    """``q_I: {max_rmse: e}``: the information weight that spends a tracking RMSE of ``e`` kPa.

    The weight is found by short closed-loop runs of the point's own experiment
    (:func:`~doe_mpc_cvx.tuning.information_weight_for_rmse`) until the RMSE lies in ``[(1 - tolerance) e, e]``;
    the summary's ``q_I`` column then holds the weight chosen.
    """

    max_rmse: number(1e-6, 1e3, "kPa")
    tolerance: number(0.01, 0.5, "(relative band below max_rmse)") = 0.1


#: Controller options added after the committed run ids: a point's digest leaves them out at their default, so that
#: adding an option keeps every run id and cache key.
LATER_OPTIONS = ("pulse_starts",)
#: The field types of the controller options that several study kinds take as they are (what each option means:
#: :class:`~doe_mpc_cvx.control.settings.ControllerSettings`); a kind whose range differs spells its own.
SolverName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_]{1,40}$")]
Backend = Literal[BACKENDS]
#: ``pulse_starts``: rise times, each in ``(0, 1e9]`` (the controller refuses one shorter than a sample).
PulseStarts = tuple[number(0.0, 1e9, "in the model's time unit", low_open=True), ...]
#: ``q_R`` of a registered model (the doe and multi kinds), per output-scale unit squared.
ScaledTrackingWeight = number(0.0, 1e6, "per output-scale unit^2")


class ControllerConfig(Strict):
    """:class:`~doe_mpc_cvx.control.controller.DoeMpc` settings, weights in kPa units: each option means what
    :class:`~doe_mpc_cvx.control.settings.ControllerSettings` says, with its default.

    ``r`` is ``auto``, a number (per A^2 of increment) or ``{r_min_factor: f}`` (``f`` times ``r_min``, ``f > 1``).
    ``q_I`` is a number or ``{max_rmse: e, tolerance: 0.1}`` (:class:`RmseTarget`: chosen per point by short runs).
    Each field's type states its range; the horizon must also fit the build-memory limit
    (:func:`~doe_mpc_cvx.studies.bounds.check_controller_size`), docs/configuration.md lists them all.
    """

    param: Literal["c", "V"] = "V"
    q_R: number(0.0, 1e6, "per kPa^2") = DEFAULTS["q_R"]
    q_I: float | RmseTarget = DEFAULTS["q_I"]
    r: Literal["auto"] | float | RFactorConfig = DEFAULTS["r"]
    horizon: integer(1, 2000, "samples") = DEFAULTS["horizon"]
    sigma: number(1.0, 1e6, "Pa") = 1000.0
    solver: SolverName = DEFAULTS["solver"]
    slack_penalty: number(1e-3, 1e9, "per kPa") = DEFAULTS["slack_penalty"]
    backend: Backend = DEFAULTS["backend"]
    convexify: Convexify = DEFAULTS["convexify"]
    iterations: integer(1, 50, "re-linearisations per step") = DEFAULTS["iterations"]
    reversal_starts: integer(0, 2000, "extra tangent starts per step") = DEFAULTS["reversal_starts"]
    pulse_starts: PulseStarts = DEFAULTS["pulse_starts"]

    @field_validator("r", mode="before")
    @classmethod
    def _r_spelling(cls, value: Any) -> Any:
        def plain(x: Any) -> bool:
            return isinstance(x, int | float) and not isinstance(x, bool)

        factor = isinstance(value, dict) and set(value) == {"r_min_factor"} and plain(value["r_min_factor"]) and (
            1.0 < value["r_min_factor"] <= 1e6)
        if (isinstance(value, str) and value == "auto") or factor:
            return value
        if plain(value) and 0.0 <= value <= 1e12:
            return float(value)
        raise ValueError("r must be auto, a finite number in [0, 1e12] (kPa^2 per A^2 of increment), or "
                         "{r_min_factor: f} with f in (1, 1e6]")

    @field_validator("q_I", mode="before")
    @classmethod
    def _information_weight_spelling(cls, value: Any) -> Any:
        if isinstance(value, dict):
            try:
                return RmseTarget.model_validate(value)
            except ValidationError as exc:
                first = exc.errors()[0]
                where = ".".join(str(part) for part in first["loc"])
                raise ValueError(f"q_I.{where}: {first['msg'].removeprefix('Value error, ')} (a mapping q_I is "
                                 "{max_rmse: e, tolerance: 0.1}, e the tracking RMSE in kPa)") from None
        try:
            return checked_number(value, 0.0, MAX_Q_I, "per kPa^2", low_open=False, optional=False)
        except ValueError as exc:
            raise ValueError(f"{exc}, or {{max_rmse: e}} with e the tracking RMSE in kPa the design may use") from None

    def penalty(self) -> float | Literal["auto"] | RMinFactor:
        """``r`` as :class:`~doe_mpc_cvx.control.controller.DoeMpc` takes it."""
        return RMinFactor(self.r.r_min_factor) if isinstance(self.r, RFactorConfig) else self.r


def check_experiment(model: ModelConfig, benchmark: BenchmarkConfig, limits: LimitsConfig,
                     controller: ControllerConfig, n_steps: int | None = None) -> int:
    """Cross-field checks of an experiment; its length in samples (``n_steps`` or the benchmark's).

    The operating point ``model.u0`` must lie within ``[limits.u_min, limits.u_max]`` and below ``benchmark.high``;
    the benchmark must have at most :data:`~doe_mpc_cvx.maths.signals.MAX_SAMPLES` samples; the controller's horizon
    must fit the build-memory limit. Raises :class:`~doe_mpc_cvx.studies.bounds.CrossFieldError` naming the key.
    """
    u0 = model.u0
    if not limits.u_min <= u0 <= limits.u_max:
        raise CrossFieldError("model.u0", u0, f"the operating point must lie within the input limits "
                              f"[{limits.u_min:g}, {limits.u_max:g}] A; change model.u0 or limits.u_min/u_max")
    if u0 >= benchmark.high:
        raise CrossFieldError("model.u0", u0, f"the operating point must lie below the benchmark's top level "
                           f"benchmark.high = {benchmark.high:g} A; lower model.u0 or raise benchmark.high")
    try:
        n_bench = polarization_length(u0, benchmark.high, benchmark.step, benchmark.dwell_s, benchmark.rate_per_s,
                                      DEFAULT_DT)
    except SignalError as exc:
        raise CrossFieldError("benchmark", benchmark.model_dump(), str(exc)) from None
    if n_bench > MAX_SAMPLES:
        raise CrossFieldError("benchmark", benchmark.model_dump(), (
            f"the polarization curve from u0 = {u0:g} A would have {n_bench:.4g} samples of {DEFAULT_DT:g} s, more "
            f"than {MAX_SAMPLES:,} ({MAX_SAMPLES * DEFAULT_DT / 3600:.1f} h); shorten dwell_s or raise step or "
            "rate_per_s"))
    check_controller_size(controller.horizon, 1)
    return n_steps or int(n_bench)


def check_in_experiment(disturbance: Any, steps: Any, n: int, dt: float, unit: str, span: float, cathode: bool
                        ) -> None:
    """The disturbance must start inside the experiment (``n`` samples of ``dt`` ``unit``) and its amplitude be at
    most the input range ``span``; so must a steps reference's first step (``steps``; later ones are never reached)."""
    if disturbance is not None and disturbance.t >= n * dt:
        raise CrossFieldError("disturbance.t", disturbance.t, f"must lie inside the experiment, [0, {n * dt:g}) "
                              f"{unit} ({n} samples of {dt:g} {unit}); move it earlier or lengthen n_steps")
    if disturbance is not None and abs(disturbance.amplitude) > span:
        named = f"limits.u_max - limits.u_min = {span:g} A" if cathode else f"u_max - u_min = {span:g}"
        raise CrossFieldError("disturbance.amplitude", disturbance.amplitude,
                              f"must be at most the input range {named} in magnitude")
    if steps is not None and steps[0][0] >= n * dt:
        key, value = ("reference.steps", steps[0][0]) if cathode else ("reference.steps[0]", list(steps[0]))
        raise CrossFieldError(key, value, f"the first step time must lie inside the experiment, [0, {n * dt:g}) "
                              f"{unit}; move it earlier or lengthen n_steps")


@lru_cache(maxsize=256)
def _steady_pressure(model: ModelConfig, plant: PlantConfig) -> float:
    cathode = CathodeModel(**model.model_dump()).with_parameters(**plant.model_dump(exclude_none=True))
    return float(cathode.operating_point().y0[0])


def check_plant_output(model: ModelConfig, plant: PlantConfig, limits: LimitsConfig) -> None:
    """The plant (the model where ``plant`` gives no value) must rest within the output limits at ``model.u0``: a
    plant whose steady pressure lies outside them is outside what the study can track (a 3.5e6 kPa RMSE)."""
    pressure = _steady_pressure(model, plant)
    if not limits.y_min <= pressure <= limits.y_max:
        own = plant == PlantConfig() or not limits.y_min <= _steady_pressure(model, PlantConfig()) <= limits.y_max
        raise CrossFieldError("model" if own else "plant", (model if own else plant).model_dump(exclude_none=True),
                              f"the {'model' if own else 'plant'}'s steady pressure at u0 = {model.u0:g} A is "
                              f"{pressure / 1e3:.4g} kPa, outside the output limits [{limits.y_min / 1e3:g}, "
                              f"{limits.y_max / 1e3:g}] kPa; give values that rest within them or widen limits.y_min/"
                              "y_max")


class _Point(Strict):
    """What every point of a ``doe`` study has, whatever its model: its run id, digest and values by dotted key."""

    #: Whether the point runs the cathode (the kPa columns, the polarization-curve benchmark).
    cathode: ClassVar[bool] = True
    _named: tuple[str, ...] = PrivateAttr(())  # swept keys the run id names (:meth:`named`), not in the digest

    def digest(self) -> str:
        """A short stable hash of the point, its cache key and the end of its run id (each kind of point says what
        it holds: :meth:`RunConfig.digest`, :meth:`ModelRunConfig.digest`)."""
        raise NotImplementedError

    def _hashed(self) -> dict[str, Any]:
        """The point as its digest sees it: the JSON dump without the :data:`LATER_OPTIONS` at their default."""
        data = self.model_dump(mode="json")
        ctrl = self.controller  # type: ignore[attr-defined]
        for name in LATER_OPTIONS:
            if getattr(ctrl, name) == type(ctrl).model_fields[name].default:
                del data["controller"][name]
        return data

    def named(self, keys: Sequence[str]) -> Self:
        """This point, its run id naming the swept ``keys`` as well (those :func:`id_keys` picks)."""
        copy = self.model_copy()
        copy._named = tuple(keys)
        return copy

    def run_id(self) -> str:
        """Readable, unique name: parameter, q_I, disturbance, the swept keys the id does not name otherwise
        (:func:`id_keys`, e.g. ``h20`` for ``controller.horizon``) and the digest, e.g. ``V_qI5e+04_none_1a2b3c4d``,
        ``V_qI500_none_h20_1a2b3c4d``."""
        ctrl = self.controller  # type: ignore[attr-defined]
        dist = "none" if self.disturbance is None else "step"  # type: ignore[attr-defined]
        weight = f"rmse{ctrl.q_I.max_rmse:g}" if isinstance(ctrl.q_I, RmseTarget) else f"{ctrl.q_I:g}"
        swept = "".join(f"{key_label(key)}{_id_slug(value_label(self.value_at(key)))}_" for key in self._named)
        return f"{_id_slug(str(ctrl.param))}_qI{weight}_{dist}_{swept}{self.digest()}"

    def value_at(self, dotted: str) -> Any:
        """The resolved value at a dotted key (``controller.q_I``), JSON-like (mappings, lists, None)."""
        node: Any = self.model_dump(mode="json")
        for part in dotted.split("."):
            node = node[part]
        return node


class RunConfig(_Point):
    """Everything one experiment of the cathode needs; a study's base and each of its runs resolve to one of these
    (or, for another model, to a :class:`ModelRunConfig`)."""

    model: ModelConfig = ModelConfig()
    plant: PlantConfig = PlantConfig()
    benchmark: BenchmarkConfig = BenchmarkConfig()
    limits: LimitsConfig = LimitsConfig()
    reference: ReferenceConfig = ReferenceConfig()
    disturbance: DisturbanceConfig | None = None
    controller: ControllerConfig = ControllerConfig()
    n_steps: integer(1, MAX_SAMPLES, "samples", optional=True) = None

    @model_validator(mode="after")
    def _consistent(self) -> RunConfig:
        n = check_experiment(self.model, self.benchmark, self.limits, self.controller, self.n_steps)
        check_in_experiment(self.disturbance, self.reference.steps, n, DEFAULT_DT, "s",
                            self.limits.u_max - self.limits.u_min, cathode=True)
        check_plant_output(self.model, self.plant, self.limits)
        return self

    def digest(self) -> str:
        """A short stable hash of the resolved configuration, the package version and :data:`CACHE_VERSION`."""
        data = self._hashed() | {"reference": self.reference.fingerprint()}
        return digest(data, 8)  # the one key scheme (doe_mpc_cvx.keys): the run ids of committed results


class ModelPlantConfig(Strict):
    """The true plant of a registered model: its factory's ``values`` where they differ from the guess's."""

    values: dict[str, Finite] = Field({}, max_length=50)


class ModelReferenceConfig(Strict):
    """Output reference of a registered model: ``{kind: benchmark}`` (the benchmark's own output response),
    ``{kind: operating_point}`` or ``{steps: [[t, y_1, ..., y_p], ...]}`` (:class:`ReferenceSteps`: the model's time
    unit and output units, each level held from ``t`` on); ``kind`` is ``steps`` when ``steps`` is given."""

    kind: Literal["benchmark", "operating_point", "steps"] = "benchmark"
    steps: tuple[tuple[Finite, ...], ...] | None = Field(None, min_length=1, max_length=100_000)

    @model_validator(mode="before")
    @classmethod
    def _infer_kind(cls, data: Any) -> Any:
        if isinstance(data, dict) and "kind" not in data and "steps" in data:
            data = {**data, "kind": "steps"}
        return data

    @model_validator(mode="after")
    def _consistent(self) -> ModelReferenceConfig:
        if (self.kind == "steps") != (self.steps is not None):
            raise ValueError("give steps: [[t, y], ...] with kind steps (or no kind), and no steps otherwise")
        return self


class ModelDisturbanceConfig(Strict):
    """Input step unknown to the controller, added to every input: ``amplitude`` in the input's unit from ``t`` on
    (the model's time unit); ``t`` inside the experiment, ``|amplitude|`` within the input range."""

    t: number(0.0, 1e300)
    amplitude: Finite


class ModelControllerConfig(ControllerConfig):
    """:class:`ControllerConfig` for a registered model: ``param`` any of the model's parameters (required), the
    weights per output-scale unit (``y / output_scale``), ``sigma`` in output units (default one output-scale
    unit per output)."""

    param: str | None = Field(None, pattern=r"^[A-Za-z_][A-Za-z0-9_.-]{0,63}$")
    q_R: ScaledTrackingWeight = DEFAULTS["q_R"]
    sigma: number(0.0, 1e300, low_open=True, optional=True) = None
    slack_penalty: number(1e-3, 1e9, "per output-scale unit") = DEFAULTS["slack_penalty"]


class ExcitationChoice(BenchmarkChoice):
    """A registered model's benchmark (:class:`BenchmarkChoice`): ``random_steps`` (the default, an APRBS) or
    ``prbs``; the polarization curve is the cathode's."""

    kind: Literal["random_steps", "prbs"] = "random_steps"


class ModelRunConfig(_Point):
    """One experiment of a registered model (``model: {kind, values}``, :class:`MultiModelConfig`): the same keys as
    :class:`RunConfig` in the model's own units and time unit, the benchmark an excitation
    (:class:`BenchmarkChoice`: ``random_steps`` or ``prbs``, :data:`EXCITATION_SAMPLES` long unless ``n_steps``),
    ``limits`` default the model's ``ModelInfo`` ones, ``dt`` default its sample time. Whatever needs the model
    built is checked by :func:`check_model_point`."""

    cathode: ClassVar[bool] = False
    model: MultiModelConfig
    plant: ModelPlantConfig = ModelPlantConfig()
    benchmark: ExcitationChoice = ExcitationChoice()
    limits: LimitsChoice | None = None
    reference: ModelReferenceConfig = ModelReferenceConfig()
    disturbance: ModelDisturbanceConfig | None = None
    controller: ModelControllerConfig = ModelControllerConfig()
    n_steps: integer(1, MAX_SAMPLES, "samples", optional=True) = None
    dt: number(1e-6, 1e6, optional=True) = None

    def digest(self) -> str:
        """A short stable hash of the resolved configuration and of the code that registered the model's kind
        (:func:`~doe_mpc_cvx.models.registry.model_source_digest`: editing the ``--models`` file gives new keys)."""
        data = self._hashed()
        source = model_source_digest(self.model.kind)
        return digest(data if source is None else data | {"model_source": source}, 8)


#: A point of a ``doe`` study: the cathode's or a registered model's.
Point = RunConfig | ModelRunConfig


@dataclass(frozen=True)
class ModelParts:
    """What a registered model's point is built on: the controller's model, the plant, the sample time (the model's
    time unit) and the limits (the model's units)."""

    model: LinearGreyBoxModel
    plant: LinearGreyBoxModel
    dt: float
    limits: Limits


def model_parts(point: ModelRunConfig) -> ModelParts:
    """Build a registered model's point's model and plant (its factory at ``model.values``, then with
    ``plant.values`` over them), sample time and limits; a mistake is one :class:`ConfigError` line naming the
    key (relative to the point)."""
    model = build_model(point.model)
    plant = model if not point.plant.values else build_model(
        point.model.model_copy(update={"values": point.model.values | point.plant.values}), "plant")
    return ModelParts(model, plant, study_dt(point, model), limits_for(point, model))


def check_model_point(point: ModelRunConfig) -> None:
    """What a registered model's point needs the model for: its values, the designed parameter, the limits'
    channels, the benchmark, the controller's size, the disturbance inside the experiment and the reference within
    the output limits. Raises :class:`ConfigError` (one line naming the key, relative to the point)."""
    parts = model_parts(point)
    model, kind = parts.model, point.model.kind
    names = tuple(model.param_names)
    param = point.controller.param
    if param is None:
        raise ConfigError(f"controller.param: missing; give the parameter to design for, one of the parameters of "
                          f"model {kind!r}: {', '.join(names)}")
    if param not in names:
        raise ConfigError(f"controller.param = {param!r}: not a parameter of model {kind!r}; its parameters are "
                          f"{', '.join(names)}")
    op = model.operating_point()
    m, p = op.u0.size, op.y0.size
    n, dt, unit = point.n_steps or EXCITATION_SAMPLES, parts.dt, time_unit(model)
    u_min, u_max, _ = parts.limits.inputs(m)
    steps, span = point.reference.steps, float(np.max(u_max - u_min))
    scale = np.asarray(model.output_scale, dtype=float)  # type: ignore[attr-defined]
    with one_line():
        check_benchmark(point.benchmark, m, cathode=False)
        check_controller_size(point.controller.horizon, m)
        check_in_experiment(point.disturbance, None, n, dt, unit, span, cathode=False)
        if steps is not None:
            reference_steps(ReferenceSteps(steps=steps), op.y0, scale, 1, dt)  # the rows' sizes and times
            check_in_experiment(None, steps, n, dt, unit, span, cathode=False)
    levels: list[tuple[str, np.ndarray]] = []  # (key, levels in output units) that must lie within the limits
    if point.reference.kind == "operating_point":
        levels = [("reference.kind = 'operating_point'", op.y0 / scale)]
    elif steps is not None:  # the benchmark's response is kept within the limits by its amplitude
        levels = steps_levels(steps, p)
    check_levels(levels, model, parts.limits)
    low, high = output_bounds(model, parts.limits)
    for key, rest in (("model.values", model), ("plant.values", parts.plant)):  # a plant resting outside them
        y0 = rest.operating_point().y0 / scale  # runs far outside them; a start given as x0 is no rest
        if getattr(rest, "steady_state", True) and (np.any(y0 < low) or np.any(y0 > high)):
            bounds = ", ".join(f"[{a:g}, {b:g}]" for a, b in zip(low, high, strict=True))
            raise ConfigError(f"{key}: the {key.split('.')[0]}'s steady output {', '.join(f'{v:g}' for v in y0)} "
                              f"lies outside the output limits {bounds}; give values that rest within them or widen "
                              "limits.y_min/y_max")


#: Swept keys a run id already names (parameter, q_I, disturbance) or, for the committed studies' run ids to stay
#: the same, does not name: ``controller.r`` (the sweeps of experiments/ name it in the summary's ``r`` column,
#: their figures' legends and titles).
UNNAMED_SWEEP_KEYS = ("controller.param", "controller.q_I", "disturbance", "controller.r")
#: Short names of swept keys in run ids; any other key is named by its last part without underscores.
KEY_LABELS = {"controller.horizon": "h", "controller.q_R": "qR", "controller.sigma": "sigma",
              "controller.slack_penalty": "slack", "controller.convexify": "", "controller.backend": "",
              "controller.iterations": "it", "controller.reversal_starts": "starts", "n_steps": "n"}


def id_keys(sweep_keys: Sequence[str]) -> tuple[str, ...]:
    """The swept keys a run id names besides parameter, q_I and disturbance (all but :data:`UNNAMED_SWEEP_KEYS`)."""
    return tuple(key for key in sweep_keys if key not in UNNAMED_SWEEP_KEYS)


def key_label(key: str) -> str:
    """A swept key's short name in run ids: ``h`` for ``controller.horizon``, ``qR`` for ``controller.q_R``."""
    return KEY_LABELS.get(key, key.rsplit(".", 1)[-1].replace("_", ""))


def _id_slug(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "+-." else "-" for ch in text)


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


class OutputsConfig(Strict):
    """What a study writes besides ``summary.csv`` and ``summary.md``.

    ``figures``: ``runs`` (each run in the Fig. 2 layout), ``paper`` (``fig2_<disturbance>.png``), ``benchmark``
    (``fig3_benchmark.png``), ``pareto``, ``heatmap`` and ``best`` (per parameter and disturbance).
    ``best_max_rmse_kpa``: the best run is the largest gain among runs that track within this RMSE (default: any).
    """

    timeseries: bool = Field(True, strict=True)
    figures: tuple[FigureName, ...] = FIGURES
    best_max_rmse_kpa: number(0.0, 1e4, "kPa", low_open=True, optional=True) = None


def _plain_name(name: str) -> str:
    if set(name) == {"."}:
        raise ValueError("must be a plain folder name, not made of dots only ('.' and '..' are refused)")
    return name


#: A study's name, the folder ``<out>/<study>/`` of its results: letters, digits, ``_ . -``, not ``.`` or ``..``.
StudyName = Annotated[str, Field(strict=True, min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.-]+$"),
                      AfterValidator(_plain_name)]

STUDY_KEYS = {"study", "kind", "description", "runs", "sweep", "outputs"}


class StudyConfig(Strict):
    """A validated study: its name, the base run and every expanded experiment (runs x sweep grid) in ``runs``."""

    study: StudyName
    kind: Literal["doe"] = "doe"
    description: str = ""
    base: Point
    runs: tuple[Point, ...]
    sweep_keys: tuple[str, ...] = ()
    outputs: OutputsConfig = OutputsConfig()
    source: Path | None = None
    bench: BenchConfig | None = None

    @property
    def cathode(self) -> bool:
        """Whether the study runs the cathode (every point does, or none)."""
        return self.base.cathode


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


#: The tags of a schema's tagged unions (a key's value of one form or another): not keys, so not in a key path.
UNION_TAGS = ("list of weights", "RMSE targets")


def one_line_error(path: Path, where: str, error: ValidationError, root: type[BaseModel]) -> ConfigError:
    """One line naming the file, the key path, the value and what is allowed, for a pydantic error."""
    first = error.errors()[0]
    parts = [p for p in first["loc"] if not str(p).startswith("function-") and p not in UNION_TAGS]
    key = ".".join(str(p) for p in (where, *parts) if p != "")
    value = first.get("input")
    # whole sections are too long to repeat, and a missing key's input is its parent section
    shown = f" = {value!r}" if len(repr(value)) <= 60 and first["type"] != "missing" else ""
    message = first["msg"].removeprefix("Value error, ")
    problem = (first.get("ctx") or {}).get("error")
    if isinstance(problem, CrossFieldError):  # a cross-field check: name the key it is about, not the section
        key = ".".join(p for p in (key, problem.key) if p)
        shown, message = f" = {problem.value!r}" if len(repr(problem.value)) <= 60 else "", problem.message
    elif first["type"] == "extra_forbidden":
        parent = _submodel(root, parts[:-1])
        allowed = sorted(parent.model_fields) if parent is not None else []
        if parent is not None and issubclass(parent, _Point) and not where:
            allowed = sorted({*allowed, *STUDY_KEYS})
        shown, message = "", "unknown key" + (f"; allowed: {', '.join(allowed)}" if allowed else "")
    return ConfigError(f"{path}: {key or '(top level)'}{shown}: {message}")


def load_study(path: str | Path) -> StudyConfig:
    """Read and validate a DOE study file; raise :class:`ConfigError` with one line naming what to change."""
    return study_from_dict(read_yaml(path), path)


_M = TypeVar("_M", bound=BaseModel)


def validated(schema: type[_M], tree: Any, path: Path, where: str = "", **context: Any) -> _M:
    """``schema.model_validate(tree, context=...)``, a pydantic error as one line (:func:`one_line_error`)."""
    try:
        return schema.model_validate(tree, context=context or None)
    except ValidationError as exc:
        raise one_line_error(path, where, exc, schema) from None


def _same_kind(override: dict[str, Any], path: Path, where: str, kind: str | None) -> dict[str, Any]:
    """A run's override in the form :func:`split_model_section` gives; a run that names another model kind than the
    study's is one line (a study's points share their model, its table's columns and figures)."""
    override, named = split_model_section(override, path, where)
    if named is not None and named != (kind or "cathode"):
        raise ConfigError(f"{path}: {where}model.kind = {named!r}: every point of a doe study runs the study's model "
                          f"({kind or 'cathode'}); study another model in its own file")
    return override


def _check_model_point(point: ModelRunConfig, base: ModelRunConfig, path: Path, run: str, swept: tuple[str, ...],
                       checked: dict[str, None]) -> None:
    """:func:`check_model_point` once per distinct model setting of a study's points (``checked``: what passed);
    an error names the ``run`` it comes from (``runs[1]``, none for the base) or ``sweep`` for a swept key."""
    key = point.model_dump_json(exclude={"controller"}) + repr((point.controller.param, point.controller.horizon))
    if key in checked:
        return
    try:
        if point.model.kind != base.model.kind:
            raise ConfigError(f"model.kind = {point.model.kind!r}: every point of a doe study runs the study's model "
                              f"({base.model.kind}); study another model in its own file")
        check_model_point(point)
    except ConfigError as exc:
        text = str(exc)
        where = "sweep" if any(text.startswith(name) for name in swept) else run
        raise ConfigError(f"{path}: {where + '.' if where else ''}{text}") from None
    checked[key] = None


def _sweep_grid(raw: Any, path: Path, n_runs: int) -> dict[str, list[Any]]:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: sweep = {_short(raw)}: map dotted keys to lists of values, e.g. "
                          "controller.q_I: [0, 1]")
    for key, values in raw.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{path}: sweep.{key} = {_short(values)}: give a non-empty list of values")
    sizes = [n_runs, *(len(values) for values in raw.values())]
    points = int(np.prod(sizes, dtype=float))
    if points > MAX_POINTS:
        raise ConfigError(f"{path}: sweep: {' x '.join(map(str, sizes))} (runs x sweep values) = {points:,} points; a "
                          f"study runs at most {MAX_POINTS:,}: coarsen the grid or split it into several study files")
    return raw


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def split_model_section(tree: dict[str, Any], path: Path, where: str) -> tuple[dict[str, Any], str | None]:
    """``tree`` with a ``model: {kind: cathode, values: {...}}`` section in the cathode's own form (its keywords),
    another kind's section as it is, and the kind it names (None where it names none: the cathode's keywords)."""
    model = tree.get("model")
    if not isinstance(model, dict) or "kind" not in model:
        return tree, None
    if set(model) - {"kind", "values"}:
        extra = sorted(set(model) - {"kind", "values"})[0]
        raise ConfigError(f"{path}: {where}model.{extra}: unknown key; with model.kind give only kind and values")
    kind, values = model["kind"], model.get("values") or {}
    if kind != "cathode":
        return tree, kind
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: {where}model.values = {_short(values)}: give a mapping of the cathode's "
                          "keywords (c, V, T, stoichiometry, n_cells, u0, p_atm)")
    return {**tree, "model": values}, "cathode"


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
    base_raw, kind = split_model_section(base_raw, path, "")
    point_type: type[RunConfig | ModelRunConfig] = RunConfig if kind in (None, "cathode") else ModelRunConfig
    base = validated(point_type, base_raw, path, base_dir=path.parent)
    runs_raw = raw.get("runs") or [{}]
    if not isinstance(runs_raw, list) or not all(isinstance(r, dict) for r in runs_raw):
        raise ConfigError(
            f"{path}: runs must be a list of mappings that override the base, e.g. - controller: {{q_I: 1}}"
        )
    runs_raw = [_same_kind(r, path, f"runs[{i}].", kind) for i, r in enumerate(runs_raw)]
    sweep = _sweep_grid(raw.get("sweep"), path, len(runs_raw))
    points: list[RunConfig | ModelRunConfig] = []
    checked: dict[str, None] = {}
    for i, override in enumerate(runs_raw):
        run = validated(point_type, _deep_merge(base_raw, override), path, f"runs[{i}]", base_dir=path.parent)
        for combo in itertools.product(*sweep.values()):
            tree = run.model_dump(mode="python")
            for key, value in zip(sweep, combo, strict=True):
                try:
                    tree = _set_dotted(tree, key, value)
                except KeyError:
                    raise ConfigError(f"{path}: sweep.{key}: not a key of the run configuration") from None
            point = validated(point_type, tree, path, "sweep", base_dir=path.parent).named(id_keys(tuple(sweep)))
            if isinstance(point, ModelRunConfig):
                _check_model_point(point, base, path, f"runs[{i}]" if raw.get("runs") else "", tuple(sweep),
                                   checked)
            points.append(point)
    return validated(StudyConfig, {"study": raw["study"], "kind": raw.get("kind", "doe"),
                                   "description": raw.get("description", ""), "base": base, "runs": tuple(points),
                                   "sweep_keys": tuple(sweep), "outputs": raw.get("outputs") or {}, "source": path},
                     path)
