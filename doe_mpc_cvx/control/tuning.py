"""``q_I`` from a tracking tolerance: the information weight that spends the tracking error the user accepts.

``q_I`` has no natural scale for a new model, so :func:`information_weight_for_rmse` finds it by short closed-loop
runs: the RMSE of ``q_I = 0`` first (if it already exceeds the tolerance, no design can do better), then a start
from the rule of thumb below, steps of 10x up or down until the tolerance is bracketed, and bisection in
``log q_I`` until the RMSE lies within ``[(1 - tolerance) max_rmse, max_rmse]``. The answer is cached by the
settings' digest. (The RMSE need not grow monotonically with ``q_I``: the bisection finds one crossing.)

Rule of thumb (the start): the information term ``q_I tr(M_pred)`` and the tracking term ``q_R |e|^2`` of a sample
are of the same size when ``q_I = q_R e^2 / s^2``, with ``e`` the tolerated error in QP units (``y_scale``: kPa for
the cathode) and ``s^2`` the mean relative, noise-whitened squared sensitivity ``sum_i (theta_i dy/dtheta_i /
sigma)^2`` along the ``q_I = 0`` run. It is a start, not an answer: the design's own excitation raises ``s``, so
the answer usually lies one or two decades above it (docs/method.md gives measured cases).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import ControllerError
from ..files import atomic_write
from ..keys import array_digest, digest, model_fingerprint
from ..models import LinearGreyBoxModel
from .closed_loop import InputStep, run_closed_loop
from .controller import DoeMpc
from .result import ClosedLoopResult

#: Version of the cached answers (bumped when the search changes).
TUNING_CACHE_VERSION = 1


@dataclass(frozen=True)
class InformationWeight:
    """The chosen ``q_I`` with the tracking RMSE it gives, and every ``(q_I, rmse)`` tried.

    ``rmse`` is the largest per-output RMSE in the ModelInfo display units (kPa for the cathode).
    ``within_tolerance`` is False when the runs ran out before the RMSE fell in the band (``q_I`` is then the
    largest tried whose RMSE stays below ``max_rmse``).
    """

    q_I: float
    rmse: float
    max_rmse: float
    start: float
    runs: tuple[tuple[float, float], ...]
    within_tolerance: bool
    from_cache: bool = False


def information_weight_for_rmse(
    model: LinearGreyBoxModel,
    max_rmse: float,
    reference: np.ndarray | None = None,
    n_steps: int | None = None,
    tolerance: float = 0.1,
    plant: LinearGreyBoxModel | None = None,
    cache_dir: Path | None = None,
    max_runs: int = 25,
    controller: Mapping[str, object] | None = None,
    disturbance: InputStep | None = None,
) -> InformationWeight:
    """The ``q_I`` whose closed loop tracks with an RMSE within ``[(1 - tolerance) max_rmse, max_rmse]``.

    Parameters
    ----------
    model
        The controller's model.
    max_rmse
        The tracking RMSE the experiment may use, in the outputs' display units (ModelInfo ``output_units``;
        kPa for the cathode); with several outputs the largest per-output RMSE counts.
    reference, n_steps
        The experiment of the short runs (as in :func:`~doe_mpc_cvx.control.closed_loop.run_closed_loop`); a few hundred
        samples of the real reference are usually enough.
    tolerance
        Relative width of the accepted band below ``max_rmse`` (0.1: within 10 %).
    plant
        The simulated plant (default the model).
    cache_dir
        Folder for the answer (``<digest>.json``, written atomically); a cached answer is returned without runs.
    max_runs
        Budget of closed-loop runs.
    controller
        Further :class:`~doe_mpc_cvx.control.controller.DoeMpc` keywords (``param``, ``horizon``, ``r``, ``sigma``,
        ``dt``, ...).
    disturbance
        The input disturbance of the short runs (as in :func:`~doe_mpc_cvx.control.closed_loop.run_closed_loop`).
    """
    if not (np.isfinite(max_rmse) and max_rmse > 0):
        raise ControllerError(f"max_rmse = {max_rmse!r} must be a positive tracking RMSE in output units")
    if not 0 < tolerance < 1:
        raise ControllerError(f"tolerance = {tolerance!r} must be in (0, 1), e.g. 0.1 for within 10 %")
    kwargs = dict(controller or {})
    if "q_I" in kwargs:
        raise ControllerError("controller must not give q_I: it is what information_weight_for_rmse chooses")
    path = None
    if cache_dir is not None:
        digest = _digest(model, max_rmse, reference, n_steps, tolerance, plant, kwargs, disturbance)
        path = Path(cache_dir) / f"{digest}.json"
        if path.exists():
            record = json.loads(path.read_text())
            record["runs"] = tuple(tuple(run) for run in record["runs"])
            return InformationWeight(**{**record, "from_cache": True})

    runs: list[tuple[float, float]] = []

    def rmse_at(q_i: float) -> tuple[float, ClosedLoopResult]:
        ctrl = DoeMpc(model, q_I=q_i, **kwargs)  # type: ignore[arg-type]
        res = run_closed_loop(model, ctrl, disturbance, reference=reference, n_steps=n_steps, plant=plant)
        value = float(np.max(res.tracking_rmse_display))
        runs.append((q_i, value))
        return value, res

    base, base_res = rmse_at(0.0)
    if base > max_rmse:
        raise ControllerError(f"even q_I = 0 tracks with RMSE {base:.4g} > max_rmse = {max_rmse:g}: the reference "
                              "cannot be followed this closely; raise max_rmse or soften the reference")
    start = _rule_of_thumb(model, max_rmse, base_res, kwargs)
    low_band = (1.0 - tolerance) * max_rmse
    below, above = 0.0, np.inf  # largest q_I with rmse <= max_rmse, smallest with rmse > max_rmse
    q_i = start
    chosen: tuple[float, float] | None = None
    while len(runs) < max_runs:
        value, _ = rmse_at(q_i)
        if low_band <= value <= max_rmse:
            chosen = (q_i, value)
            break
        if value < low_band:
            below = max(below, q_i)
        else:
            above = min(above, q_i)
        if np.isinf(above):
            q_i *= 10.0
        elif below == 0.0:
            q_i /= 10.0
        else:
            q_i = float(np.sqrt(below * above))
        if q_i > 1e15 or q_i < 1e-15:
            break
    within = chosen is not None
    if chosen is None:
        admissible = [run for run in runs if run[1] <= max_rmse]
        chosen = max(admissible, key=lambda run: run[0])
    answer = InformationWeight(q_I=chosen[0], rmse=chosen[1], max_rmse=float(max_rmse), start=float(start),
                               runs=tuple(runs), within_tolerance=within)
    if path is not None:
        record = asdict(answer)
        record.pop("from_cache")
        atomic_write(path, lambda tmp: tmp.write_text(json.dumps(record, indent=1)))
    return answer


def _rule_of_thumb(model: LinearGreyBoxModel, max_rmse: float, base: ClosedLoopResult,
                   kwargs: Mapping[str, object]) -> float:
    """``q_R e^2 / s^2`` (module docstring) from the ``q_I = 0`` run's sensitivities."""
    ctrl = DoeMpc(model, q_I=0.0, **kwargs)  # type: ignore[arg-type]
    n_p = len(ctrl.params)
    psi = np.asarray(base.psi).reshape(base.n_steps, n_p, ctrl.n_outputs)
    s2 = float(np.mean([np.trace(ctrl.information_increment(psi_k)) for psi_k in psi]))
    scale = float(np.max(base.channels.output_scale / ctrl.y_scale))  # display units -> QP units
    e2 = (max_rmse * scale) ** 2
    return float(ctrl.q_R * e2 / s2) if s2 > 0 else 1.0


def _digest(model: LinearGreyBoxModel, max_rmse: float, reference: np.ndarray | None, n_steps: int | None,
            tolerance: float, plant: LinearGreyBoxModel | None, kwargs: Mapping[str, object],
            disturbance: InputStep | None) -> str:
    """The answer's cache key (:mod:`doe_mpc_cvx.keys`): the search's settings and the models by their numbers."""
    return digest({
        "tuning_version": TUNING_CACHE_VERSION, "max_rmse": float(max_rmse), "n_steps": n_steps,
        "tolerance": float(tolerance), "disturbance": disturbance, "controller": dict(kwargs),
        "model": model_fingerprint(model), "plant": model_fingerprint(plant or model),
        "reference": None if reference is None else array_digest(reference),
    })
