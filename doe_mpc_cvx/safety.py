"""The hard-limit guard: every planned move is checked against the bench limits by code that does not trust the solver.

A solver's status says what the solver believes, not what it returned: an active-set solver that cycled on a badly
scaled QP, or an interior-point method stopped at its floating-point floor, can report ``optimal`` for moves far
outside the rate and amplitude limits. :func:`limit_violation` recomputes, from the moves alone, the commanded inputs
``u_prev + cumsum(dU)`` over the whole plan (paper eq. 22, first two rows) and compares them with the limits, with a
tolerance of :data:`LIMIT_RTOL` of each limit's range. A step whose plan fails the check is a counted failure (status
``limit_violation``) and the controller applies its fallback move, which is clipped to the limits by construction.
"""

from __future__ import annotations

import numpy as np

from .models import Limits

__all__ = ["LIMIT_RTOL", "LIMIT_VIOLATION", "limit_violation"]

#: Tolerance of the check, relative to the range of each limit (``u_max - u_min`` for the amplitude, the largest
#: move ``du_dt_max dt`` for the rate): far above a converged solver's round-off (about 1e-12 of the range), far
#: below anything a bench could notice.
LIMIT_RTOL = 1e-9
#: Status prefix of a step whose solver returned a plan outside the hard limits (or a non-finite one).
LIMIT_VIOLATION = "limit_violation"


def limit_violation(du_plan: np.ndarray, u_prev: np.ndarray, limits: Limits, dt: float) -> str | None:
    """Why the planned increments ``du_plan`` (flat, step-major) break the hard input limits, or None if they keep them.

    Parameters
    ----------
    du_plan
        The planned input increments of the horizon, ``N m`` values, step-major.
    u_prev
        The previous commanded input (``m`` values, absolute), to which the first increment is added.
    limits
        The bench limits; only the input amplitude and rate limits are hard (the output limits are soft).
    dt
        Sample time in seconds (the rate limit is per second).

    Returns
    -------
    str or None
        A one-line description of the worst violation (``limit_violation: ...``), or None.
    """
    u_prev = np.atleast_1d(np.asarray(u_prev, dtype=float))
    m = u_prev.size
    moves = np.asarray(du_plan, dtype=float).reshape(-1, m)
    if not (np.all(np.isfinite(moves)) and np.all(np.isfinite(u_prev))):
        return f"{LIMIT_VIOLATION}: the planned moves are not finite"
    u_min, u_max, du_dt_max = limits.inputs(m)
    du_max = du_dt_max * dt
    rate_excess = np.abs(moves) - du_max - LIMIT_RTOL * _range(du_max, moves)
    commanded = u_prev + np.cumsum(moves, axis=0)
    amplitude_tol = LIMIT_RTOL * _range(u_max - u_min, commanded)
    amplitude_excess = np.maximum(u_min - commanded, commanded - u_max) - amplitude_tol
    for excess, what in ((rate_excess, "rate"), (amplitude_excess, "amplitude")):
        if np.any(excess > 0):
            step, channel = np.unravel_index(int(np.argmax(excess)), excess.shape)
            value = moves[step, channel] if what == "rate" else commanded[step, channel]
            bound = (f"|move| <= {du_max[channel]:.6g}" if what == "rate"
                     else f"{u_min[channel]:.6g} <= u <= {u_max[channel]:.6g}")
            return (f"{LIMIT_VIOLATION}: the solver's plan breaks the {what} limit of input {channel + 1} at plan step "
                    f"{step} ({'move' if what == 'rate' else 'command'} {value:.6g}, allowed {bound})")
    return None


def _range(span: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The range a relative tolerance refers to: the limit's span where finite, else the values' own magnitude."""
    fallback = np.maximum(1.0, np.abs(values).max(axis=0))
    return np.where(np.isfinite(span), span, fallback)
