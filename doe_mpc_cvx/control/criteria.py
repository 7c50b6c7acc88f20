"""The optimality criteria of the information term: the one place that states what each criterion weighs.

The controller maximises ``q_I tr(W M_pred)``, the criterion linearised at the information ``M0`` it expects
(docs/method.md). Each criterion is one row of :data:`CRITERION_TABLE`: the weight ``W`` it gives at a (relative,
noise-whitened) Fisher-information matrix, and whether ``W`` changes with the information (then the controller
recomputes it every step and needs a positive definite prior).

======== ===================================== ======================
name     ``W`` at the information ``M``        changes with ``M``
======== ===================================== ======================
trace    ``diag(weights)`` (default ``I``)     no
D        ``M^-1`` (gradient of ``log det M``)  yes
A        ``M^-2 / tr(M^-1)``                   yes
E        ``v v' / lambda_min`` (``v``: its     yes
         eigenvector)
======== ===================================== ======================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..errors import ControllerError

__all__ = ["CRITERIA", "CRITERION_TABLE", "Criterion", "InformationCriterion", "criterion_weight", "prior_matrix"]

Criterion = Literal["trace", "D", "A", "E"]


@dataclass(frozen=True)
class InformationCriterion:
    """One optimality criterion: ``weight(fim, weights)`` is its linearised weight ``W`` at the information ``fim``
    (``weights``: the per-parameter weights, used by the trace criterion only); ``varies``: ``W`` depends on
    ``fim`` (recomputed every step, and ``fim`` must be positive definite)."""

    weight: Callable[[np.ndarray, np.ndarray | None], np.ndarray]
    varies: bool


def _trace(fim: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    return np.diag(np.ones(fim.shape[0]) if weights is None else weights)


def _eigen(fim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues and vectors of a positive definite information (the prior, checked by :func:`prior_matrix`, plus
    information). Where its smallest eigenvalues are lost in the rounding of the largest one (a cond beyond 1e16:
    a sum of positive semidefinite terms then comes out with eigenvalues down to ``-P eps lam_max``), they are taken
    at that level."""
    lam, vec = np.linalg.eigh(fim)
    if lam[0] <= 0:
        floor = lam[-1] * lam.size * np.finfo(float).eps
        if not lam[0] >= -floor or floor <= 0:
            raise ControllerError(f"the information matrix is singular (smallest eigenvalue {lam[0]:.3g}); "
                                  "use a positive prior for the D-, A- and E-criteria")
        lam = np.maximum(lam, floor)
    return lam, vec


def _d_optimal(fim: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    lam, vec = _eigen(fim)
    return (vec / lam) @ vec.T


def _a_optimal(fim: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    lam, vec = _eigen(fim)
    return (vec / lam**2) @ vec.T / np.sum(1.0 / lam)


def _e_optimal(fim: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    lam, vec = _eigen(fim)
    return np.outer(vec[:, 0], vec[:, 0]) / lam[0]


#: The criteria by name (module docstring); :class:`~doe_mpc_cvx.control.controller.DoeMpc` accepts any key.
CRITERION_TABLE: dict[str, InformationCriterion] = {
    "trace": InformationCriterion(_trace, varies=False),
    "D": InformationCriterion(_d_optimal, varies=True),
    "A": InformationCriterion(_a_optimal, varies=True),
    "E": InformationCriterion(_e_optimal, varies=True),
}
#: The built-in criteria's names.
CRITERIA: tuple[str, ...] = tuple(CRITERION_TABLE)


def lookup(criterion: str) -> InformationCriterion:
    """The criterion named ``criterion``, or a :class:`~doe_mpc_cvx.errors.ControllerError` listing the names."""
    if not isinstance(criterion, str) or criterion not in CRITERION_TABLE:
        raise ControllerError(f"criterion = {criterion!r}: use one of {', '.join(CRITERION_TABLE)}")
    return CRITERION_TABLE[criterion]


def criterion_weight(criterion: str, fim: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The weight ``W`` of the linearised criterion at the (relative) information ``fim`` (module table)."""
    return lookup(criterion).weight(fim, weights)


def prior_matrix(prior: float | np.ndarray, n_params: int, criterion: str) -> np.ndarray:
    """The prior information as a (P, P) matrix (a number ``s`` is ``s I``), checked: symmetric, positive
    semidefinite, and positive definite for a criterion whose weight changes with the information."""
    arr = np.asarray(prior, dtype=float)
    matrix = arr * np.eye(n_params) if arr.ndim == 0 else arr
    if matrix.shape != (n_params, n_params) or not np.all(np.isfinite(matrix)) or not np.allclose(matrix, matrix.T):
        raise ControllerError(f"prior must be a number or a symmetric {n_params}x{n_params} matrix (got {arr.shape})")
    lam = np.linalg.eigvalsh(matrix)
    if lam[0] < 0 or (lookup(criterion).varies and lam[0] <= 0):
        raise ControllerError(f"prior has smallest eigenvalue {lam[0]:.3g}: it must be positive definite for the "
                              "D-, A- and E-criteria (and positive semidefinite)")
    return matrix
