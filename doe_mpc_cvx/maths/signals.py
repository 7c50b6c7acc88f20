"""Benchmark and classic excitation signals (paper section 3, Fig. 3).

Signals are absolute input sequences, one value per sample of ``dt`` seconds; value ``u_k`` is held over
``[k dt, (k+1) dt)`` and the experiment starts at the model's steady operating point ``u0``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import SignalError
from ..models import CathodeModel
from .sensitivity import sample_time

#: Longest signal built (samples): 27.8 hours at the default 0.1 s sample time.
MAX_SAMPLES = 1_000_000


def hold_last(u: np.ndarray, n: int) -> np.ndarray:
    """A signal (N',) or (N', m) cut to ``n`` samples, or held at its last value up to ``n``."""
    return np.concatenate([u, np.repeat(u[-1:], max(0, n - u.shape[0]), axis=0)])[:n]


def _ramp_samples(start: float, levels: np.ndarray, max_step: float) -> np.ndarray:
    """Samples of each ramp to a level at ``max_step`` per sample: ``ceil(|step| / max_step)``."""
    steps = np.abs(np.diff(np.concatenate([[start], levels])))
    return np.ceil(steps / max_step - 1e-9)


def staircase_length(start: float, levels: Sequence[float], dwell_s: float, rate_per_s: float,
                     dt: float) -> float:
    """Number of samples :func:`staircase` gives, computed without building the signal (a float: it may be huge)."""
    with np.errstate(over="ignore"):
        ramps = _ramp_samples(float(start), np.asarray(levels, dtype=float), rate_per_s * dt)
        return float(np.sum(ramps)) + len(levels) * float(np.round(dwell_s / dt))


def staircase(
    start: float,
    levels: Sequence[float],
    dwell_s: float,
    rate_per_s: float,
    dt: float,
) -> np.ndarray:
    """Ramp from ``start`` to each level in turn at ``rate_per_s``, then hold it for ``dwell_s``.

    Each ramp takes ``ceil(|step| / (rate dt))`` samples of equal increments, so the rate limit holds exactly.
    A signal longer than :data:`MAX_SAMPLES` is refused (:class:`~doe_mpc_cvx.errors.SignalError`) before it
    is built.
    """
    if not np.all(np.isfinite([start, *levels, dwell_s, rate_per_s, dt])) or rate_per_s <= 0 or dwell_s < 0 or dt <= 0:
        raise SignalError(f"staircase needs finite levels, rate_per_s > 0, dwell_s >= 0 and dt > 0 (got "
                          f"rate_per_s={rate_per_s}, dwell_s={dwell_s}, dt={dt})")
    if len(levels) == 0:
        raise SignalError("staircase needs at least one level")
    n = staircase_length(start, levels, dwell_s, rate_per_s, dt)
    if not n <= MAX_SAMPLES:
        raise SignalError(f"the staircase would have {n:.4g} samples of {dt:g} s, more than {MAX_SAMPLES:,}; "
                          "shorten dwell_s, raise rate_per_s or use fewer levels")
    ramps = _ramp_samples(float(start), np.asarray(levels, dtype=float), rate_per_s * dt).astype(int)
    dwell = round(dwell_s / dt)
    pieces: list[np.ndarray] = []
    previous = float(start)
    for level, n_ramp in zip(levels, ramps, strict=True):
        if n_ramp:
            pieces.append(np.linspace(previous, level, n_ramp + 1)[1:])
        pieces.append(np.full(dwell, float(level)))
        previous = float(level)
    return np.concatenate(pieces)


def polarization_levels(low: float, high: float, step: float) -> list[float]:
    """The polarization curve's levels: ``low + step, low + 2 step, ...`` up to ``high`` (always the last level
    up, also when ``high - low < step``), then the same down to ``low``.

    Raises :class:`~doe_mpc_cvx.errors.SignalError` unless ``step > 0``, ``low < high`` (all finite) and the curve
    has at most :data:`MAX_SAMPLES` levels.
    """
    if not np.all(np.isfinite([low, high, step])) or step <= 0 or high <= low:
        raise SignalError(f"polarization curve needs a finite step > 0 and high > u0 (got step={step}, high={high}, "
                          f"u0={low}); raise high above the operating point u0 or lower u0")
    n_up = (high - low) / step
    if n_up > MAX_SAMPLES:
        raise SignalError(f"polarization curve from u0 = {low:g} to high = {high:g} in steps of {step:g} would have "
                          f"{n_up:.3g} levels, more than {MAX_SAMPLES:,} samples; raise step")
    up = list(np.arange(low + step, high + 1e-9, step))
    if not up or not np.isclose(up[-1], high):
        up.append(high)
    return [*up, *up[-2::-1], low]


def polarization_length(low: float, high: float, step: float, dwell_s: float, rate_per_s: float,
                        dt: float) -> float:
    """Number of samples of :func:`polarization_curve` from ``low`` (its ``u0``), computed without building it."""
    return staircase_length(low, polarization_levels(low, high, step), dwell_s, rate_per_s, dt)


def polarization_curve(
    model: CathodeModel | None = None,
    high: float = 350.0,
    step: float = 50.0,
    dwell_s: float = 8.0,
    rate_per_s: float = 10.0,
    dt: float | None = None,
) -> np.ndarray:
    """Polarization-curve staircase over the operating range (the paper's Fig. 3).

    From the operating point ``u0`` up to ``high`` in ``step`` levels and back down to ``u0``, each level held
    ``dwell_s`` after a ramp at ``rate_per_s``. Defaults: 50 A to 350 A in 50 A levels and back, 8 s dwell,
    10 A/s, i.e. 12 levels, 156 s, 1560 samples. An operating point within one step of ``high`` gives the levels
    ``high, u0``. Raises :class:`~doe_mpc_cvx.errors.SignalError` if ``u0 >= high`` or the curve would be longer
    than :data:`MAX_SAMPLES`.
    """
    model = model or CathodeModel()
    if not isinstance(model, CathodeModel):
        raise SignalError(f"the polarization curve is the cathode's benchmark (a current staircase from its u0); a "
                          f"{type(model).__name__} needs its own excitation: dmc.staircase, prbs, aprbs, multisine, "
                          "chirp or random_steps")
    low = model.u0
    return staircase(low, polarization_levels(low, high, step), dwell_s, rate_per_s, sample_time(model, dt))


def random_steps(
    n_steps: int,
    low: Sequence[float],
    high: Sequence[float],
    min_dwell_s: float,
    max_dwell_s: float,
    rate_per_s: Sequence[float],
    start: Sequence[float],
    seed: int = 0,
    *,
    dt: float,
) -> np.ndarray:
    """Amplitude-modulated random steps (APRBS), a classic identification excitation, one column per input.

    Each input independently holds a level drawn uniformly in ``[low, high]`` for a dwell drawn uniformly in
    ``[min_dwell_s, max_dwell_s]``, and moves to the next level at its rate limit, starting from ``start``.
    """
    low_a, high_a = np.atleast_1d(np.asarray(low, float)), np.atleast_1d(np.asarray(high, float))
    rate, first = np.atleast_1d(np.asarray(rate_per_s, float)), np.atleast_1d(np.asarray(start, float))
    if n_steps < 1 or not np.all(low_a < high_a) or np.any(rate <= 0) or not 0 < min_dwell_s <= max_dwell_s:
        raise SignalError(f"random_steps needs n_steps >= 1, low < high, rate > 0 and 0 < min_dwell <= max_dwell "
                          f"(got {n_steps}, {low}, {high}, {rate_per_s}, {min_dwell_s}, {max_dwell_s})")
    rng = np.random.default_rng(seed)
    out = np.empty((n_steps, low_a.size))
    for j in range(low_a.size):  # input by input: its level, then its dwell, counted from the level's arrival
        u, target, hold = first[j], first[j], 0
        for k in range(n_steps):
            if hold == 0:
                target = rng.uniform(low_a[j], high_a[j])
                hold = max(1, round(rng.uniform(min_dwell_s, max_dwell_s) / dt))
            u = u + np.clip(target - u, -rate[j] * dt, rate[j] * dt)
            out[k, j] = u
            if np.isclose(u, target):
                hold -= 1
    return out
