"""The hard-limit guard: every planned move is checked against the bench limits by code that does not trust the solver.

A solver's status says what the solver believes, not what it returned: an active-set solver that cycled on a badly
scaled QP, or an interior-point method stopped at its floating-point floor, can report ``optimal`` for moves far
outside the rate and amplitude limits. :meth:`LimitGuard.check` recomputes, from the moves alone, the commanded
inputs ``u_prev + cumsum(dU)`` over the whole plan (paper eq. 22, first two rows) and compares them with the limits,
with a tolerance of :data:`LIMIT_RTOL` of each limit's range. A step whose plan fails the check is a counted failure
(status ``limit_violation``) and the controller applies its fallback move, which is clipped to the limits by
construction.
"""

from __future__ import annotations

import numpy as np

from ..errors import SignalError
from ..models import Limits

__all__ = ["LIMIT_RTOL", "LimitGuard"]

#: Tolerance of the check, relative to the range of each limit (``u_max - u_min`` for the amplitude, the largest
#: move ``du_dt_max dt`` for the rate): far above a converged solver's round-off (about 1e-12 of the range), far
#: below anything a bench could notice.
LIMIT_RTOL = 1e-9


class LimitGuard:
    """A controller's input limits per sample, converted once: the check of a plan (every step), the exact clip of a
    command and the tolerant check of an input a bench reports."""

    def __init__(self, limits: Limits, n_inputs: int, dt: float) -> None:
        self.u_min, self.u_max, du_dt_max = limits.inputs(n_inputs)
        self.du_max = du_dt_max * dt
        self._du_min = -self.du_max
        self.n_inputs = n_inputs
        span = self.u_max - self.u_min
        tolerance = LIMIT_RTOL * np.where(np.isfinite(span), span, 1.0)
        #: the amplitude limits widened by the tolerance (:meth:`check_input`)
        self.low, self.high = self.u_min - tolerance, self.u_max + tolerance
        # with finite limits the tolerant bounds are fixed: a plan within them passes with a few array operations
        self._half = np.concatenate([self.du_max * (1.0 + LIMIT_RTOL), (self.high - self.low) / 2.0])
        self._fixed = bool(np.isfinite(self._half).all() and (self._half > 0).all())
        self._rows: tuple[int, np.ndarray, np.ndarray] = (0, np.empty((0, 0)), np.empty(0))  # _scaled_rows

    def command(self, u_prev: np.ndarray, move: np.ndarray) -> np.ndarray:
        """``u_prev + move`` with the move clipped to the rate limit, then clipped to the amplitude limits: exactly
        within them (np.clip's result, cheaper)."""
        return np.minimum(np.maximum(u_prev + np.minimum(np.maximum(move, self._du_min), self.du_max), self.u_min),
                          self.u_max)

    def check_input(self, what: str, u: np.ndarray, consequence: str) -> None:
        """Raise :class:`~doe_mpc_cvx.errors.SignalError` where an input lies outside the amplitude limits (beyond
        the tolerance)."""
        inside = (u >= self.low) & (u <= self.high)
        if not inside.all():
            j = int(np.flatnonzero(~inside)[0])
            raise SignalError(f"{what} = {u.tolist()} is outside the input limits: input {j + 1} must be within "
                              f"[{self.u_min[j]:.6g}, {self.u_max[j]:.6g}]; {consequence}")

    def check(self, du_plan: np.ndarray, u_prev: np.ndarray) -> str | None:
        """Why the planned increments ``du_plan`` (``N m`` values, step-major) from the previous command ``u_prev``
        (``m`` absolute values) break the hard input limits (amplitude and rate; the output limits are soft): a
        one-line description of the worst violation, or None if they keep them."""
        if self._fixed:  # every move and command, centred and scaled by its tolerant bounds: |.| <= 1 passes
            rows, centre = self._scaled_rows(du_plan.size)  # (NaN propagates: no pass)
            if np.abs(rows @ np.concatenate((du_plan, u_prev)) - centre).max() <= 1.0:
                return None
        moves = np.asarray(du_plan, dtype=float).reshape(-1, self.n_inputs)
        if not (np.isfinite(moves).all() and np.isfinite(u_prev).all()):
            return "the planned moves are not finite"
        commanded = u_prev + np.cumsum(moves, axis=0)
        rate_excess = np.abs(moves) - self.du_max - LIMIT_RTOL * _range(self.du_max, moves)
        amplitude_excess = (np.maximum(self.u_min - commanded, commanded - self.u_max)
                            - LIMIT_RTOL * _range(self.u_max - self.u_min, commanded))
        for excess, what in ((rate_excess, "rate"), (amplitude_excess, "amplitude")):
            if excess.max() > 0:
                return self._describe(excess, what, moves, commanded)
        return None

    def _scaled_rows(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        """For plans of ``size`` moves: the rows giving ``[moves; commands]`` from ``[moves; u_prev]``, and the
        centres of their tolerant bounds, both divided by the bounds' half widths (made once per plan size)."""
        if self._rows[0] != size:
            m = self.n_inputs
            steps = size // m
            cumulation = np.kron(np.tril(np.ones((steps, steps))), np.eye(m))
            repeat = np.kron(np.ones((steps, 1)), np.eye(m))  # u_prev in every command
            rows = np.block([[np.eye(size), np.zeros((size, m))], [cumulation, repeat]])
            half = np.concatenate([np.tile(self._half[:m], steps), np.tile(self._half[m:], steps)])
            centre = np.concatenate([np.zeros(size), np.tile((self.high + self.low) / 2.0, steps)])
            self._rows = size, rows / half[:, None], centre / half
        return self._rows[1], self._rows[2]

    def _describe(self, excess: np.ndarray, what: str, moves: np.ndarray, commanded: np.ndarray) -> str:
        step, channel = np.unravel_index(int(np.argmax(excess)), excess.shape)
        value = moves[step, channel] if what == "rate" else commanded[step, channel]
        bound = (f"|move| <= {self.du_max[channel]:.6g}" if what == "rate"
                 else f"{self.u_min[channel]:.6g} <= u <= {self.u_max[channel]:.6g}")
        return (f"the solver's plan breaks the {what} limit of input {channel + 1} at plan step "
                f"{step} ({'move' if what == 'rate' else 'command'} {value:.6g}, allowed {bound})")


def _range(span: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The range a relative tolerance refers to: the limit's span where finite, else the values' own magnitude."""
    if np.isfinite(span).all():
        return span
    fallback = np.maximum(1.0, np.abs(values).max(axis=0))
    return np.where(np.isfinite(span), span, fallback)
