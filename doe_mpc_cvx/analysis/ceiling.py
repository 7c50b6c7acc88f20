"""The information ceiling: how much Fisher information any admissible experiment of a given length can carry.

Setting
-------
An experiment is an absolute current ``u = (u_0 .. u_{N-1})`` from the steady operating point ``u0`` in the
admissible polytope (the bench limits of eq. 23)

    P = { u : u_min <= u_k <= u_max,  |u_k - u_{k-1}| <= r  (k = 0 .. N-1, u_{-1} = u0) },   r = du_dt_max dt.

Without the output limits ``P`` is a relaxation, so the ceiling stays an upper bound (``output_limits=True``:
below).

For one parameter, the total output sensitivity is affine in ``u`` (:mod:`doe_mpc_cvx.maths.responses`):

    psi_k(u) = psi0 + sum_{i=0}^{k-1} g_i (u_{k-1-i} - u0),         k = 1 .. N,                      (C1)

with ``g_i`` the sensitivity impulse response. The Fisher information ``FI(u) = sum_k psi_k(u)^2 / sigma^2``
(eq. 5) is a convex quadratic, so its maximum over ``P`` is at a vertex; maximising a convex function over a
polytope is NP-hard in general, hence an upper bound and an achievable design.

Upper bound (the ceiling)
-------------------------
Maximising each term separately can only help: ``max_P FI <= sum_k max_P psi_k^2 / sigma^2``, and since ``psi_k``
is affine, ``max_P psi_k^2 = max(M_k^2, m_k^2)`` with ``M_k = max_P psi_k`` and ``m_k = min_P psi_k`` (the square
of an affine function on an interval peaks at an end). So the ceiling is

    FI_ceil = sum_k max(M_k^2, m_k^2) / sigma^2,                                                         (C2)

two linear programs per sample. They are made cheap by three exact structural facts:

* *Window with a rigorous tail.* ``g_i`` decays geometrically (the plant is stable), so split (C1) at a window
  ``W``: the last ``W`` inputs enter the LP, the older ones contribute at most ``tau_k = sum_{i=W}^{k-1} |g_i|
  max(u_max - u0, u0 - u_min)`` in magnitude. ``M_k`` is bounded by the window LP's maximum plus ``tau_k`` (``m_k``
  by its minimum minus ``tau_k``), a valid bound for any ``W``; ``W`` is chosen so that ``tau`` is below
  :data:`WINDOW_TAIL_TOL` of the total.
* *Projection of a chain.* The constraints of ``P`` couple consecutive samples only, so the projection of ``P`` on
  the window ``(u_s .. u_{k-1})`` is the window's chain constraints plus ``u_s`` in its reachable interval
  ``[max(u_min, u0 - r (s+1)), min(u_max, u0 + r (s+1))]``: the window LP is exact and depends only on the window
  length and that interval, which covers ``[u_min, u_max]`` from some sample on: about ``W + (u_max - u_min) / r``
  distinct LPs of at most ``W`` variables.
* *One dynamic program for all of them.* Each is a chain LP: ``max w'v`` over ``v_0 in [a, b]``,
  ``lo <= v_t <= hi``, ``|v_t - v_{t-1}| <= r`` (``lo, hi = u_min, u_max``, ``[a, b]`` inside). The backward
  recursion on the value functions

      J_{n-1}(v) = w_{n-1} v,    J_t(v) = w_t v + max_{v' in [v - r, v + r] cap [lo, hi]} J_{t+1}(v')          (C3)

  solves it exactly: its value is ``max_{[a, b]} J_0 = J_0(clip(v*_0, a, b))``, ``v*_t`` a maximiser of ``J_t``
  on ``[lo, hi]``, and a maximiser follows forward, ``v_0 = clip(v*_0, a, b)``, ``v_{t+1} = clip(v*_{t+1}, v_t - r,
  v_t + r)``. Every ``J_t`` is concave and piecewise linear (by induction), and for such a ``J`` the sliding max is
  ``J(clip(v*, v - r, v + r))``: the rising pieces (left of ``v*``) move left by ``r``, the falling ones right by
  ``r``, a flat piece of length ``2 r`` fills the gap and the result is cut back to ``[lo, hi]``. Kept as its pieces
  in order of decreasing slope, a step is one sorted insertion and two trims (:func:`chain_dp`). The window LP of
  length ``k`` has the weights ``g_{k-1} .. g_0``, the last ``k`` of ``g_{W-1} .. g_0``, so the stages of one
  recursion over the full window are the value functions of every window length: two recursions of ``W`` steps
  (``w`` for ``M_k``, ``-w`` for ``m_k``) answer all the LPs.

If ``g`` has one sign (the cathode's ``c``), the ramp at the rate limit to ``u_max`` maximises every ``psi_k`` at
once and the ramp to ``u_min`` minimises them; the bound is then attained whenever one side gives the larger square
at every sample, and the best design below meets it.

With the output limits (``output_limits=True``)
-----------------------------------------------
The output is affine in the input too, ``y_j(u) = y0 + sum_{i<j} h_i (u_{j-1-i} - u0)``, so the output limits
``y_min <= y_j <= y_max`` are linear constraints of each per-sample LP. Keeping the window: in the LP of sample
``k`` (window inputs ``u_s .. u_{k-1}``) the outputs ``y_{s+1} .. y_k`` are constrained, with the contribution of
the pre-window inputs replaced by its interval ``[lo_j, hi_j]``, ``lo_j = sum_{i >= j - s} min(h_i a, h_i b)``
(``a, b = u_min - u0, u_max - u0``; summed to the end of the experiment, a superset), i.e. ``y_min - hi_j <=
y0 + window part <= y_max - lo_j``. Dropping the later outputs and enlarging the earlier ones' constraints only
relaxes the problem, so the ceiling (C2) stays a rigorous upper bound under the output limits
(:func:`sensitivity_bounds`, LPs solved by HiGHS).

The best design found then has to keep the output limits: successive linearisation as below from the same starts
plus triangle waves at the rate limit (:func:`~doe_mpc_cvx.analysis.offline.triangle_wave`), keeping the designs
within the output limits; a better one that violates them is refined by the offline majorise-minimise iteration
with ``q_R = r = 0`` and the output limits as hard constraints (:mod:`doe_mpc_cvx.analysis.offline`).

Under an input disturbance
--------------------------
An input disturbance ``d`` unknown to the design (the paper's -50 A step) is added to the command and the plant
applies ``a = clip(u + d, u_min, u_max)``. Where ``d`` is constant ``a`` keeps the rate limit (the clip is
1-Lipschitz); where ``d`` changes, ``a`` may jump. So the applied inputs lie in the chain polytope cut at every
change of ``d``, the first input of each piece anywhere in ``[u_min, u_max]``. A linear function's maximum over a
product of chains is the sum of the chains' maxima, so each per-sample bound is the suffix value of (C3) for the
last piece plus one chain LP per earlier piece in the window. The undisturbed ceiling is no bound for a disturbed
experiment: a step carries information no rate-limited input has.

Lower bound (the best design found)
-----------------------------------
Successive linearisation: from a start ``u^0`` in ``P``, ``u^{j+1} = argmax_{u in P} grad FI(u^j)' u`` (a chain
LP of ``N`` variables, solved by (C3); ``grad FI = 2 G' psi / sigma^2``). Convexity gives ``FI(u^{j+1}) >= FI(u^j)
+ grad'(u^{j+1} - u^j) >= FI(u^j)``; a step is taken only if it raises the information. Gradient entries below
:data:`GRADIENT_ROUNDOFF` of the largest are round-off and set to 0, so that their signs do not choose among nearly
tied vertices (the recursion's tie-break, leftmost maximisers, does). Run from several starts (the benchmark,
designed experiments, ramps to either limit, random admissible inputs), the best result is an admissible
experiment: ``FI(best) <= max_P FI <= FI_ceil``.
"""

from __future__ import annotations

from bisect import bisect_left
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import SignalError
from ..maths.excitation import limit_violation, scalar_limits
from ..maths.responses import impulse_responses
from ..maths.sensitivity import discretise, sample_time
from ..models import Limits, LinearGreyBoxModel
from .offline import offline_optimum, triangle_wave

#: Relative size of the neglected tail ``tau`` when the window is chosen automatically.
WINDOW_TAIL_TOL = 1e-9
#: Gradient entries of the successive linearisation below this fraction of the largest are set to 0 (round-off).
GRADIENT_ROUNDOFF = 1e-12
#: Reversals of the triangle waves the best design under output limits starts from.
TRIANGLE_REVERSALS = (1, 2, 3, 4, 5, 6)


@dataclass(frozen=True)
class SensitivityAffine:
    """``psi_k(u) = psi0 + sum_i g_i (u_{k-1-i} - u0)`` of one parameter (eq. C1), and the output's
    ``y_k(u) = y0 + sum_i h_i (u_{k-1-i} - u0)``, over ``len(g)`` samples of ``dt`` seconds."""

    param: str
    g: np.ndarray
    psi0: float
    u0: float
    dt: float
    h: np.ndarray
    y0: float

    @classmethod
    def from_model(cls, model: LinearGreyBoxModel, param: str, n: int, dt: float | None = None
                   ) -> SensitivityAffine:
        """The affine map of ``model`` over ``n`` samples of ``dt`` (default the model's own sample time)."""
        dt = sample_time(model, dt)
        resp = impulse_responses(discretise(model, param, dt), n)
        if resp.h_psi.shape[2:] != (1, 1):
            raise SignalError("the information ceiling handles one input and one output")
        return cls(param, resp.h_psi[:, 0, 0, 0].copy(), float(resp.psi0[0, 0]), float(resp.u0[0]), dt,
                   resp.h_y[:, 0, 0].copy(), float(resp.y0[0]))

    def psi(self, u: np.ndarray) -> np.ndarray:
        """Sensitivities ``psi_1 .. psi_N`` for absolute inputs ``u_0 .. u_{N-1}`` (N <= len(g)).

        Direct convolution, not FFT: where ``psi`` has decayed (e.g. ``V`` at a constant current) its entries and
        those of the gradient stay accurate relative to their own size, and their signs choose the vertex of the
        successive linearisation's LP; FFT round-off (about 1e-16 of the largest entry) would choose it instead.
        """
        u = np.asarray(u, dtype=float).ravel()
        return self.psi0 + np.convolve(self.g[: u.size], u - self.u0)[: u.size]

    def gradient(self, u: np.ndarray, sigma: float, psi: np.ndarray | None = None) -> np.ndarray:
        """``d FI / du = 2 G' psi / sigma^2`` (``G`` the lower-triangular Toeplitz matrix of ``g``); ``psi`` is
        ``self.psi(u)`` when already known."""
        p = self.psi(u) if psi is None else psi
        return 2.0 * np.convolve(p[::-1], self.g[: p.size])[: p.size][::-1] / sigma**2


@dataclass(frozen=True)
class InformationCeiling:
    """Ceiling (C2) and best design found for one parameter over ``n_steps`` samples (module docstring).

    Attributes
    ----------
    psi_max, psi_min
        Upper bound on ``max_P psi_k`` and lower bound on ``min_P psi_k`` per sample (tail included).
    ceiling
        ``sum_k max(psi_max^2, psi_min^2) / sigma^2``: no admissible experiment has more information.
    best_u, best
        The best admissible design found by successive linearisation and its information (a lower bound on the
        true maximum).
    window
        Number of recent inputs in the per-sample LPs; older ones enter through the tail bound.
    n_window_lps
        Window LPs behind the per-sample bounds (a maximum and a minimum per distinct window length and first
        interval); two dynamic programs (C3) of ``window`` steps answer all of them (without output limits).
    output_limits
        Whether the output limits are constraints of the LPs (and the best design keeps them).
    """

    param: str
    sigma: float
    psi_max: np.ndarray
    psi_min: np.ndarray
    ceiling: float
    best_u: np.ndarray
    best: float
    window: int
    n_window_lps: int
    output_limits: bool = False

    @property
    def per_sample(self) -> np.ndarray:
        """Per-sample bound ``max(psi_max^2, psi_min^2) / sigma^2`` on each term of the information."""
        return np.maximum(self.psi_max**2, self.psi_min**2) / self.sigma**2

    @property
    def gap(self) -> float:
        """``best / ceiling``: 1 means the ceiling is attained (the bound is exact)."""
        return self.best / self.ceiling


@dataclass(frozen=True)
class ChainValue:
    """The recursion (C3) for one weight vector ``w``: maximisers of every stage and, for chosen stages, ``J_t``.

    Stage ``t`` is the chain LP of the weights ``w_t .. w_{n-1}`` (first variable ``v_t``).

    Attributes
    ----------
    maximisers
        ``v*_t``, the leftmost maximiser of ``J_t`` on ``[lo, hi]``, for ``t = 0 .. n-1``.
    knots
        For the stages asked for: breakpoints ``x`` of ``J_t`` (from ``lo`` to ``hi``) and ``J_t(x)``; ``J_t`` is
        linear between them.
    """

    lo: float
    hi: float
    rate: float
    maximisers: np.ndarray
    knots: dict[int, tuple[np.ndarray, np.ndarray]]

    def value(self, stage: int, first: tuple[float, float]) -> float:
        """``max w_stage' v`` with ``v_stage in first``: ``J_stage(clip(v*_stage, a, b))`` (concavity)."""
        x, j = self.knots[stage]
        return float(np.interp(min(max(self.maximisers[stage], first[0]), first[1]), x, j))

    def argmax(self, first: tuple[float, float]) -> np.ndarray:
        """A maximiser of the whole chain (stage 0) with ``v_0 in first``, forward from the stored ``v*_t``."""
        stars = self.maximisers.tolist()
        rate, lo, hi = self.rate, self.lo, self.hi
        v = [min(max(stars[0], first[0]), first[1])]
        for star in stars[1:]:
            v.append(min(max(star, v[-1] - rate, lo), v[-1] + rate, hi))
        return np.array(v)


def chain_dp(w: np.ndarray, limits: Limits, dt: float, stages: Iterable[int] = ()) -> ChainValue:
    """Backward recursion (C3) for ``max w'v`` over ``u_min <= v_t <= u_max``, ``|v_t - v_{t-1}| <= du_dt_max dt``.

    ``J_t`` is held as its linear pieces from ``lo`` to ``hi`` in order of decreasing slope: lengths, and slopes as
    ``acc - key`` with ``acc`` the running sum of the weights, so adding ``w_t v`` is one addition and the keys stay
    sorted. The sliding max inserts a flat piece (key ``acc``) of length ``2 r`` where the slope changes sign and
    trims ``r`` from either end; ``J_t(lo)`` gains the rise of the piece trimmed on the left. ``stages`` lists the
    stages whose value functions are kept (:meth:`ChainValue.value`).
    """
    weights = np.asarray(w, dtype=float).ravel().tolist()  # Python floats: the loop is scalar
    n = len(weights)
    limits = scalar_limits(limits)
    lo, hi, rate = limits.u_min, limits.u_max, float(limits.du_dt_max * dt)
    keep = set(stages)
    keys, lens = [0.0], [hi - lo]
    acc = weights[-1]
    j_lo = acc * lo
    maximisers = np.empty(n)
    knots: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for t in range(n - 1, -1, -1):
        rising = bisect_left(keys, acc)  # number of pieces of J_t with a positive slope acc - key
        maximisers[t] = lo + sum(lens[:rising])
        if t in keep:
            rise = (acc - np.array(keys)) * lens
            knots[t] = (lo + np.concatenate([[0.0], np.cumsum(lens)]), j_lo + np.concatenate([[0.0], np.cumsum(rise)]))
        if t == 0:
            break
        # J_{t-1} from J_t: the flat piece goes where J_t stops rising
        keys.insert(rising, acc)
        lens.insert(rising, 2.0 * rate)
        cut = rate
        while lens[0] <= cut:
            cut -= lens[0]
            j_lo += (acc - keys.pop(0)) * lens.pop(0)
        lens[0] -= cut
        j_lo += (acc - keys[0]) * cut
        cut = rate
        while len(lens) > 1 and lens[-1] <= cut:
            cut -= lens.pop()
            keys.pop()
        lens[-1] -= cut
        w_t = weights[t - 1]
        acc += w_t
        j_lo += w_t * lo
    return ChainValue(lo, hi, rate, maximisers, knots)


def reachable(steps: int, u_start: float, limits: Limits, dt: float) -> tuple[float, float]:
    """Interval of inputs reachable ``steps`` samples after ``u_start`` within the (scalar) limits."""
    span = limits.du_dt_max * dt * steps
    return max(limits.u_min, u_start - span), min(limits.u_max, u_start + span)


def _window(affine: SensitivityAffine, limits: Limits, window: int | None) -> tuple[int, np.ndarray, np.ndarray]:
    """The window length (default: the shortest whose tail ``sum_{i >= W} |g_i|`` is below :data:`WINDOW_TAIL_TOL`
    of the total) and, per sample, the offset ``psi0 - u0 sum g`` of the window's inputs and the bound ``tau`` of
    the older ones (module docstring)."""
    g, u0 = affine.g, affine.u0
    if not window:
        tail = np.cumsum(np.abs(g)[::-1])[::-1]  # tail[i] = sum_{j >= i} |g_j|
        small = np.flatnonzero(tail <= WINDOW_TAIL_TOL * tail[0])
        window = int(small[0]) if small.size else g.size
    w_len = min(g.size, window)
    if w_len < 1:
        raise SignalError(f"window = {window} must be at least 1 sample")
    widths = np.minimum(np.arange(1, g.size + 1), w_len)
    offset = np.array([affine.psi0 - u0 * g[:width].sum() for width in widths])
    abs_cum = np.concatenate([[0.0], np.cumsum(np.abs(g))])
    return w_len, offset, max(limits.u_max - u0, u0 - limits.u_min) * (abs_cum[1:] - abs_cum[widths])


def sensitivity_bounds(
    affine: SensitivityAffine, limits: Limits, window: int | None = None, disturbance: np.ndarray | None = None,
    output_limits: bool = False,
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Per-sample ``(psi_max, psi_min)`` bounds over the polytope by windowed LPs (module docstring).

    Returns the two bounds (N,), the window used and the number of window LPs (a maximum and a minimum per
    distinct window length and first interval). The chain LPs are all answered by the two recursions (C3) over
    the window's weights. With an input ``disturbance`` (N,) the bounds hold for the applied inputs ``clip(u + d)``
    of every admissible command (module docstring, "Under an input disturbance"); a window across a change of
    ``d`` is an LP pair of its own (HiGHS). With ``output_limits`` (no disturbance) the output limits are
    constraints of every window LP too: one pair per distinct (window length, first interval, whether inputs
    precede the window), solved by HiGHS.
    """
    g, u0, dt = affine.g, affine.u0, affine.dt
    n = g.size
    w_len, offset, tail = _window(affine, limits, window)
    w = g[:w_len][::-1]  # stage w_len - width is the LP of the last `width` inputs: weights g_{width-1} .. g_0
    top, bottom = np.empty(n), np.empty(n)
    solved: dict[tuple[float, ...], tuple[float, float]] = {}  # per distinct window LP: its maximum and minimum
    d = np.zeros(n) if disturbance is None else np.asarray(disturbance, dtype=float).ravel()[:n]
    splits = np.flatnonzero(np.diff(np.concatenate([[0.0], d])) != 0.0)  # where the applied input may jump
    recursions: dict[float, tuple[ChainValue, ChainValue]] = {}  # per level of d: the recursions (C3) of +-w
    for s in range(n):  # sample s + 1 depends on u_0 .. u_s
        width = min(s + 1, w_len)
        start = s - width + 1
        first = reachable(start + 1, u0, limits, dt)
        if output_limits:
            key: tuple[float, ...] = (width, *first, start > 0)
            if key not in solved:
                solved[key] = _window_lp_pair(affine, limits, width, first, start > 0)
        elif np.any((splits > start) & (splits <= s)):  # the window straddles a change of d: one exact LP pair
            key = (s,)
            solved[key] = _straddling_lp_pair(g[:width][::-1], d[start : s + 1], limits, dt,
                                              None if np.any(splits <= start) else first)
        else:
            level = float(d[s])
            if level not in recursions:
                shifted = _applied_limits(limits, level)
                recursions[level] = (chain_dp(w, shifted, dt, range(w_len)), chain_dp(-w, shifted, dt, range(w_len)))
            high, low = recursions[level]
            if np.any(splits <= start):  # after a change of d the first input may be anywhere in the applied range
                first = (high.lo, high.hi)
            key = (width, level, *first)
            solved[key] = high.value(w_len - width, first), -low.value(w_len - width, first)
        top[s], bottom[s] = solved[key]
    return offset + top + tail, offset + bottom - tail, w_len, 2 * len(solved)


def _applied_limits(limits: Limits, level: float) -> Limits:
    """The range of the applied input ``clip(u + level)`` of every admissible command ``u``, with its rate limit."""
    low, high = (float(np.clip(v + level, limits.u_min, limits.u_max)) for v in (limits.u_min, limits.u_max))
    if not low < high:
        raise SignalError(f"a disturbance of {level:g} leaves the applied input no range within [{limits.u_min:g}, "
                          f"{limits.u_max:g}]: give an amplitude smaller than the input range")
    return Limits(u_min=low, u_max=high, du_dt_max=limits.du_dt_max)


def _straddling_lp_pair(w: np.ndarray, d: np.ndarray, limits: Limits, dt: float,
                        first: tuple[float, float] | None) -> tuple[float, float]:
    """``max`` and ``min`` of ``w'a`` over the applied inputs ``a = clip(u + d)`` of a window whose disturbance
    changes inside it: each ``a_i`` in the applied range at ``d_i``, ``|a_i - a_(i-1)| <= r + |d_i - d_(i-1)|``
    (the clip is 1-Lipschitz), the first also in ``first``, its interval reachable from ``u0`` (None after a change
    of ``d`` before the window), by HiGHS."""
    ranges = [_applied_limits(limits, float(level)) for level in d]
    bounds = [(r.u_min, r.u_max) for r in ranges]
    if first is not None:
        bounds[0] = (max(first[0], bounds[0][0]), min(first[1], bounds[0][1]))
    return _lp_pair(w, limits.du_dt_max * dt + np.abs(np.diff(d)), bounds,
                    "the ceiling's window LP failed under the disturbance")


def _window_lp_pair(affine: SensitivityAffine, limits: Limits, width: int, first: tuple[float, float],
                    preceded: bool) -> tuple[float, float]:
    """``max`` and ``min`` of ``w'v`` over the window of the last ``width`` inputs: chain constraints, ``v_0`` in
    ``first`` and the outputs of the window within their limits, widened by the interval of the contribution of
    the inputs before the window (if ``preceded``)."""
    h, u0 = affine.h, affine.u0
    lag = np.arange(width)[:, None] - np.arange(width)[None, :]
    toeplitz = np.where(lag >= 0, h[np.maximum(lag, 0)], 0.0)  # row j': output y_{s+1+j'}
    free = affine.y0 - u0 * toeplitz.sum(axis=1)  # the window part of y without the pre-window inputs
    lo_pre, hi_pre = np.zeros(width), np.zeros(width)
    if preceded:  # lo_pre[j] = sum_{i > j} min(h_i a, h_i b), a, b = u_min - u0, u_max - u0 (hi_pre: max)
        a, b = limits.u_min - u0, limits.u_max - u0
        lo_pre = np.append(np.cumsum(np.minimum(h * a, h * b)[::-1])[::-1], 0.0)[1 : width + 1]
        hi_pre = np.append(np.cumsum(np.maximum(h * a, h * b)[::-1])[::-1], 0.0)[1 : width + 1]
    a_out = np.vstack([toeplitz, -toeplitz])
    b_out = np.concatenate([limits.y_max - lo_pre - free, -(limits.y_min - hi_pre - free)])
    bounded = np.isfinite(b_out)  # an infinite output limit (none given) is no constraint
    bounds = [(max(first[0], limits.u_min), min(first[1], limits.u_max))] + [(limits.u_min, limits.u_max)] * (
        width - 1)
    return _lp_pair(affine.g[:width][::-1], np.full(width - 1, limits.du_dt_max * affine.dt), bounds,
                    f"the output limits [{limits.y_min}, {limits.y_max}] leave no admissible input",
                    "; widen limits.y_min/y_max", a_out[bounded], b_out[bounded])


def _lp_pair(w: np.ndarray, steps: np.ndarray, bounds: list[tuple[float, float]], failure: str, advice: str = "",
             a_out: np.ndarray | None = None, b_out: np.ndarray | None = None) -> tuple[float, float]:
    """``max`` and ``min`` of ``w'v`` subject to ``a_out v <= b_out`` (if given), ``|v_t - v_(t-1)| <= steps_t``
    and ``bounds`` (HiGHS); a failed LP raises :class:`SignalError` ``failure (HiGHS: ...)advice``."""
    import scipy.optimize  # lazy: a second of import (with scipy.stats), only when a ceiling is computed

    diff = np.eye(w.size)[1:] - np.eye(w.size)[:-1]
    a_ub = np.vstack([*([] if a_out is None else [a_out]), diff, -diff])
    b_ub = np.concatenate([*([] if b_out is None else [b_out]), steps, steps])
    values = []
    for sign in (-1.0, 1.0):  # maximise (minimise -w'v), then minimise
        result = scipy.optimize.linprog(sign * w, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
        if result.status != 0:
            raise SignalError(f"{failure} (HiGHS: {result.message}){advice}")
        values.append(sign * result.fun)
    return values[0], values[1]


def best_design(
    affine: SensitivityAffine,
    limits: Limits,
    starts: Sequence[np.ndarray],
    sigma: float = 1.0,
    max_iter: int = 100,
) -> tuple[np.ndarray, float]:
    """Successive linearisation from each admissible start (module docstring); the best design and its FI."""
    n, dt = affine.g.size, affine.dt
    first = reachable(1, affine.u0, limits, dt)
    best_u, best = np.empty(0), -np.inf
    for start in starts:
        u = np.asarray(start, dtype=float).ravel()
        if u.size != n or limit_violation(u, affine.u0, limits, dt) > 1e-9:
            raise SignalError(f"start of {u.size} samples is not an admissible experiment of {n} samples")
        psi = affine.psi(u)
        fi = float(np.sum(psi**2)) / sigma**2
        for _ in range(max_iter):
            grad = affine.gradient(u, sigma, psi)
            grad[np.abs(grad) <= GRADIENT_ROUNDOFF * np.abs(grad).max()] = 0.0
            candidate = chain_dp(grad, limits, dt).argmax(first)
            psi_new = affine.psi(candidate)
            fi_new = float(np.sum(psi_new**2)) / sigma**2
            if fi_new <= fi * (1.0 + 1e-10):
                break
            u, psi, fi = candidate, psi_new, fi_new
        if fi > best:
            best_u, best = u, fi
    return best_u, best


def information_ceiling(
    model: LinearGreyBoxModel,
    param: str,
    n_steps: int,
    limits: Limits,
    sigma: float = 1.0,
    starts: Sequence[np.ndarray] = (),
    n_random_starts: int = 2,
    seed: int = 0,
    window: int | None = None,
    dt: float | None = None,
    output_limits: bool = False,
    disturbance: object | None = None,
) -> InformationCeiling:
    """Ceiling (C2) and best design found for ``param`` over ``n_steps`` samples within ``limits``.

    Parameters
    ----------
    model
        The plant at the parameter values where the information is evaluated.
    limits
        The bench limits of the one input and output, numbers or per-channel tuples of one value.
    starts
        Extra admissible starting designs for the successive linearisation (for instance the benchmark and the
        DOE MPC's experiment); ramps to either current limit and ``n_random_starts`` random admissible inputs
        (seeded) are always tried.
    window
        Inputs per LP (default: automatic, tail below :data:`WINDOW_TAIL_TOL`); any value gives a valid bound.
    dt
        Sample time, s (default the model's own, ``model.info.sample_time_s``).
    output_limits
        False (default): the amplitude and rate limits only (a relaxation when the output limits bind). True: the
        output limits given are constraints of every window LP too (HiGHS), and the best design found keeps them
        (module docstring); with neither limit given the result is the ceiling of ``output_limits=False``.
    disturbance
        An input disturbance unknown to the design, added to every command (an
        :class:`~doe_mpc_cvx.control.closed_loop.InputStep`, any object with ``values(n_steps, dt)``, or an (N,)
        array): the ceiling then bounds the information of the applied input ``clip(u + d, u_min, u_max)`` of
        every admissible command, and ``best`` is the best applied start (no linearisation through the clip).
    """
    affine = SensitivityAffine.from_model(model, param, n_steps, dt)
    dt = affine.dt
    limits = scalar_limits(limits)
    d = None
    if disturbance is not None:
        d = np.asarray(disturbance.values(n_steps, dt) if hasattr(disturbance, "values") else disturbance, float)
        if d.shape != (n_steps,) or not np.all(np.isfinite(d)):
            raise SignalError(f"disturbance gives {d.shape} values; give one finite value per sample ({n_steps})")
        if output_limits:
            raise SignalError("information_ceiling: output_limits=True with a disturbance is not available; leave "
                              "output_limits out (the amplitude and rate limits alone give a valid ceiling)")
    rng = np.random.default_rng(seed)
    r = limits.du_dt_max * dt
    candidates = [*starts, *(np.clip(affine.u0 + sign * r * np.arange(1, n_steps + 1), limits.u_min, limits.u_max)
                             for sign in (1.0, -1.0)),
                  *(random_admissible(rng, n_steps, affine.u0, limits, dt) for _ in range(n_random_starts))]
    output_limits = output_limits and bool(np.isfinite([limits.y_min, limits.y_max]).any())
    psi_max, psi_min, w_len, n_window_lps = sensitivity_bounds(affine, limits, window, d, output_limits)
    if output_limits:
        best_u, best = limited_best_design(model, affine, limits, candidates, sigma)
    elif d is not None:
        information = [float(np.sum(affine.psi(np.clip(np.ravel(u) + d, limits.u_min, limits.u_max)) ** 2))
                       / sigma**2 for u in candidates]
        best_u, best = candidates[int(np.argmax(information))], max(information)
    else:
        best_u, best = best_design(affine, limits, candidates, sigma)
    ceiling = float(np.sum(np.maximum(psi_max**2, psi_min**2))) / sigma**2
    return InformationCeiling(param, float(sigma), psi_max, psi_min, ceiling, best_u, best, w_len, n_window_lps,
                              output_limits)


def output_violation(u: np.ndarray, affine: SensitivityAffine, limits: Limits) -> float:
    """Largest violation of the output limits by the response ``y0 + h * (u - u0)`` of an input (0 if none)."""
    y = affine.y0 + np.convolve(affine.h[: u.size], np.asarray(u, dtype=float) - affine.u0)[: u.size]
    return float(max(0.0, (limits.y_min - y).max(), (y - limits.y_max).max()))


def limited_best_design(
    model: LinearGreyBoxModel, affine: SensitivityAffine, limits: Limits,
    starts: Sequence[np.ndarray], sigma: float = 1.0, n_refine: int = 2,
) -> tuple[np.ndarray, float]:
    """The best design found that also keeps the output limits (module docstring).

    Successive linearisation from ``starts`` and triangle waves with 1 .. 6 reversals; of its results, those
    within the output limits are kept, and up to ``n_refine`` better ones that violate them are refined by the
    offline majorise-minimise iteration with the output limits as constraints (:mod:`doe_mpc_cvx.analysis.offline`).
    """
    n, dt = affine.g.size, affine.dt
    triangles = [triangle_wave(n, affine.u0, limits, k, dt) for k in TRIANGLE_REVERSALS]
    found = [best_design(affine, limits, [start], sigma) for start in [*starts, *triangles]]
    found.sort(key=lambda pair: -pair[1])
    admissible = [pair for pair in found if output_violation(pair[0], affine, limits) <= 1e-9]
    best_u, best = admissible[0] if admissible else (np.empty(0), -np.inf)
    to_refine = [u for u, fi in found if fi > best and output_violation(u, affine, limits) > 1e-9]
    for u in to_refine[:n_refine]:
        design = offline_optimum(model, affine.param, 0.0, 1.0, 0.0, n_steps=n, limits=limits,
                                 reference=np.full(n, affine.y0), dt=dt, starts={"refined": u})
        fi = float(np.sum(affine.psi(design.u) ** 2)) / sigma**2
        if fi > best:
            best_u, best = np.asarray(design.u, dtype=float), fi
    return best_u, best


def random_admissible(rng: np.random.Generator, n: int, u_start: float, limits: Limits, dt: float) -> np.ndarray:
    """A random admissible input: increments uniform in ``[-r, r]``, clipped to the input limits.

    Clipping ``u_{k-1} + du`` to ``[u_min, u_max]`` moves it towards ``u_{k-1}``, which lies inside, so the rate
    limit still holds.
    """
    limits = scalar_limits(limits)
    r = limits.du_dt_max * dt
    out = np.empty(n)
    previous = u_start
    for k, du in enumerate(rng.uniform(-r, r, n)):
        previous = min(max(previous + du, limits.u_min), limits.u_max)
        out[k] = previous
    return out


def no_ceiling(model: LinearGreyBoxModel, n_inputs: int, n_outputs: int) -> str | None:
    """Why a model of ``n_inputs`` and ``n_outputs`` has no information ceiling here (None if it has one)."""
    if n_inputs != 1 or n_outputs != 1:
        return (f"the information ceiling handles one input and one output; this model has {n_inputs} input"
                f"{'s' * (n_inputs > 1)} and {n_outputs} output{'s' * (n_outputs > 1)}")
    if getattr(model, "is_nonlinear", False):
        return "the information ceiling needs a linear model (a sensitivity affine in the input); this one is nonlinear"
    return None
