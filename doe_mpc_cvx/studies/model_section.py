"""The model section the study kinds share, and building what it names (layer 6, the study kinds).

A study names its model as ``model: {kind: <name>, values: {...}}`` (:class:`MultiModelConfig`: ``cathode``,
``quadtank`` or a kind registered with :func:`~doe_mpc_cvx.models.registry.register_model`), optionally its
``limits`` in the model's own units (:class:`LimitsChoice`), a benchmark experiment (:class:`BenchmarkChoice`) and a
steps reference (:class:`ReferenceSteps`). This module holds those schema pieces and the one way to build what they
name: the model (:func:`build_model`), its limits (:func:`limits_for`), sample time (:func:`study_dt`), benchmark
input (:func:`benchmark_input`) and steps reference (:func:`reference_steps`). Every mistake is one
:class:`~doe_mpc_cvx.errors.ConfigError` or :class:`~doe_mpc_cvx.studies.bounds.CrossFieldError` line naming the key.

Imports no controller, solver or plotting module (``doe-mpc validate`` checks a file with it before cvxpy loads).
"""

from __future__ import annotations

from typing import Annotated, Literal, Protocol

import numpy as np
from pydantic import Field

from ..control.simulator import output_response
from ..errors import ConfigError, DoeMpcError
from ..maths.excitation import prbs
from ..maths.signals import hold_last, polarization_curve, random_steps
from ..models import CathodeModel, Limits, LinearGreyBoxModel, registry
from ..models.quadtank import NOMINAL as QUADTANK_NOMINAL
from .bounds import CrossFieldError, integer, number
from .schema import Strict

#: A model's value or a user model's limit: any finite number (the model itself refuses what it cannot take).
Finite = number(-1e300, 1e300)
ModelKind = Annotated[str, Field(strict=True, pattern=r"^[A-Za-z][A-Za-z0-9_.-]{0,63}$")]
#: The length of an excitation benchmark (random steps, PRBS) when the study gives no ``n_steps``.
EXCITATION_SAMPLES = 600


class MultiModelConfig(Strict):
    """``kind`` (``cathode``, ``quadtank`` or a kind registered with
    :func:`~doe_mpc_cvx.models.registry.register_model`) and the keywords of its factory (cathode: ``c, V, T,
    stoichiometry, n_cells, u0, p_atm`` in their physical ranges; quadtank: ``a1..a4, gamma1, gamma2``; a user
    model: its factory's parameters, refused where the model refuses them)."""

    kind: ModelKind = "cathode"
    values: dict[str, Finite] = Field({}, max_length=50)


class LimitsChoice(Strict):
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


class ReferenceSteps(Strict):
    """``reference: {steps: [[t, y_1, ..., y_p], ...]}``: each output level held from time ``t`` on (the operating
    point's before the first), in the model's time unit and output units (what tables show: ``y / output_scale``);
    a row of ``[t, y]`` sets every output to ``y``."""

    steps: tuple[tuple[Finite, ...], ...] = Field(min_length=1, max_length=100_000)


class BenchmarkChoice(Strict):
    """``polarization_curve`` (the cathode's), ``random_steps`` (APRBS within the input limits, a level held
    ``min_dwell_s`` to ``max_dwell_s``) or ``prbs`` (one input: a PRBS of ``bit_s`` bits between the input limits);
    the amplitude is halved until the open-loop outputs stay within their limits. Times in the model's time unit."""

    kind: Literal["polarization_curve", "random_steps", "prbs"] = "polarization_curve"
    seed: integer(0, 2**32 - 1) = 0
    min_dwell_s: number(1e-3, 1e5, "s") = 20.0
    max_dwell_s: number(1e-3, 1e5, "s") = 80.0
    bit_s: number(1e-3, 1e5, "s") = 20.0


class StudySetting(Protocol):
    """What the builders below read of a study's configuration (a ``multi`` study, a ``doe`` point of a registered
    model): its model, sample time, length, benchmark and limits."""

    model: MultiModelConfig
    dt: float | None
    n_steps: int | None
    benchmark: BenchmarkChoice
    limits: LimitsChoice | None


def check_quadtank_values(values: dict[str, float]) -> None:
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
        check_quadtank_values(config.values)
    if config.kind == "cathode":
        try:  # the cathode's keywords are checked by ModelConfig; its messages name no key of its own
            return CathodeModel(**config.values)
        except (TypeError, DoeMpcError) as exc:
            raise ConfigError(f"{where}.values = {config.values!r}: {exc}") from None
    return registry.build_model(config.kind, config.values, where)


def study_dt(config: StudySetting, model: LinearGreyBoxModel) -> float:
    """The study's sample time: ``dt`` or the model's ``ModelInfo.sample_time_s`` (in the model's time unit)."""
    dt = config.dt or getattr(getattr(model, "info", None), "sample_time_s", None)
    if dt is None:
        raise ConfigError(f"dt: model {config.model.kind!r} has no sample time (ModelInfo.sample_time_s); give dt")
    return float(dt)


def time_unit(model: LinearGreyBoxModel) -> str:
    """The model's time unit (``ModelInfo.time_unit``: ``s``, ``min`` or ``h``)."""
    return str(getattr(getattr(model, "info", None), "time_unit", "s"))


def limits_for(config: StudySetting, model: LinearGreyBoxModel) -> Limits:
    """The study's ``limits`` (checked against the model's channels) or the model's own."""
    if config.limits is None:
        return model.default_limits()  # type: ignore[attr-defined]
    op = model.operating_point()
    try:
        limits = config.limits.limits()
        limits.inputs(op.u0.size)
        limits.outputs(op.y0.size)
    except DoeMpcError as exc:
        raise ConfigError(f"limits: {exc}") from None
    return limits


def check_benchmark(bench: BenchmarkChoice, n_inputs: int, cathode: bool) -> None:
    """The benchmark's own consistency with the model (:class:`CrossFieldError` naming the key)."""
    if bench.min_dwell_s > bench.max_dwell_s:
        raise CrossFieldError("benchmark.min_dwell_s", bench.min_dwell_s,
                              f"must be at most benchmark.max_dwell_s = {bench.max_dwell_s:g}")
    if bench.kind == "prbs" and n_inputs != 1:
        raise CrossFieldError("benchmark.kind", bench.kind, f"a PRBS drives one input and this model has {n_inputs}; "
                              "use random_steps")
    if bench.kind == "polarization_curve" and not cathode:
        raise CrossFieldError("benchmark.kind", bench.kind, "the polarization curve is the cathode's benchmark; "
                              "use random_steps or prbs for this model")


def series(u: np.ndarray) -> np.ndarray:
    """An input sequence (N, m) as the maths take it: (N,) for one input."""
    return u if u.shape[1] > 1 else u[:, 0]


def benchmark_input(config: StudySetting, model: LinearGreyBoxModel, limits: Limits, dt: float) -> np.ndarray:
    """The benchmark's input (N, m), of the study's length (``n_steps``, default the polarization curve's or
    :data:`EXCITATION_SAMPLES`), within the limits (see :class:`BenchmarkChoice`)."""
    bench = config.benchmark
    if bench.kind == "polarization_curve":
        u = polarization_curve(model, dt=dt)[:, None]  # type: ignore[arg-type]
        return hold_last(u, config.n_steps or u.shape[0])
    op = model.operating_point()
    m, p = op.u0.size, op.y0.size
    u_min, u_max, rate = limits.inputs(m)
    y_min, y_max = limits.outputs(p)
    n = config.n_steps or EXCITATION_SAMPLES
    for shrink in 0.5 ** np.arange(8):  # largest amplitude whose open-loop response stays within the limits
        low, high = op.u0 - shrink * (op.u0 - u_min), op.u0 + shrink * (u_max - op.u0)
        if bench.kind == "prbs":
            u = prbs(n, float(op.u0[0]), limits, float(low[0]), float(high[0]), bench.bit_s, bench.seed, dt)[:, None]
        else:
            u = random_steps(n, low, high, bench.min_dwell_s, bench.max_dwell_s, rate, op.u0, bench.seed, dt=dt)
        y = np.asarray(output_response(model, series(u), dt)).reshape(n, -1)
        if np.all(y >= y_min) and np.all(y <= y_max):
            return u
    raise ConfigError(f"benchmark.{bench.kind}: no amplitude keeps the outputs within their limits")


def reference_steps(steps: ReferenceSteps, y0: np.ndarray, scale: np.ndarray, n: int, dt: float) -> np.ndarray:
    """A steps reference (N, p) in the arrays' units: each row ``[t, y...]`` (output units) held from ``t`` on."""
    p = y0.size
    rows = [np.asarray(row, dtype=float) for row in steps.steps]
    for i, row in enumerate(rows):
        if row.size not in (2, p + 1):
            raise ConfigError(f"reference.steps[{i}] = {row.tolist()}: give [t, y] or [t, y_1 .. y_{p}] (the model has "
                              f"{p} output{'s' * (p > 1)})")
    times = np.array([row[0] for row in rows])
    if np.any(np.diff(times) <= 0) or times[0] < 0:
        raise ConfigError(f"reference.steps: the times {times.tolist()} must be >= 0 and strictly increasing")
    levels = np.array([np.broadcast_to(row[1:], (p,)) for row in rows]) * scale
    t = (np.arange(n) + 1) * dt
    index = np.searchsorted(times, t + 1e-9, side="right") - 1
    return np.where((index >= 0)[:, None], levels[np.maximum(index, 0)], y0)


def reference_output(reference: object, model: LinearGreyBoxModel, u: np.ndarray, dt: float, preview: int = 0
                     ) -> np.ndarray:
    """A registered model's absolute output reference (N, p) for the N samples of the benchmark input ``u``: the
    model's response to it (``benchmark``), its operating point (``operating_point``) or a :class:`ReferenceSteps`
    (``preview`` samples longer, for the horizon's preview)."""
    op, n = model.operating_point(), u.shape[0]
    if isinstance(reference, ReferenceSteps):
        return reference_steps(reference, op.y0, np.asarray(model.output_scale, dtype=float), n + preview, dt)
    if reference == "benchmark":
        return np.asarray(output_response(model, u, dt)).reshape(n, -1)
    return np.tile(op.y0, (n, 1))


def output_bounds(model: LinearGreyBoxModel, limits: Limits) -> tuple[np.ndarray, np.ndarray]:
    """The output limits in output units (``y / output_scale``, what tables show), -inf/inf where not given."""
    scale = np.asarray(model.output_scale, dtype=float)  # type: ignore[attr-defined]
    low, high = limits.outputs(scale.size)
    return low / scale, high / scale


def steps_levels(steps: tuple[tuple[float, ...], ...], p: int) -> list[tuple[str, np.ndarray]]:
    """The levels of a steps reference (output units) with their keys, ``reference.steps[i] = [t, y...]``."""
    return [(f"reference.steps[{i}] = {list(row)}", np.broadcast_to(np.asarray(row[1:], dtype=float), (p,)))
            for i, row in enumerate(steps)]


def reference_levels(reference: object, start: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """The levels a ``multi`` or ``pareto`` reference holds (output units): a steps reference's, the operating
    point's (``start``); none for the benchmark's response, which its amplitude keeps within the limits."""
    if isinstance(reference, ReferenceSteps):
        return steps_levels(reference.steps, start.size)
    return [("reference = 'operating_point'", start)] if reference == "operating_point" else []


def check_levels(levels: list[tuple[str, np.ndarray]], model: LinearGreyBoxModel, limits: Limits) -> None:
    """Every reference level (key, levels in output units) within the output limits: the same bounds for every
    reference form and kind; one :class:`ConfigError` line naming the key otherwise."""
    low, high = output_bounds(model, limits)
    for key, level in levels:
        if np.any(level < low) or np.any(level > high):
            units = ", ".join(model.info.output_units) or "output units"  # type: ignore[attr-defined]
            bounds = ", ".join(f"[{a:g}, {b:g}]" for a, b in zip(low, high, strict=True))
            raise ConfigError(f"{key}: the reference {', '.join(f'{v:g}' for v in level)} lies outside the output "
                              f"limits {bounds} ({units}); give levels within them or widen limits.y_min/y_max")

