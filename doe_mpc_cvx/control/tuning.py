"""``q_I`` from a tracking tolerance: the information weight that spends the tracking error the user accepts.

``q_I`` has no natural scale for a new model, so :func:`information_weight_for_rmse` finds it by closed-loop runs of
the experiment itself (its reference, length, plant and disturbance): the RMSE of ``q_I = 0`` first (if it already
exceeds the tolerance, no design can do better: the target is unreachable), then a start from the model's scale
below, steps of 10x up or down until the tolerance is bracketed, and bisection in ``log q_I`` until the RMSE lies
within ``[(1 - tolerance) max_rmse, max_rmse]``. The weights stay within ``[0, q_max]``, and a weight whose
controller is refused (a QP that would be numerically meaningless, a fold ``r`` below its ``r_min``) counts as one
that fails the tolerance; a target that even the largest admissible weight does not reach is *loose*: the answer
is that weight (``loose``). The RMSE need not grow monotonically with ``q_I``: every run is kept and the answer is
the largest ``q_I`` tried whose RMSE is within ``max_rmse``; the bisection is between it and the smallest larger
``q_I`` that was not.

The start is the model's scale ``min(sqrt(q_e q_c), q_c)`` (docs/method.md, "The scale of q_I", derives it):
``q_c = q_R lam_R / lam_I``, where the information term's curvature equals the tracking term's (``lam_R, lam_I``
the largest eigenvalues of ``Phi_R' Phi_R`` and ``Phi_I' Phi_I``, QP units), and ``q_e = q_R e^2 / s^2``, the
tolerated tracking error ``e`` (QP units) against ``s^2``, the mean per-sample information ``tr(W M_k)`` of the
``q_I = 0`` run. For D, A, E ``s^2`` is weighed by ``W_e``, the criterion's weight at ``M_e``, the information of
an experiment of the run's length whose plans spend ``e`` per sample along the stiffest tracking direction, and
``q_c`` is rescaled by ``tr(W M_e) / tr(W_e M_e)``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ControllerError
from ..models import LinearGreyBoxModel
from .closed_loop import InputStep, run_closed_loop
from .controller import DoeMpc
from .criteria import criterion_weight, lookup
from .result import ClosedLoopResult


@dataclass(frozen=True)
class InformationWeight:
    """The chosen ``q_I`` with the tracking RMSE it gives, its closed-loop run and every ``(q_I, rmse)`` tried.

    ``rmse`` is the largest per-output RMSE in the ModelInfo display units (kPa for the cathode). ``q_I`` is the
    largest weight tried whose RMSE is at most ``max_rmse``; ``within_tolerance`` says whether that RMSE is also
    in the band ``[(1 - tolerance) max_rmse, max_rmse]`` (False when the runs ran out first, e.g. where the RMSE
    jumps across the band, or a loose target). ``loose``: not even the largest admissible weight (``q_max``, or the
    largest below a refused one) spends the band, so ``q_I`` is that weight. ``start`` is the model's scale the
    search started from; a refused weight's RMSE is ``inf`` in ``runs``.
    ``result`` is the run at ``q_I``.
    """

    q_I: float
    rmse: float
    max_rmse: float
    start: float
    runs: tuple[tuple[float, float], ...]
    within_tolerance: bool
    loose: bool = False
    result: ClosedLoopResult | None = dataclasses.field(default=None, repr=False, compare=False)


def information_weight_for_rmse(model: LinearGreyBoxModel, max_rmse: float, **search: Any) -> InformationWeight:
    """The ``q_I`` whose closed loop tracks with an RMSE within ``[(1 - tolerance) max_rmse, max_rmse]``: the
    search of :func:`information_weights_for_rmse` (its keywords, ``search``) for one target, which refuses an
    unreachable target (one that even ``q_I = 0`` exceeds) with a :class:`~doe_mpc_cvx.errors.ControllerError`.
    """
    answer = information_weights_for_rmse(model, [max_rmse], **search)[0]
    if answer.rmse > max_rmse:
        units = set(getattr(getattr(model, "info", None), "output_units", None) or ())
        unit = f" {units.pop()}" if len(units) == 1 and "" not in units else ""
        raise ControllerError(f"max_rmse = {max_rmse:g}{unit} is unreachable: even q_I = 0 tracks with RMSE "
                              f"{answer.rmse:.4g}{unit}, so the reachable targets are max_rmse >= "
                              f"{answer.rmse:.4g}{unit}; raise max_rmse or soften the reference")
    return answer


def information_weights_for_rmse(
    model: LinearGreyBoxModel,
    max_rmse: Sequence[float],
    reference: np.ndarray | None = None,
    n_steps: int | None = None,
    tolerance: float = 0.1,
    plant: LinearGreyBoxModel | None = None,
    max_runs: int = 25,
    controller: Mapping[str, object] | None = None,
    disturbance: InputStep | None = None,
    q_max: float = np.inf,
) -> list[InformationWeight]:
    """For each target ``max_rmse``, the ``q_I`` whose closed loop tracks with an RMSE within ``[(1 - tolerance)
    max_rmse, max_rmse]`` (:func:`information_weight_for_rmse` for one). The targets of one experiment (a front
    placed by RMSE) share their closed-loop runs: each target's search starts from the runs of the smaller ones, so
    a front of ``n`` targets costs far fewer than ``n`` searches.

    Every run of the search is the experiment the design will run: the same reference, length, plant and
    disturbance, as :func:`~doe_mpc_cvx.control.closed_loop.run_closed_loop` runs them. The RMSE at a given ``q_I``
    depends on the length and the reference, so give the real ones; a shorter proxy (a smaller ``n_steps``) gives
    the answer for that shorter run. The search starts from the model's scale (the module docstring), needs no
    ``q_I`` guess, and returns the chosen run (``result``).

    Parameters
    ----------
    model
        The controller's model.
    max_rmse
        The tracking RMSEs the experiment may use, in the outputs' display units (ModelInfo ``output_units``;
        kPa for the cathode); with several outputs the largest per-output RMSE counts.
    reference, n_steps
        The experiment (as in :func:`~doe_mpc_cvx.control.closed_loop.run_closed_loop`: the absolute reference, by
        default the cathode's benchmark, and the length, by default the reference's).
    tolerance
        Relative width of the accepted band below ``max_rmse`` (0.1: within 10 %).
    plant
        The simulated plant (default the model).
    max_runs
        Budget of new closed-loop runs per target (the first target's includes the ``q_I = 0`` run).
    controller
        Further :class:`~doe_mpc_cvx.control.controller.DoeMpc` keywords: the model's (``param``, ``sigma``, ``dt``,
        ...), ``settings`` and any of its options but ``q_I``.
    disturbance
        The input disturbance of the experiment (as in :func:`~doe_mpc_cvx.control.closed_loop.run_closed_loop`).
    q_max
        The largest weight tried (a study's schema bound, 1e9).

    One answer per target, in the order given; a target below the RMSE of ``q_I = 0`` (unreachable) is answered
    by the ``q_I = 0`` run itself, whose ``rmse`` then exceeds its ``max_rmse``."""
    targets = [float(e) for e in max_rmse]
    if not targets or not all(np.isfinite(e) and e > 0 for e in targets):
        raise ControllerError(f"max_rmse = {max_rmse!r}: give positive tracking RMSEs in output units")
    if not 0 < tolerance < 1:
        raise ControllerError(f"tolerance = {tolerance!r} must be in (0, 1), e.g. 0.1 for within 10 %")
    kwargs = dict(controller or {})
    if "q_I" in kwargs:
        raise ControllerError("controller must not give q_I: it is what information_weight_for_rmse chooses")
    results: dict[float, ClosedLoopResult] = {}

    def rmse_at(q_i: float) -> float:
        try:
            ctrl = DoeMpc(model, q_I=q_i, **kwargs)  # type: ignore[arg-type]
        except ControllerError:
            if q_i == 0.0:
                raise
            return np.inf  # beyond the admissible weights: counted as one that fails the tolerance
        results[q_i] = run_closed_loop(model, ctrl, disturbance, reference=reference, n_steps=n_steps, plant=plant)
        return float(np.max(results[q_i].tracking_rmse_display))  # the largest per-output RMSE, display units

    base = rmse_at(0.0)
    start = _start(DoeMpc(model, q_I=0.0, **kwargs), results[0.0], min(targets))  # type: ignore[arg-type]
    runs: list[tuple[float, float]] = []  # every weight above 0 tried, shared by the targets
    answers: dict[float, InformationWeight] = {}
    cap = min(q_max, 1e15)
    for target in sorted(set(targets)):
        if base > target:
            answers[target] = InformationWeight(q_I=0.0, rmse=base, max_rmse=target, start=start,
                                                runs=((0.0, base),), within_tolerance=False, result=results[0.0])
            continue
        for _ in range(max_runs - (not runs)):  # the budget of new runs; this target starts from the earlier ones
            q_i = _next_weight(runs, start, target, (1.0 - tolerance) * target, cap)
            if q_i is None:
                break
            runs.append((q_i, rmse_at(q_i)))
        tried = [(0.0, base), *runs]
        q_i, value = max(run for run in tried if run[1] <= target)
        within = value >= (1.0 - tolerance) * target
        above = [rmse for q, rmse in tried if q > q_i]  # loose: at the bound, or only refused weights above it
        loose = not within and all(np.isinf(above)) and (bool(above) or q_i >= cap)
        answers[target] = InformationWeight(q_I=q_i, rmse=value, max_rmse=target, start=start, runs=tuple(tried),
                                            within_tolerance=within, loose=loose, result=results[q_i])
    return [answers[e] for e in targets]


#: The relative width of a bracket of weights below which the search stops: the RMSE jumps across the band.
RESOLUTION = 1e-3


def _next_weight(runs: list[tuple[float, float]], start: float, max_rmse: float, low_band: float, cap: float
                 ) -> float | None:
    """The next weight of the search from ``start`` (the module docstring) after ``runs`` (``(q_I, rmse)`` above
    ``q_I = 0``), or None when it is done.

    ``low``, the largest ``q_I`` tried with ``rmse <= max_rmse`` (0: none yet), ends the search when its RMSE is in
    the band; else the next weight is 10x above it (at most ``cap``, each weight once) while no larger weight failed,
    10x below the smallest failure while none passed, and otherwise between ``low`` and the smallest failure above
    it: where the line through the two in ``log q_I, log rmse`` meets the band's middle, kept within the inner 80 %
    of the bracket (the geometric mean after two runs on the same side of the band, or where a failure was refused,
    so that the bracket at least halves every two runs). A bracket narrower than :data:`RESOLUTION` ends it: the
    RMSE jumps across the band there."""
    low, low_rmse = max((run for run in runs if run[1] <= max_rmse), default=(0.0, 0.0))
    if low_rmse >= low_band:
        return None
    high, high_rmse = min(((q, v) for q, v in runs if v > max_rmse and q > low), default=(np.inf, np.inf))
    if np.isinf(high):
        q_i = min(10.0 * low, cap) if low > 0 else min(start, cap)
    elif low == 0.0:
        q_i = high / 10.0
    elif high <= low * (1.0 + RESOLUTION):
        return None
    else:
        fraction = 0.5
        same_side = len(runs) >= 2 and (runs[-1][1] <= max_rmse) == (runs[-2][1] <= max_rmse)
        if np.isfinite(high_rmse) and low_rmse > 0 and not same_side:
            aim = np.sqrt(low_band * max_rmse)
            fraction = float(np.clip(np.log(aim / low_rmse) / np.log(high_rmse / low_rmse), 0.1, 0.9))
        q_i = float(low * (high / low) ** fraction)
    return q_i if q_i >= 1e-15 and all(q != q_i for q, _ in runs) else None


def _start(ctrl: DoeMpc, base: ClosedLoopResult, max_rmse: float) -> float:
    """``min(sqrt(q_e q_c), q_c)`` of the module docstring from the rows ``Phi_R, Phi_I`` (QP units, the information
    weighted by ``W^(1/2)``) of a new controller ``ctrl`` at ``q_I = 0`` (its rows at the start) and the information
    ``M_k`` of the ``q_I = 0`` run ``base`` (``W_e`` at ``M_e`` for D, A, E); 1 where the model gives no scale (no
    sensitivity in the predictions)."""
    qp, weight = ctrl.qp, ctrl.weight
    psi = np.asarray(base.psi).reshape(base.n_steps, len(ctrl.params), ctrl.n_outputs)
    e = max_rmse * float(np.max(base.channels.output_scale / ctrl.y_scale))  # display units -> QP units
    _, sv, vt = np.linalg.svd(qp.Phi_R, full_matrices=False)
    plan = vt[0] * e * np.sqrt(qp.Phi_R.shape[0]) / sv[0]  # |Phi_R plan|^2 = e^2 per predicted output
    m_e = base.n_steps / ctrl.horizon * ctrl.predicted_information(np.zeros(ctrl.augmented.A.shape[0]), plan)
    w_e = criterion_weight(ctrl.criterion, ctrl.prior + m_e) if lookup(ctrl.criterion).varies else weight
    s2 = float(np.mean([np.trace(w_e @ ctrl.information_increment(psi_k)) for psi_k in psi]))
    with np.errstate(divide="ignore", invalid="ignore"):
        q_c = ctrl.q_R * sv[0] ** 2 / np.linalg.norm(qp.Phi_I, 2) ** 2 * np.trace(weight @ m_e) / np.trace(w_e @ m_e)
        q_e = ctrl.q_R * e**2 / s2 if s2 > 0 else np.inf
    start = float(min(np.sqrt(q_e * q_c), q_c))
    return start if np.isfinite(start) and start > 0 else 1.0
