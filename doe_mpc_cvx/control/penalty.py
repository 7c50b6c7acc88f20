"""The input-increment penalty ``r``: its bound ``r_min``, its choice and the Hessian it makes, stated once.

Under ``convexify="fold"`` (the paper's eq. 21) the information term is folded into the Hessian
``Phi' Q Phi + r I``, positive definite only for ``r > r_min = max(0, -lambda_min(Phi' Q Phi))``; ``r`` is
``"auto"`` (just above ``r_min``), a multiple of ``r_min`` (:class:`RMinFactor`), ``"spectral"`` (a matrix ``R``
with the same margin in every concave direction) or a number above ``r_min``. Under ``convexify="tangent"`` the
Hessian holds only the tracking term, and ``r`` is a plain move penalty ``>= 0`` (``"auto"``: 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg

from ..errors import ControllerError, HessianNotPositiveDefiniteError

__all__ = ["R_AUTO_FACTOR", "R_AUTO_FLOOR", "PenaltyChoice", "RMinFactor", "choose_r", "penalised_hessian", "r_min"]

#: ``r = "auto"`` gives ``R_AUTO_FACTOR * r_min + R_AUTO_FLOOR * lambda_max(q_R Phi_R' Phi_R)``, so the Hessian's
#: smallest eigenvalue is at least 0.1 % of ``r_min`` plus 1e-6 of the tracking term's largest one.
R_AUTO_FACTOR = 1.001
R_AUTO_FLOOR = 1e-6


@dataclass(frozen=True)
class RMinFactor:
    """Input-increment penalty as a multiple of ``r_min``: ``r = factor * r_min + R_AUTO_FLOOR * lambda_max``.

    ``r = "auto"`` is ``RMinFactor(R_AUTO_FACTOR)``. The floor keeps ``H`` positive definite when ``r_min = 0``
    (``q_I = 0``), so any ``factor > 1`` gives a convex QP.
    """

    factor: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.factor) and self.factor > 1.0):
            raise ControllerError(f"r_min_factor = {self.factor!r} must be a number above 1 (r must exceed r_min)")


PenaltyChoice = float | Literal["auto", "spectral"] | RMinFactor


def r_min(tracking: np.ndarray, tracking_lambda_max: float, info_rows: np.ndarray, q_I: float, q_R: float, dt: float,
          horizon: int) -> tuple[float, np.ndarray, float, np.ndarray]:
    """The paper's bound ``r_min`` for the weighted information rows ``info_rows`` (the folded ``Phi' Q Phi`` is
    ``tracking - q_I info_rows' info_rows``), that folded matrix, ``lambda_max`` of the tracking term (given:
    ``tracking_lambda_max``; of the folded matrix where ``q_R = 0``), the scale of the floor, and the folded
    matrix's eigenvalues (ascending; :func:`penalised_hessian`'s spectral ``R`` takes them)."""
    with np.errstate(over="ignore", invalid="ignore"):
        folded = tracking - q_I * info_rows.T @ info_rows
    if not np.all(np.isfinite(folded)):
        raise ControllerError(f"q_I = {q_I:.6g} times the squared sensitivities overflows double precision: "
                              "lower q_I (the information weight per squared y_scale unit of relative output "
                              "sensitivity) or rescale y_scale and sigma (both in the model's output units)")
    lam = np.linalg.eigvalsh(folded)
    lam_max_tracking = tracking_lambda_max if q_R > 0 else float(abs(lam).max())
    if lam_max_tracking == 0.0:
        raise ControllerError("the model's output does not respond to the input within the horizon (every "
                              "predicted output increment is 0): check the model's parameters and time constants "
                              f"against dt = {dt:g} s and horizon = {horizon}")
    return max(0.0, float(-lam[0])), folded, lam_max_tracking, lam


def choose_r(given: PenaltyChoice, convexify: str, bound: float, floor: float, *, strict: bool = True) -> float:
    """The scalar ``r`` for the user's choice ``given`` at the bound ``r_min = bound`` and the floor
    ``R_AUTO_FLOOR lambda_max``.

    ``strict`` (at construction): a number that does not exceed ``r_min`` under the fold is refused
    (:class:`~doe_mpc_cvx.errors.HessianNotPositiveDefiniteError`); otherwise (a step whose ``r_min`` moved) it is a
    floor and the automatic value is used. Under the tangent method ``r`` does not depend on ``r_min``.
    """
    if convexify == "tangent":
        if given == "auto":
            return 0.0
        if isinstance(given, str | RMinFactor | bool) or not (np.isfinite(given) and given >= 0):
            raise ControllerError(f"r = {given!r}: with convexify='tangent' r is a plain move penalty, a finite "
                                  "number >= 0 or 'auto' (0); r_min factors and 'spectral' belong to convexify='fold'")
        return float(given)
    if isinstance(given, bool) or (not isinstance(given, str | RMinFactor) and not np.isfinite(given)):
        raise ControllerError(f"r = {given!r} must be a finite number above r_min = {bound:.6g}, 'auto', "
                              "'spectral' or an r_min factor")
    if isinstance(given, str) and given not in ("auto", "spectral"):
        raise ControllerError(f"r = {given!r}: use 'auto', 'spectral' or a number above r_min = {bound:.6g}")
    if not isinstance(given, str | RMinFactor):
        if given > bound:
            return float(given)
        if strict:
            raise HessianNotPositiveDefiniteError(float(given), bound)
    factor = given.factor if isinstance(given, RMinFactor) else R_AUTO_FACTOR
    return factor * bound + floor


def penalised_hessian(folded: np.ndarray, tracking: np.ndarray, r: float, floor: float, convexify: str,
                      lam: np.ndarray | None) -> np.ndarray:
    """``H`` of the QP: the folded ``Phi' Q Phi + r I`` (paper eq. 21); with the folded matrix's eigenvalues
    ``lam`` (``r="spectral"``, from :func:`r_min`) that matrix with each concave direction compensated by itself;
    under the tangent method the tracking term plus ``r I`` and the floor (the information term is then linear, in
    ``g``).

    The spectral ``H = sum_i margin_i v_i v_i' + floor I`` (``margin_i = lam_i``, or ``(R_AUTO_FACTOR - 1) |lam_i|``
    where ``lam_i < 0``) is written ``a folded + floor I + sum_S (margin_i - a lam_i) v_i v_i'`` with ``a = 1`` and
    ``S`` the concave directions, or ``a = 1 - R_AUTO_FACTOR`` and ``S`` the convex ones, whichever ``S`` is
    smaller: only its eigenvectors are computed (none where every direction is concave, as in the cathode's
    several-parameter designs at a large ``q_I``)."""
    n = tracking.shape[0]
    if convexify == "tangent":
        return tracking + (r + floor) * np.eye(n)
    if lam is None:
        return folded + r * np.eye(n)
    n_concave = int(np.searchsorted(lam, 0.0))
    a, first, last = (1.0, 0, n_concave) if 2 * n_concave <= n else (1.0 - R_AUTO_FACTOR, n_concave, n)
    hessian = a * folded + floor * np.eye(n)
    if first < last:
        lam_s, vectors = scipy.linalg.eigh(folded, subset_by_index=(first, last - 1), check_finite=False)
        margin = np.where(lam_s < 0, (R_AUTO_FACTOR - 1.0) * -lam_s, lam_s)
        hessian += (vectors * (margin - a * lam_s)) @ vectors.T
    return hessian
