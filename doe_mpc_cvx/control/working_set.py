"""The optimum of a strictly convex QP from a guessed working set, confirmed by its KKT conditions.

The QP is DAQP's::

    min 1/2 z' H z + f' z   s.t.   lower <= [z; A z] <= upper

with ``H`` positive definite. A working set ``w`` (one entry per bound, then per row: ``+1`` the upper bound is
active, ``-1`` the lower one, ``0`` inactive) fixes the active bounds and rows as equalities. The variables at their
bounds are fixed there, and the equality-constrained QP in the others is one KKT solve::

    H_FF z_F + A_RF' mu_R = -f_F - H_FB z_B,      A_RF z_F = b_R - A_RB z_B,

(``F`` the free variables, ``B`` those at a bound, ``R`` the active rows), and the multipliers of the bounds are
``mu_B = -(H z + f + A_R' mu_R)_B``. If ``z`` satisfies every bound and row within the primal tolerance and each
multiplier has the sign of its side (``w_i mu_i >= 0``), these are the KKT conditions, sufficient for the unique
optimum of a strictly convex QP: it is the optimum DAQP would return from the same working set, up to round-off.
Otherwise the guess is refused and the caller solves the QP with DAQP.

Where the Hessian changes at every solve (the D-, A- and E-optimal designs, a nonlinear model), DAQP refactors
``H`` and re-adds every constraint of its working set, in operations on the full matrices; the check is one small
dense solve on the few free variables instead.
"""

from __future__ import annotations

import numpy as np


def confirmed_optimum(H: np.ndarray, f: np.ndarray, A: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                      working_set: np.ndarray, primal_tol: float) -> np.ndarray | None:
    """The QP's optimum if ``working_set`` is its optimal working set (module docstring), else None.

    ``lower`` and ``upper`` hold the bounds of ``z`` first, then those of the rows of ``A``."""
    n = H.shape[0]
    on_bounds = working_set[:n]
    free = np.flatnonzero(on_bounds == 0)
    rows = np.flatnonzero(working_set[n:])
    n_free, n_rows = free.size, rows.size
    if n_rows > n_free:
        return None
    z = np.where(on_bounds > 0, upper[:n], lower[:n])
    gradient = f
    if n_free:
        z[free] = 0.0
        A_rows = A[rows]
        kkt = np.zeros((n_free + n_rows, n_free + n_rows))
        kkt[:n_free, :n_free] = H[np.ix_(free, free)]
        kkt[n_free:, :n_free] = A_free = A_rows[:, free]
        kkt[:n_free, n_free:] = A_free.T
        b_rows = np.where(working_set[n + rows] > 0, upper[n + rows], lower[n + rows])
        rhs = np.concatenate((-f[free] - H[free] @ z, b_rows - A_rows @ z))
        try:
            solution = np.linalg.solve(kkt, rhs)
        except np.linalg.LinAlgError:
            return None
        z[free] = solution[:n_free]
        mu_rows = solution[n_free:]
        if n_rows:
            if not (working_set[n + rows] * mu_rows).min() >= 0.0:  # written so that NaN fails too
                return None
            gradient = f + A_rows.T @ mu_rows
    if not (on_bounds * (H @ z + gradient)).max() <= 0.0:  # a bound's multiplier mu_B = -(H z + f + A_R' mu_R)_B
        return None
    values = np.concatenate((z, A @ z))
    if not ((values - lower).min() >= -primal_tol and (upper - values).min() >= -primal_tol):
        return None
    return z
