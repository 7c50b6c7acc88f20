"""A compiled cvxpy QP solved fast by a warm-started dense active-set solver (DAQP).

cvxpy stays the one statement of the problem. :class:`FastQp` reads, once, the parametrized program cvxpy compiles
for a DPP quadratic program (``problem.get_problem_data(...)["param_prob"]``)::

    min 1/2 x' P x + q(p)' x   s.t.   A_eq x + b_eq(p) = 0,   A_in x + b_in(p) >= 0,   lb(p) <= x <= ub(p)

where ``p`` stacks every :class:`cvxpy.Parameter` value (and a trailing 1) and ``q``, ``b_eq``, ``b_in``, ``lb``,
``ub`` are affine in ``p`` (exact sparse maps from cvxpy's tensors). ``P``, ``A_eq`` and ``A_in`` must not depend
on a Parameter. It then reduces the program, still exactly and still affinely in ``p``:

1. the equality constraints are eliminated by a variable partition (cvxpy's auxiliary, unbounded variables are
   preferred as the eliminated ones, so the remaining variables keep their simple bounds);
2. auxiliary variables that cvxpy introduced and that carry no cost (epigraph variables of ``abs``, ``max``, ...)
   are removed by Fourier-Motzkin elimination when that does not add rows (``|x| <= t, t <= c`` becomes
   ``-c <= x <= c``);
3. a row on a single variable becomes that variable's simple bound where it has none on that side (DAQP treats
   bounds far more cheaply than rows), and the remaining rows are scaled to unit norm.

The reduced QP (a handful of dense matrices) is set up once in a persistent :class:`daqp.Model`; a solve maps the
Parameter values to the linear term and the bounds (two matrix-vector products), updates the model and solves it
from the previous working set. The cost per solve is then the active-set iterations themselves.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass

import cvxpy as cp
import daqp
import numpy as np
import scipy.sparse as sp

from .errors import ControllerError

#: DAQP exit flags and the cvxpy status each one stands for (DAQP documentation, "exitflag").
DAQP_STATUS = {
    1: cp.OPTIMAL,
    2: cp.OPTIMAL,  # soft optimal: only with soft constraints, which are not used here
    -1: cp.INFEASIBLE,
    -2: "solver_error: cycling",
    -3: cp.UNBOUNDED,
    -4: cp.USER_LIMIT,
    -5: "solver_error: nonconvex",
    -6: cp.INFEASIBLE,
    -7: cp.USER_LIMIT,  # time limit reached
}
#: Relative tolerance below which a coefficient counts as zero during the reduction.
ZERO_TOL = 1e-12
#: DAQP treats bounds at or beyond this magnitude as absent.
DAQP_INF = 1e30


@dataclass(frozen=True)
class DenseQp:
    """The reduced QP in DAQP's form ``min 1/2 z' H z + f' z`` s.t. ``lower <= [z; A z] <= upper``.

    The first ``H.shape[0]`` entries of ``lower`` and ``upper`` are simple bounds on ``z``, the rest refer to the
    rows of ``A``. Values are those of the Parameters when it was made (:meth:`FastQp.dense_qp`).
    """

    H: np.ndarray
    f: np.ndarray
    A: np.ndarray
    upper: np.ndarray
    lower: np.ndarray


@dataclass(frozen=True)
class FastSolution:
    """The outcome of one :meth:`FastQp.solve`: cvxpy-style status, and the reduced primal solution ``z``."""

    status: str
    ok: bool
    iterations: int
    solve_time_s: float
    z: np.ndarray
    param_vector: np.ndarray


class FastQp:
    """A DPP cvxpy QP compiled once and solved by a persistent, warm-started DAQP model.

    Parameters
    ----------
    problem
        A DPP cvxpy problem that cvxpy canonicalises to a QP (quadratic objective, affine constraints), whose
        Parameters enter only the linear term and the right-hand sides of constraints and bounds. Every
        Parameter must have a value at construction (any value; it fixes nothing).
    primal_tol
        DAQP's primal feasibility tolerance.
    iter_limit
        DAQP's iteration limit; a solve that reaches it reports ``user_limit`` and ``ok=False``.
    time_limit_s
        DAQP's wall-clock limit per solve in seconds (default none); a solve that reaches it reports ``user_limit``.

    Raises
    ------
    ControllerError
        If the problem is not DPP, is not a QP, or a Parameter multiplies a variable (then use cvxpy itself).
    """

    def __init__(
        self, problem: cp.Problem, primal_tol: float = 1e-9, iter_limit: int = 1000, time_limit_s: float | None = None,
    ) -> None:
        if not problem.is_dpp():
            raise ControllerError("the fast backend needs a DPP problem (see cvxpy's DPP rules); use backend='cvxpy'")
        unset = [p for p in problem.parameters() if p.value is None]
        for param in unset:  # any value does: only the affine maps are read, not the data at these values
            param.value = np.zeros(param.shape)
        try:
            data, _, _ = problem.get_problem_data(solver=cp.DAQP)
        except cp.error.SolverError as exc:
            raise ControllerError(f"the fast backend needs a QP; cvxpy says: {exc}; use backend='cvxpy'") from None
        finally:
            for param in unset:
                param.value = None
        prog = data[cp.settings.PARAM_PROB]
        self.problem = problem
        self._parameters = list(prog.parameters)
        self._param_cols = [(p, prog.param_id_to_col[p.id], p.size) for p in self._parameters]
        self._n_params = prog.total_param_size + 1
        user_ids = {v.id for v in problem.variables()}
        self._var_cols = {vid: (col, prog.id_to_var[vid].size) for vid, col in prog.var_id_to_col.items()}
        n = prog.x.size
        user = np.zeros(n, dtype=bool)
        for vid, (col, size) in self._var_cols.items():
            user[col : col + size] = vid in user_ids
        P, q_map, A, b_map, lb_map, ub_map = _affine_program(prog, n)
        n_eq = prog.cone_dims.zero
        reduced = _Reduction.from_program(P, q_map, A, b_map, lb_map, ub_map, n_eq, user)
        self._reduction = reduced
        # sparse maps from (z, p) to each user variable: single-threaded and cheap, where a dense BLAS product would
        # wake (multi-threaded) BLAS at every step, which on a loaded 2-core machine costs milliseconds at N = 400
        self._recovery = {
            vid: (sp.csr_array(reduced.x_from_z[col : col + size]), sp.csr_array(reduced.x_from_p[col : col + size]))
            for vid, (col, size) in self._var_cols.items() if vid in user_ids
        }
        self._n_z = reduced.H.shape[0]
        # one sparse product gives the linear term, the lower bounds of z and rows, and the upper bounds of z
        self._data_map = sp.csr_array(np.vstack([reduced.f_map, reduced.lb_map, reduced.row_map, reduced.ub_map]))
        self._split = (self._n_z, 2 * self._n_z + reduced.A.shape[0])
        self._model = daqp.Model()
        self._model.settings = {**self._model.settings, "primal_tol": primal_tol, "iter_limit": iter_limit,
                                "time_limit": time_limit_s or 0.0}  # DAQP: 0 means no limit
        self._upper = np.full(self._n_z + reduced.A.shape[0], DAQP_INF)
        qp = self.dense_qp(np.eye(self._n_params)[-1])
        exitflag, _ = self._model.setup(qp.H, qp.f, qp.A, qp.upper, qp.lower)
        if exitflag < 0:
            raise ControllerError(f"DAQP could not set up the reduced QP (exit flag {exitflag}); use backend='cvxpy'")

    # --- per solve ------------------------------------------------------------------------------------------
    def param_vector(self) -> np.ndarray:
        """The current Parameter values stacked as cvxpy does (column-major), with a trailing 1."""
        vec = np.empty(self._n_params)
        vec[-1] = 1.0
        for param, col, size in self._param_cols:
            value = param.value
            if value is None:
                raise ControllerError(f"parameter {param.name()!r} has no value; set it before solving")
            vec[col : col + size] = np.ravel(value, order="F")
        return vec

    def dense_qp(self, param_vector: np.ndarray | None = None) -> DenseQp:
        """The reduced QP at the given (default: current) Parameter values, for raw-solver comparisons."""
        f, lower, upper = self._data(self.param_vector() if param_vector is None else param_vector)
        red = self._reduction
        return DenseQp(H=red.H, f=f, A=red.A, upper=upper, lower=lower)

    def _data(self, param_vector: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """DAQP's ``f``, ``blower`` and ``bupper`` at a parameter vector (views into one product and a buffer)."""
        out = self._data_map @ param_vector
        n_z, n_lower = self._split
        upper = self._upper.copy()
        upper[:n_z] = out[n_lower:]
        return out[:n_z], out[n_z:n_lower], upper

    def solve(self) -> FastSolution:
        """Solve at the current Parameter values from the previous working set; never raises on solver failure."""
        start = time.perf_counter()
        vec = self.param_vector()
        red = self._reduction
        f, lower, upper = self._data(vec)
        failed = None
        if not (np.all(np.isfinite(f)) and not np.isnan(lower).any() and not np.isnan(upper).any()):
            failed = "invalid_data: a Parameter value makes the linear term infinite or a bound NaN"
        elif red.conditions.shape[0] and np.any(red.conditions @ vec < -red.condition_tol):
            failed = cp.INFEASIBLE
        if failed is not None:
            return FastSolution(failed, False, 0, time.perf_counter() - start, np.full(self._n_z, np.nan), vec)
        self._model.update(f=f, bupper=upper, blower=lower)
        z, _, exitflag, info = self._model.solve()
        elapsed = time.perf_counter() - start
        status = DAQP_STATUS.get(int(exitflag), f"solver_error: DAQP exit flag {exitflag}")
        z = np.asarray(z, dtype=float)
        ok = status == cp.OPTIMAL and bool(np.all(np.isfinite(z)))
        return FastSolution(status, ok, int(info["iterations"]), elapsed, z, vec)

    def value(self, variable: cp.Variable, solution: FastSolution) -> np.ndarray:
        """The value of one of the problem's variables at a solution (shape of the variable, column-major)."""
        if variable.id not in self._recovery:
            raise ControllerError(f"variable {variable.name()!r} is not a variable of this problem")
        from_z, from_p = self._recovery[variable.id]
        flat = from_z @ solution.z + from_p @ solution.param_vector
        return np.reshape(flat, variable.shape, order="F")


def _affine_program(
    prog: object, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``P``, ``[q; d]`` map, ``A``, ``b`` map, ``lb`` map and ``ub`` map of cvxpy's parametrized QP."""
    n_con = prog.constr_size
    a_tensor = sp.csc_array(prog.A)
    p_tensor = sp.csc_array(prog.P)
    if a_tensor[: n * n_con, :-1].nnz or p_tensor[:, :-1].nnz:
        names = ", ".join(p.name() for p in prog.parameters)
        raise ControllerError(
            "the fast backend needs Parameters only in the linear term and the constraint right-hand sides; "
            f"one of ({names}) multiplies a variable; use backend='cvxpy'"
        )
    P = p_tensor[:, [-1]].toarray().reshape((n, n), order="F")
    A = a_tensor[: n * n_con, [-1]].toarray().reshape((n_con, n), order="F")
    b_map = a_tensor[n * n_con :, :].toarray()
    q_map = sp.csr_array(prog.q).toarray()[:n]
    n_cols = prog.total_param_size + 1
    lb_map = _bound_map(prog.lb_tensor, prog.lower_bounds, n, n_cols, -np.inf)
    ub_map = _bound_map(prog.ub_tensor, prog.upper_bounds, n, n_cols, np.inf)
    return P, q_map, A, b_map, lb_map, ub_map


def _bound_map(tensor: object, constant: np.ndarray | None, n: int, n_cols: int, default: float) -> np.ndarray:
    """Affine map from the parameter vector to variable bounds (a constant bound sits in the last column)."""
    if tensor is not None:
        out = sp.csr_array(tensor).toarray()
    else:
        out = np.zeros((n, n_cols))
        out[:, -1] = default if constant is None else constant
    out[:, -1] = np.clip(out[:, -1], -DAQP_INF, DAQP_INF)
    return out


@dataclass(frozen=True)
class _Reduction:
    """The reduced QP in ``z`` with ``x = x_from_z z + x_from_p p`` and every data vector affine in ``p``.

    ``lb_map p <= z <= ub_map p`` (simple bounds) and ``A z >= row_map p`` (rows); ``conditions p >= 0`` are rows
    left without variables, which the Parameters alone must satisfy.
    """

    H: np.ndarray
    f_map: np.ndarray
    A: np.ndarray
    row_map: np.ndarray
    lb_map: np.ndarray
    ub_map: np.ndarray
    x_from_z: np.ndarray
    x_from_p: np.ndarray
    conditions: np.ndarray
    condition_tol: float

    @classmethod
    def from_program(
        cls,
        P: np.ndarray,
        q_map: np.ndarray,
        A: np.ndarray,
        b_map: np.ndarray,
        lb_map: np.ndarray,
        ub_map: np.ndarray,
        n_eq: int,
        user: np.ndarray,
    ) -> _Reduction:
        n = P.shape[0]
        has_lb = (np.abs(lb_map[:, -1]) < DAQP_INF) | (lb_map[:, :-1] != 0).any(axis=1)
        has_ub = (np.abs(ub_map[:, -1]) < DAQP_INF) | (ub_map[:, :-1] != 0).any(axis=1)
        bounded = has_lb | has_ub
        # 1. equalities A_eq x + b_eq(p) = 0: x_B = -A_B^-1 (A_N x_N + b_eq(p)), unbounded auxiliaries first
        basis = _pick_basis(A[:n_eq], np.lexsort((user, bounded)))
        free = np.setdiff1d(np.arange(n), basis)
        x_from_z = np.zeros((n, free.size))
        x_from_z[free, np.arange(free.size)] = 1.0
        x_from_p = np.zeros((n, b_map.shape[1]))
        if basis.size:
            a_b_inv = np.linalg.inv(A[:n_eq][:, basis])
            x_from_z[basis] = -a_b_inv @ A[:n_eq][:, free]
            x_from_p[basis] = -a_b_inv @ b_map[:n_eq]
        # rows G z + h(p) >= 0: inequalities, then bounds of eliminated variables
        lb_rows, ub_rows = basis[has_lb[basis]], basis[has_ub[basis]]
        A_in = sp.csr_array(A[n_eq:])  # cvxpy's rows are sparse: the products below are the bulk of the work
        G = np.vstack([A_in @ x_from_z, x_from_z[lb_rows], -x_from_z[ub_rows]])
        h = np.vstack([b_map[n_eq:] + A_in @ x_from_p, x_from_p[lb_rows] - lb_map[lb_rows],
                       ub_map[ub_rows] - x_from_p[ub_rows]])
        H = x_from_z.T @ P @ x_from_z
        f_map = x_from_z.T @ (q_map + P @ x_from_p)
        z_lb, z_ub = lb_map[free], ub_map[free]
        # 2. Fourier-Motzkin on cost-free auxiliaries that no user variable depends on
        scale_h = np.abs(H).max(initial=1.0)
        candidates = np.flatnonzero(~user[free] & ~x_from_z[user].any(axis=0)
                                    & ~(np.abs(H) > ZERO_TOL * scale_h).any(axis=1) & ~f_map.any(axis=1))
        G, h, removed = _eliminate_auxiliaries(G, h, candidates, z_lb, z_ub, has_lb[free], has_ub[free])
        keep = ~removed
        has_lb[free[removed]] = has_ub[free[removed]] = False
        # 3. rows without variables are conditions on p alone; a row on one variable becomes its simple bound
        #    where it has none on that side; the other rows are scaled to unit norm
        G, z_lb, z_ub, z_has_lb, z_has_ub = G[:, keep], z_lb[keep], z_ub[keep], has_lb[free][keep], has_ub[free][keep]
        nonzero = np.abs(G) > ZERO_TOL * np.abs(G).max(initial=1.0)
        counts = nonzero.sum(axis=1)
        conditions = h[counts == 0]
        as_bound = np.zeros(G.shape[0], dtype=bool)
        for i in np.flatnonzero(counts == 1):
            j = int(np.flatnonzero(nonzero[i])[0])
            coef = G[i, j]
            bound, exists = (z_lb, z_has_lb) if coef > 0 else (z_ub, z_has_ub)
            if not exists[j]:
                bound[j] = -h[i] / coef  # coef z_j + h(p) >= 0
                exists[j] = as_bound[i] = True
        rows = (counts > 0) & ~as_bound
        G, h = G[rows], h[rows]
        norms = np.linalg.norm(G, axis=1)
        return cls(
            H=H[np.ix_(keep, keep)],
            f_map=f_map[keep],
            A=G / norms[:, None],
            row_map=-h / norms[:, None],
            lb_map=z_lb,
            ub_map=z_ub,
            x_from_z=x_from_z[:, keep],
            x_from_p=x_from_p,
            conditions=conditions,
            condition_tol=1e-9 * max(1.0, float(np.abs(conditions).max(initial=0.0))),
        )


def _eliminate_auxiliaries(
    G: np.ndarray, h: np.ndarray, candidates: np.ndarray, lb: np.ndarray, ub: np.ndarray, has_lb: np.ndarray,
    has_ub: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fourier-Motzkin elimination of the ``candidates`` among ``z`` from ``G z + h(p) >= 0``, in bulk.

    A candidate is eliminated only when that does not add rows (``n_pos * n_neg <= n_pos + n_neg`` of the rows
    on it, its simple bounds included). Candidates whose rows involve no other candidate are eliminated together
    in one pass, each from its own rows only; a candidate that shares a row with another one is eliminated alone.
    Returns the new rows and the mask of the eliminated variables (their columns of ``G`` are zero).
    """
    removed = np.zeros(G.shape[1], dtype=bool)
    remaining = np.asarray(candidates, dtype=int)
    while remaining.size:
        tol = ZERO_TOL * np.abs(G).max(initial=1.0)
        touches = np.abs(G[:, remaining]) > tol
        isolated = ~touches[touches.sum(axis=1) > 1].any(axis=0)
        batch = remaining[isolated] if isolated.any() else remaining[:1]
        drop = np.zeros(G.shape[0], dtype=bool)
        new_G, new_h = [], []
        for j in batch:
            rows = np.flatnonzero(np.abs(G[:, j]) > tol)
            bound_rows, bound_h = _bounds_as_rows(j, G.shape[1], lb[j], ub[j], has_lb[j], has_ub[j])
            G_j, h_j = np.vstack([G[rows], bound_rows]), np.vstack([h[rows], bound_h])
            col = G_j[:, j]
            pos, neg = np.flatnonzero(col > 0), np.flatnonzero(col < 0)
            if pos.size * neg.size > pos.size + neg.size:
                continue
            r, s = (idx.ravel() for idx in np.meshgrid(pos, neg, indexing="ij"))
            new_G.append(-col[s, None] * G_j[r] + col[r, None] * G_j[s])
            new_h.append(-col[s, None] * h_j[r] + col[r, None] * h_j[s])
            drop[rows] = removed[j] = True
        G = np.vstack([G[~drop], *new_G])
        h = np.vstack([h[~drop], *new_h])
        G[:, removed] = 0.0
        remaining = np.setdiff1d(remaining, batch)
    return G, h, removed


def _bounds_as_rows(
    j: int, n_z: int, lb: np.ndarray, ub: np.ndarray, has_lb: bool, has_ub: bool
) -> tuple[np.ndarray, np.ndarray]:
    """The simple bounds ``lb(p) <= z_j <= ub(p)`` that exist, as rows ``g z + h(p) >= 0``."""
    rows, rhs = [], []
    for sign, bound, exists in ((1.0, lb, has_lb), (-1.0, ub, has_ub)):
        if exists:
            e = np.zeros(n_z)
            e[j] = sign
            rows.append(e)
            rhs.append(-sign * bound)
    width = lb.size
    return np.array(rows).reshape(-1, n_z), np.array(rhs).reshape(-1, width)


def _pick_basis(A_eq: np.ndarray, order: Iterable[int]) -> np.ndarray:
    """Columns of ``A_eq`` forming an invertible square block, taken greedily in ``order`` (Gram-Schmidt)."""
    n_eq = A_eq.shape[0]
    if n_eq == 0:
        return np.empty(0, dtype=int)
    tol = 1e-9 * max(float(np.abs(A_eq).max()), 1.0)
    q = np.empty((n_eq, 0))
    chosen: list[int] = []
    for j in order:
        a = A_eq[:, j]
        r = a - q @ (q.T @ a)
        r = r - q @ (q.T @ r)
        norm = float(np.linalg.norm(r))
        if norm > tol * max(float(np.linalg.norm(a)), 1.0):
            q = np.column_stack([q, r / norm])
            chosen.append(int(j))
            if len(chosen) == n_eq:
                return np.array(chosen)
    raise ControllerError(
        f"the fast backend eliminates equality constraints, but they have rank {len(chosen)} < {n_eq} "
        "(redundant equalities); restate them without redundancy or use backend='cvxpy'"
    )
