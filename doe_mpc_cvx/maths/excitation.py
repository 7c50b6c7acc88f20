"""Classic excitation signals that respect the bench limits, to compare designed experiments with.

Every generator returns an absolute input sequence of ``n`` samples that starts from the operating point
``u_start`` and is *admissible*: ``u_min <= u_k <= u_max`` and ``|u_k - u_{k-1}| <= du_dt_max dt`` with
``u_{-1} = u_start`` (the limits of eq. 23). A generator designs a raw signal and passes it through
:func:`rate_limit`, the bench's slew-rate limiter, which makes any raw signal admissible:

    u_k = clip(clip(r_k, u_min, u_max), u_{k-1} - du_max, u_{k-1} + du_max).

Admissibility: the rate holds by construction; if ``u_{k-1}`` lies in ``[u_min, u_max]`` then ``u_k`` lies between
``u_{k-1}`` and the clipped ``r_k``, both in the interval, so by induction from ``u_start`` every sample does. The
limiter is the identity on admissible signals and follows ``r`` as fast as the rate allows, as a bench does.

Signals: the polarization staircase (:func:`doe_mpc_cvx.maths.signals.polarization_curve`, the benchmark), PRBS (a
maximum-length binary sequence between two levels), APRBS (random levels held for random times), a multisine with
Schroeder phases (low crest factor) and a linear chirp. Random signals take a ``seed``.
"""

from __future__ import annotations

import numpy as np

from ..errors import SignalError
from ..models import Limits

_LIMIT_FIELDS = ("u_min", "u_max", "du_dt_max", "y_min", "y_max")


def scalar_limits(limits: Limits) -> Limits:
    """The limits of a one-input, one-output bench as plain numbers: a per-channel tuple of one value (as
    :class:`~doe_mpc_cvx.models.Limits` allows) becomes its value, a missing output limit ``-inf`` or ``inf``.

    Raises :class:`~doe_mpc_cvx.errors.SignalError` for limits of several channels: the excitation signals and the
    information ceiling are single-input.
    """
    several = [name for name in _LIMIT_FIELDS if np.size(getattr(limits, name)) != 1]
    if several:
        raise SignalError(f"limits.{several[0]} = {getattr(limits, several[0])} holds several channels: the "
                          "excitation signals and the information ceiling take the limits of one input and output")
    (u_min,), (u_max,), (rate,) = limits.inputs(1)
    (y_min,), (y_max,) = limits.outputs(1)
    return Limits(float(u_min), float(u_max), float(rate), float(y_min), float(y_max))


def rate_limit(raw: np.ndarray, u_start: float, limits: Limits, dt: float) -> np.ndarray:
    """The slew-rate limiter of the module docstring: an admissible signal that follows ``raw``."""
    raw = np.asarray(raw, dtype=float).ravel()
    if not np.all(np.isfinite(raw)):
        raise SignalError("raw excitation signal is not finite")
    limits = scalar_limits(limits)
    if not limits.u_min <= u_start <= limits.u_max:
        raise SignalError(f"u_start = {u_start} is outside the input limits [{limits.u_min}, {limits.u_max}]")
    du_max = limits.du_dt_max * dt
    target = np.clip(raw, limits.u_min, limits.u_max)
    out = np.empty_like(target)
    previous = float(u_start)
    for k, value in enumerate(target):
        previous = min(max(value, previous - du_max), previous + du_max)
        out[k] = previous
    return out


def limit_violation(u: np.ndarray, u_start: float, limits: Limits, dt: float) -> float:
    """Largest violation (input units) of the amplitude or rate limits by ``u`` (from ``u_start``); 0 if
    admissible."""
    u = np.asarray(u, dtype=float).ravel()
    limits = scalar_limits(limits)
    du = np.abs(np.diff(np.concatenate([[u_start], u])))
    return float(max(0.0, (du - limits.du_dt_max * dt).max(), (limits.u_min - u).max(), (u - limits.u_max).max()))


def _check(n: int, low: float, high: float, limits: Limits) -> None:
    """Refuse a signal of no samples, or levels outside the input limits."""
    if n < 1:
        raise SignalError(f"signal length n = {n} must be at least 1 sample")
    limits = scalar_limits(limits)
    if not limits.u_min <= low < high <= limits.u_max:
        raise SignalError(f"levels low = {low}, high = {high} must satisfy {limits.u_min} <= low < high <= "
                          f"{limits.u_max} (the input limits)")


def prbs(n: int, u_start: float, limits: Limits, low: float, high: float, bit_s: float, seed: int,
         dt: float) -> np.ndarray:
    """Maximum-length pseudo-random binary sequence between ``low`` and ``high``, one bit per ``bit_s``.

    The register length is the smallest giving a period of at least the number of bits; the seed sets its
    (non-zero) initial state.
    """
    _check(n, low, high, limits)
    hold = max(1, round(bit_s / dt))
    n_bits = -(-n // hold)
    order = max(2, int(np.ceil(np.log2(n_bits + 1))))
    state = np.random.default_rng(seed).integers(0, 2, order)
    state[0] = 1  # never the all-zero state
    import scipy.signal  # lazy: scipy.signal (with scipy.stats) costs a second of import; only PRBS and chirp use it

    bits = scipy.signal.max_len_seq(order, state=state, length=n_bits)[0]
    raw = np.repeat(np.where(bits > 0, high, low), hold)[:n]
    return rate_limit(raw, u_start, limits, dt)


def aprbs(n: int, u_start: float, limits: Limits, low: float, high: float, min_hold_s: float, max_hold_s: float,
          seed: int, dt: float) -> np.ndarray:
    """Amplitude-modulated PRBS: levels uniform in ``[low, high]``, each held ``U[min_hold_s, max_hold_s]``."""
    _check(n, low, high, limits)
    if not 0 < min_hold_s <= max_hold_s:
        raise SignalError(f"hold times must satisfy 0 < min_hold_s <= max_hold_s (got {min_hold_s}, {max_hold_s})")
    rng = np.random.default_rng(seed)
    pieces: list[np.ndarray] = []
    total = 0
    while total < n:  # the dwell, then its level (random_steps draws the level first: each keeps its numbers)
        hold = max(1, round(rng.uniform(min_hold_s, max_hold_s) / dt))
        pieces.append(np.full(hold, rng.uniform(low, high)))
        total += hold
    return rate_limit(np.concatenate(pieces)[:n], u_start, limits, dt)


def schroeder_phases(n_tones: int) -> np.ndarray:
    """Schroeder's phases ``phi_k = -pi k (k - 1) / K`` for a flat-spectrum multisine of ``K`` tones."""
    k = np.arange(1, n_tones + 1)
    return -np.pi * k * (k - 1) / n_tones


def multisine(n: int, u_start: float, limits: Limits, low: float, high: float, f_min_hz: float, f_max_hz: float,
              n_tones: int, dt: float) -> np.ndarray:
    """Multisine with ``n_tones`` equal amplitudes, frequencies evenly spaced in ``[f_min_hz, f_max_hz]``.

    ``sum_k cos(2 pi f_k t + phi_k)`` with Schroeder phases, scaled to span ``[low, high]``. Its amplitude is then
    reduced, if needed, until its largest increment respects the rate limit, so that the slew-rate limiter only
    shapes the start-up ramp from ``u_start``, not the spectrum.
    """
    _check(n, low, high, limits)
    if not 0 < f_min_hz <= f_max_hz < 0.5 / dt or n_tones < 1:
        raise SignalError(f"multisine needs 0 < f_min_hz <= f_max_hz < {0.5 / dt} Hz and n_tones >= 1")
    t = np.arange(n) * dt
    freqs = np.linspace(f_min_hz, f_max_hz, n_tones)
    wave = np.cos(2 * np.pi * freqs[:, None] * t[None, :] + schroeder_phases(n_tones)[:, None]).sum(axis=0)
    wave = (wave - wave.min()) / np.ptp(wave) - 0.5  # span [-0.5, 0.5]
    amplitude = min(high - low, scalar_limits(limits).du_dt_max * dt / np.abs(np.diff(wave)).max())
    return rate_limit(0.5 * (low + high) + amplitude * wave, u_start, limits, dt)


def chirp(n: int, u_start: float, limits: Limits, low: float, high: float, f0_hz: float, f1_hz: float,
          dt: float) -> np.ndarray:
    """Linear chirp between ``low`` and ``high`` from ``f0_hz`` to ``f1_hz``; the rate limit bends it into a
    triangle wave where ``pi (high - low) f`` exceeds ``du_dt_max``."""
    _check(n, low, high, limits)
    if not (0 < f0_hz < 0.5 / dt and 0 < f1_hz < 0.5 / dt):
        raise SignalError(f"chirp needs positive frequencies below the Nyquist frequency {0.5 / dt} Hz")
    t = np.arange(n) * dt
    import scipy.signal  # lazy: scipy.signal (with scipy.stats) costs a second of import; only PRBS and chirp use it

    wave = scipy.signal.chirp(t, f0=f0_hz, t1=max(t[-1], dt), f1=f1_hz, method="linear", phi=-90)
    return rate_limit(0.5 * (low + high) + 0.5 * (high - low) * wave, u_start, limits, dt)
