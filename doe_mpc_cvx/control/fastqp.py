"""A compiled cvxpy QP solved fast by a warm-started dense active-set solver (DAQP).

cvxpy stays the one statement of the problem. :class:`FastQp` reads, once, the parametrized program cvxpy compiles
for a DPP quadratic program (``problem.get_problem_data(...)["param_prob"]``)::

    min 1/2 x' P x + q(p)' x   s.t.   A_eq x + b_eq(p) = 0,   A_in x + b_in(p) >= 0,   lb(p) <= x <= ub(p)

where ``p`` stacks every :class:`cvxpy.Parameter` value (and a trailing 1) and ``q``, ``b_eq``, ``b_in``, ``lb``,
``ub`` are affine in ``p`` (exact sparse maps from cvxpy's tensors). ``P`` is constant in a DPP QP; ``A_eq`` and
``A_in`` are constant when Parameters enter only the linear term and the right-hand sides (the paper's
controller), and affine in ``p`` when a Parameter multiplies a variable (a Hessian factor in ``sum_squares(L @ x)``,
which cvxpy states as ``t = L x``; a Parameter output response in a constraint row). It then reduces the program
exactly, once:

1. the equality constraints are eliminated by a variable partition (cvxpy's auxiliary, unbounded variables are
   preferred as the eliminated ones, so the remaining variables keep their simple bounds; the eliminated block must
   have constant coefficients, so ``x_B = -A_B^-1 (A_N(p) x_N + b_eq(p))`` stays affine in ``p``);
2. auxiliary variables that cvxpy introduced and that carry no cost (epigraph variables of ``abs``, ``max``, ...)
   are removed by Fourier-Motzkin elimination when that does not add rows (``|x| <= t, t <= c`` becomes
   ``-c <= x <= c``);
3. a row on a single variable becomes that variable's simple bound where it has none on that side (DAQP treats
   bounds far more cheaply than rows), and the remaining rows are scaled to unit norm.

Steps 2 and 3 are decided on rows that no Parameter changes; the rows a Parameter changes are kept as rows.

The reduced QP (a handful of dense matrices) is set up once in a persistent :class:`daqp.Model`; a solve maps the
Parameter values to the linear term and the bounds (two matrix-vector products), updates the model and solves it
from the previous working set. The cost per solve is then the active-set iterations themselves. When a Parameter
multiplies a variable, a solve also recomputes the entries of the reduced ``H`` and the rows of ``A`` that change
(:class:`_Varying`, products of the size of those entries only). It then first checks the working sets the last
solves predict by their KKT conditions (:func:`~.working_set.confirmed_optimum`: one small dense solve on the free
variables); only if they fail does DAQP refactor ``H`` and solve, from the likeliest one.
"""

from __future__ import annotations

import copy
import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import cvxpy as cp
import daqp
import numpy as np
import scipy.sparse as sp

from ..errors import ControllerError
from .working_set import confirmed_optimum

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
#: DAQP's iterations without progress before it reports cycling (its default 10): a degenerate start where every
#: rate limit is active may stall longer than that and then converge.
CYCLE_TOL = 100
#: DAQP's settings: its primal feasibility tolerance, and an iteration limit, which a solve that reaches reports as
#: ``user_limit`` (not ``ok``).
DAQP_SETTINGS = {"primal_tol": 1e-9, "iter_limit": 1000}
#: Relative tolerance below which a coefficient counts as zero during the reduction.
ZERO_TOL = 1e-12
#: DAQP treats bounds at or beyond this magnitude as absent.
DAQP_INF = 1e30
#: DAQP's constraint flags (``sense``): active in the working set, and active at its lower bound.
DAQP_ACTIVE, DAQP_LOWER = 1, 2


#: The cvxpy releases whose compiled problem layout :class:`FastQp` reads and is tested against (the range pinned in
#: pyproject.toml).
TESTED_CVXPY = ">=1.9,<1.10"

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


class FastSolution(NamedTuple):
    """The outcome of one :meth:`FastQp.solve`: cvxpy-style status, and the reduced primal solution ``z``
    (``param_vector``: the Parameter values it was solved at, where a variable's recovery needs them, else None)."""

    status: str
    ok: bool
    z: np.ndarray
    param_vector: np.ndarray | None


@dataclass(frozen=True)
class StepMap:
    """The reduced QP's data as an affine map of a step's input ``x`` (its first entry 1), for a QP whose ``H`` and
    ``A`` no Parameter changes (:meth:`FastQp.step_map`): what :meth:`FastQp.solve` computes from the Parameter
    values (DAQP's ``f``, lower and upper bounds one after the other), so that a step's numbers go into DAQP's
    vectors directly. ``f`` is ``linear @ x``; the bounds that vary are ``bounds @ x[:width]`` at ``rows`` (they
    depend on the first ``width`` entries of ``x`` only), the others are ``constant``'s; ``embed @ x`` is the
    parameter vector, kept where a variable's recovery needs it (else None)."""

    linear: np.ndarray
    bounds: np.ndarray
    rows: np.ndarray
    width: int
    constant: np.ndarray
    embed: np.ndarray | None


class FastQp:
    """A DPP cvxpy QP compiled once and solved by a persistent, warm-started DAQP model.

    Parameters
    ----------
    problem
        A DPP cvxpy problem that cvxpy canonicalises to a QP (quadratic objective, affine constraints). The
        ``frozen`` Parameters need values at construction, the others at each solve. A Parameter may multiply a
        variable (module docstring), but not in an equality that would define one of the problem's own variables.
    time_limit_s
        DAQP's wall-clock limit per solve in seconds (default none); a solve that reaches it reports ``user_limit``.
    frozen
        Parameters whose values change only between experiments, not between solves (a controller's model-dependent
        Hessian factor and output response): their values are folded into the constant data of the reduction, as
        if they were constants, and new values take effect at :meth:`retarget`.
    layout
        A key naming the problem's structure (its expressions and constants; Parameter values aside), given by the
        code that builds such problems: a problem of a key seen before is not compiled by cvxpy again
        (:class:`_CompiledLayout`).

    Raises
    ------
    ControllerError
        If the problem is not DPP, is not a QP, or a Parameter-dependent equality defines a problem variable (then
        use cvxpy itself).
    """

    def __init__(
        self, problem: cp.Problem, time_limit_s: float | None = None, frozen: Iterable[cp.Parameter] = (),
        layout: Hashable | None = None,
    ) -> None:
        if not problem.is_dpp():
            raise ControllerError("the fast backend needs a DPP problem (see cvxpy's DPP rules); use backend='cvxpy'")
        self._layout = compiled = _CompiledLayout.of(problem, layout)
        self._prog = prog = compiled.prog
        # this problem's Parameters in the order of cvxpy's parameter vector, with their first columns
        params = compiled.parameters_of(problem)
        self._settings = {**DAQP_SETTINGS, "cycle_tol": CYCLE_TOL, "time_limit": time_limit_s or 0.0}  # 0: no limit
        frozen_ids = {p.id for p in frozen}
        self._frozen = [(p, col) for p, col in params if p.id in frozen_ids]
        # the parameter vector of a solve leaves the frozen Parameters out: columns of cvxpy's, renumbered
        kept = np.ones(prog.total_param_size + 1, dtype=bool)
        for param, col in params:
            kept[col : col + param.size] = param.id not in frozen_ids
        self._kept_cols = np.flatnonzero(kept)
        renumber = np.cumsum(kept) - 1
        # (id, Parameter, its slice of the vector, whether it is a matrix: column-major raveling is needed)
        self._param_slots = [(p.id, p, slice(renumber[c], renumber[c] + p.size), len(p.shape) > 1)
                             for p, c in params if p.id not in frozen_ids]
        self._n_params = self._kept_cols.size
        self._vector = np.zeros(self._n_params)  # the values last read, and the trailing 1
        self._vector[-1] = 1.0
        self._seen: list[object] = [None] * len(self._param_slots)  # the value objects they were read from
        self._var_cols = compiled.user_columns_of(problem)
        self._reduce()

    def retarget(self) -> None:
        """Reduce the program again at the frozen Parameters' new values (if any), with a new DAQP model: as a new
        :class:`FastQp` of the problem would be, without cvxpy's compilation."""
        if self._frozen:
            self._reduce()
        else:  # the reduction holds no Parameter value: only the working set starts afresh
            self.restart()

    def twin(self) -> FastQp:
        """A FastQp of the same problem and reduced QP with its own DAQP model, working set and Parameter values:
        what a new FastQp of the problem would be, without reducing the QP again (a multi-start controller's
        starts, each warm-started from its own last working set)."""
        other = copy.copy(self)
        other._vector = self._vector.copy()
        other._seen = [None] * len(self._seen)  # every value is read afresh at its first solve
        other.restart()
        return other

    def _reduce(self) -> None:
        """The reduced QP at the frozen Parameters' values, its maps, and the DAQP model set up on it. The program
        reduced at the same frozen values before (another controller of the same structure and model, e.g. another
        ``q_I`` of the tangent method) gives the same arrays: they are shared (read only), not reduced again."""
        frozen = np.zeros(self._prog.total_param_size + 1)  # cvxpy's parameter vector: the frozen values, the 1
        frozen[-1] = 1.0
        for param, col in self._frozen:
            frozen[col : col + param.size] = np.ravel(param.value, order="F")
        key = (self._kept_cols.tobytes(), frozen.tobytes(), tuple(sorted(self._var_cols.values())))
        self._reduction, recovery, self._data_map = self._layout.reduction(key, lambda: self._reduced(frozen))
        self._recovery = {vid: recovery[cols] for vid, cols in self._var_cols.items()}  # this problem's variables
        self._vector_needed = (bool(self._reduction.conditions.shape[0])
                               or any(r.index is None for r in self._recovery.values()))
        self._n_z, n_rows = self._reduction.H.shape[0], self._reduction.A.shape[0]
        self._split = (self._n_z, 2 * self._n_z + n_rows)
        self._upper = np.full(self._n_z + n_rows, DAQP_INF)
        self.restart()

    def _reduced(self, frozen: np.ndarray) -> tuple:
        """:meth:`_reduce`'s shared arrays: the reduction, the recovery of each user variable (by its columns) and the
        data map."""
        prog = self._prog
        n = prog.x.size
        user = np.zeros(n, dtype=bool)
        for col, size in self._var_cols.values():
            user[col : col + size] = True
        reduced = _Reduction.from_program(_Program.from_cvxpy(prog, n, self._kept_cols, frozen), user)
        # sparse maps from (z, p) to each user variable: a dense product would wake multi-threaded BLAS at every step
        recovery = {(col, size): _Recovery.of(reduced.x_from_z[col : col + size], reduced.x_from_p[col : col + size])
                    for col, size in self._var_cols.values()}
        # one sparse product gives the linear term, the lower bounds of z and rows, and the upper bounds of z
        return reduced, recovery, sp.csr_array(np.vstack([reduced.f_map, reduced.lb_map, reduced.row_map,
                                                          reduced.ub_map]))

    def restart(self) -> None:
        """A new DAQP model with an empty working set on the reduced QP, as after a build: the next solve starts cold
        (after a failed solve, whose model may hold a working set or factorisation from absurd data)."""
        reduced = self._reduction
        self._model = daqp.Model()
        self._model.settings = {**self._model.settings, **self._settings}
        self._A = reduced.A.copy()  # the rows that Parameters change are rewritten here at every solve
        self._active: tuple | None = None  # DAQP's last solution and working set (at_active_bounds)
        self._last: tuple[np.ndarray | None, np.ndarray | None] = (None, None)  # the last solve's data and vector
        # the working sets (-1 lower, +1 upper bound active, 0 inactive) of the last three solves, where H varies
        self._working_sets: tuple[np.ndarray | None, ...] = (None, None, None)
        self._set_up = False
        if reduced.varying is None:  # else DAQP is set up at the first solve, with that solve's H and A
            qp = self.dense_qp(np.eye(self._n_params)[-1])
            exitflag, _ = self._model.setup(qp.H, qp.f, qp.A, qp.upper, qp.lower)
            if exitflag < 0:
                raise ControllerError(f"DAQP could not set up the reduced QP (exit flag {exitflag}); "
                                      "use backend='cvxpy'")
            self._set_up = True

    # --- per solve ------------------------------------------------------------------------------------------
    def param_vector(self, values: Mapping[int, np.ndarray] | None = None) -> np.ndarray:
        """The Parameter values stacked as cvxpy does (column-major), with a trailing 1.

        ``values`` maps some Parameters' ids to values used for this call instead of their ``.value``; they are
        taken as they are (shape and sign are the caller's to guarantee), without cvxpy's per-assignment checks.
        The other Parameters' values are copied when their value object changes (``.value = ...`` or
        ``save_value``); a value array changed in place is not seen.
        """
        vec, seen = self._vector, self._seen
        given = values or {}
        for i, (pid, param, cols, matrix) in enumerate(self._param_slots):
            value = given.get(pid)
            if value is None:
                value = param.value
                if value is None:
                    raise ControllerError(f"parameter {param.name()!r} has no value; set it before solving")
                if value is seen[i]:  # the value object read last time: already in the vector
                    continue
                seen[i] = value
            else:
                seen[i] = None  # a given value is always copied (its array may be the caller's, reused)
            vec[cols] = np.ravel(value, order="F") if matrix else value
        return vec.copy()

    def dense_qp(self, param_vector: np.ndarray | None = None) -> DenseQp:
        """The reduced QP at a parameter vector (default: the last solve's, else the current Parameter values),
        for raw-solver comparisons."""
        data, vector = self._last  # the vector, where kept, is mapped afresh: a varying H rewrites the data's f
        if param_vector is not None or data is None:
            vector = self.param_vector() if param_vector is None else param_vector
        H, f, A, lower, upper = self._data(data.copy() if vector is None else self._mapped(vector), vector)
        return DenseQp(H=H, f=f, A=A, upper=upper, lower=lower)

    def step_map(self, maps: Mapping[int, np.ndarray]) -> StepMap:
        """The :class:`StepMap` of a step input ``x`` (its first entry 1): ``maps[id] @ x`` is the value of the
        Parameter of that id (a vector; rows as its entries), every other Parameter keeps its current value. Only
        for a QP whose ``H`` and ``A`` are constant (``frozen`` the Parameters that would change them)."""
        if self._reduction.varying is not None:
            raise ControllerError("a step map needs a QP whose matrices no Parameter changes")
        width = next(iter(maps.values())).shape[1]
        embed = np.zeros((self._n_params, width))
        embed[-1, 0] = 1.0
        for pid, param, cols, matrix in self._param_slots:
            if pid in maps:
                embed[cols] = maps[pid]
            elif param.value is None:
                raise ControllerError(f"parameter {param.name()!r} has no value; set it before solving")
            else:
                embed[cols, 0] = np.ravel(param.value, order="F") if matrix else param.value
        # the data's infinite constants (absent bounds) as DAQP's own infinity: an inf would make the product NaN
        data = self._data_map.copy()
        data.data = np.clip(data.data, -DAQP_INF, DAQP_INF)
        n_z, n_lower = self._split
        full = np.vstack([data @ embed, np.zeros((self._upper.size - n_z, width))])
        full[n_lower + n_z :, 0] = DAQP_INF  # the rows' upper bounds: absent
        rows = n_z + np.flatnonzero(full[n_z:, 1:].any(axis=1))  # the bounds that vary, and the entries they read
        used = 1 + int(np.flatnonzero(full[rows].any(axis=0)).max(initial=0))
        return StepMap(full[:n_z].copy(), full[rows, :used].copy(), rows, used, full[:, 0].copy(),
                       embed if self._vector_needed else None)

    def solve_mapped(self, step_map: StepMap, x: np.ndarray) -> FastSolution:
        """:meth:`solve` at the Parameter values ``step_map`` gives for the step input ``x``: two products give DAQP
        its data. The Parameters' own values are left as they are."""
        data = step_map.constant.copy()
        data[: self._n_z] = step_map.linear @ x
        data[step_map.rows] = step_map.bounds @ x[: step_map.width]
        return self._solve_data(data, None if step_map.embed is None else step_map.embed @ x)

    def _mapped(self, param_vector: np.ndarray) -> np.ndarray:
        """The data at a parameter vector in :class:`StepMap`'s layout: ``f``, the lower and the upper bounds."""
        out = self._data_map @ param_vector
        n_z, n_lower = self._split
        upper = self._upper.copy()
        upper[:n_z] = out[n_lower:]
        return np.concatenate((out[:n_lower], upper))

    def _data(self, data: np.ndarray, param_vector: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """DAQP's ``H``, ``f``, ``A``, ``blower`` and ``bupper`` from the mapped data (``f``, ``blower`` and
        ``bupper`` are views of it; ``H`` and ``A`` are the reduction's own arrays unless a Parameter multiplies a
        variable, at ``param_vector``)."""
        n_z, n_lower = self._split
        f, lower, upper = data[:n_z], data[n_z:n_lower], data[n_lower:]
        varying = self._reduction.varying
        if varying is None:
            return self._reduction.H, f, self._reduction.A, lower, upper
        H = varying.apply(param_vector, f, self._A, lower)
        return H, f, self._A, lower, upper

    def solve(self, values: Mapping[int, np.ndarray] | None = None) -> FastSolution:
        """Solve at the current Parameter values (or ``values``, see :meth:`param_vector`) from the previous
        working set; never raises on solver failure."""
        vec = self.param_vector(values)
        return self._solve_data(self._mapped(vec), vec)

    def _solve_data(self, data: np.ndarray, vec: np.ndarray | None) -> FastSolution:
        """Solve at the mapped ``data`` (:meth:`_mapped`) of the parameter vector ``vec`` (None where neither the
        recovery nor the feasibility conditions need it)."""
        self._last, self._active = (data, vec), None
        red = self._reduction
        H, f, A, lower, upper = self._data(data, vec)
        failed = None
        if not _valid_data(H, data, A, f, red.varying is not None):
            failed = "invalid_data: a Parameter value makes the QP data infinite or NaN"
        elif red.conditions.shape[0] and np.any(red.conditions @ vec < -red.condition_tol):
            failed = cp.INFEASIBLE
        elif red.varying is None:
            self._model.update(f=f, bupper=upper, blower=lower)
        else:
            guesses = self._guessed_working_sets()
            for guess in guesses:
                z = confirmed_optimum(H, f, A, lower, upper, guess, DAQP_SETTINGS["primal_tol"])
                if z is not None:
                    self._working_sets = (*self._working_sets[1:], guess)
                    return FastSolution(cp.OPTIMAL, True, z, vec)
            failed = self._update_matrices(H, f, A, lower, upper, guesses[0] if guesses else None)
        if failed is not None:
            return FastSolution(failed, False, np.full(self._n_z, np.nan), vec)
        z, _, exitflag, info = self._model.solve()
        if red.varying is not None:
            self._working_sets = (*self._working_sets[1:], np.sign(info["lam"]).astype(np.intc))
        status = DAQP_STATUS.get(int(exitflag), f"solver_error: DAQP exit flag {exitflag}")
        z = np.asarray(z, dtype=float)
        solution = FastSolution(status, status == cp.OPTIMAL and _all_finite(z), z, vec)
        self._active = solution, info["lam"][: self._n_z], lower, upper  # (at_active_bounds)
        return solution

    def at_active_bounds(self, solution: FastSolution) -> FastSolution | None:
        """``solution``, the last solve's by DAQP, with each simple bound of DAQP's working set at the bound's value
        (None for a solution DAQP did not give last). DAQP computes ``z`` from the working set's KKT system, so on
        an ill-conditioned QP an active bound holds only to that system's round-off; in exact arithmetic exactly."""
        if self._active is None or self._active[0] is not solution:
            return None
        _, lam, lower, upper = self._active
        z = np.where(lam > 0, upper[: self._n_z], np.where(lam < 0, lower[: self._n_z], solution.z))
        return solution._replace(z=z)

    def _update_matrices(self, H: np.ndarray, f: np.ndarray, A: np.ndarray, lower: np.ndarray,
                         upper: np.ndarray, guess: np.ndarray | None) -> str | None:
        """Hand a QP whose ``H`` or ``A`` changed to DAQP (set up at the first solve), started from the working set
        ``guess`` (DAQP's model may hold an older QP's, where the last solves were confirmed without it); a
        failure's status or None."""
        if not self._set_up:
            exitflag, _ = self._model.setup(H, f, A, upper, lower)
            if exitflag < 0:
                return f"solver_error: DAQP could not set up the QP (exit flag {exitflag})"
            self._set_up = True
            return None
        sense = None if guess is None else ((guess != 0) * DAQP_ACTIVE | (guess < 0) * DAQP_LOWER).astype(np.intc)
        exitflag = self._model.update(H=H, f=f, A=A if self._reduction.varying.row_pos.size else None,
                                      bupper=upper, blower=lower, sense=sense)
        if exitflag < 0:
            return f"solver_error: DAQP could not take the new QP (exit flag {exitflag})"
        return None

    def _guessed_working_sets(self) -> tuple[np.ndarray, ...]:
        """The working sets a QP whose ``H`` changed most likely ends at (signs: -1 lower bound active, +1 upper,
        0 inactive), most likely first: the last solve's and the one before it, that one first where the last three
        solves alternated between two working sets (A, B, A); none before the first solve.

        Each is checked by the KKT conditions (:func:`~.working_set.confirmed_optimum`) in turn, and if they fail
        DAQP starts from the first. A plan at the rate limit may alternate, up at one step and down at the next;
        when one bound of the alternation changes (A, B, A'), the next optimum is still B: the second guess.
        """
        oldest, before, last = self._working_sets
        if last is None:
            return ()
        if before is None or np.array_equal(before, last):
            return (last,)
        if oldest is not None and np.array_equal(oldest, last):
            return (before, last)
        return (last, before)

    def value(self, variable: cp.Variable, solution: FastSolution) -> np.ndarray:
        """The value of one of the problem's variables at a solution (shape of the variable, column-major)."""
        if variable.id not in self._recovery:
            raise ControllerError(f"variable {variable.name()!r} is not a variable of this problem")
        flat = self._recovery[variable.id].at(solution.z, solution.param_vector)
        return flat if flat.shape == variable.shape else flat.reshape(variable.shape, order="F")


#: How many compiled layouts :class:`_CompiledLayout` keeps for reuse (the most recently used ones), and how many
#: reductions of each (at different frozen Parameter values).
LAYOUT_CACHE_SIZE = 8
REDUCTIONS_PER_LAYOUT = 2


@dataclass(frozen=True)
class _CompiledLayout:
    """cvxpy's parametrized program of a problem (``get_problem_data(...)["param_prob"]``), and what maps another
    problem of the same structure onto it.

    cvxpy's compiled tensors depend on the problem's expressions and constants, not on the Parameters' values or on
    the objects' ids: problems that the same code builds from the same constants share one compilation. Their
    builder names that structure by a ``layout`` key (:func:`~doe_mpc_cvx.control.qp.compile_problem` does); a
    problem of a known key whose Parameters and variables (names, shapes) match the stored ones is mapped onto the
    stored program by name, without cvxpy's compilation, and gives the same reduced QP to the bit. The program's
    last reductions (:meth:`reduction`) are kept with it.
    """

    prog: object
    signature: tuple | None
    _reductions: OrderedDict[Hashable, tuple] = field(default_factory=OrderedDict, compare=False, repr=False)
    _stored: ClassVar[OrderedDict[Hashable, _CompiledLayout]] = OrderedDict()
    _lock: ClassVar[threading.Lock] = threading.Lock()

    @classmethod
    def of(cls, problem: cp.Problem, layout: Hashable | None) -> _CompiledLayout:
        """The compiled program of ``problem``: stored under ``layout`` when the signatures match, else compiled
        (and stored under ``layout``, if given)."""
        signature = _signature(problem)
        if layout is None or signature is None:
            return cls(_compile(problem), signature)
        return cls._stored_or_made(cls._stored, layout, LAYOUT_CACHE_SIZE, lambda: cls(_compile(problem), signature),
                                   lambda stored: stored.signature == signature)

    def reduction(self, key: Hashable, reduce: Callable[[], tuple]) -> tuple:
        """The reduction of this program stored under ``key`` (the frozen Parameters' columns and values), else
        ``reduce()``, stored."""
        return self._stored_or_made(self._reductions, key, REDUCTIONS_PER_LAYOUT, reduce)

    @classmethod
    def _stored_or_made(cls, store: OrderedDict, key: Hashable, size: int, make: Callable[[], object],
                        fits: Callable[[object], bool] = lambda stored: True) -> object:
        """``store[key]`` where it ``fits``, else ``make()``, stored under ``key`` (the ``size`` most recently
        used are kept). Controllers may be built in several threads (a bench's)."""
        with cls._lock:
            stored = store.get(key)
            if stored is not None and fits(stored):
                store.move_to_end(key)
                return stored
        made = make()
        with cls._lock:
            store[key] = made
            while len(store) > size:
                store.popitem(last=False)
        return made

    def parameters_of(self, problem: cp.Problem) -> list[tuple[cp.Parameter, int]]:
        """``problem``'s Parameters in the order of the program's parameter vector, each with its first column."""
        prog = self.prog
        return [(mine, prog.param_id_to_col[param.id])
                for param, mine in zip(prog.parameters, _matching(problem.parameters(), prog.parameters), strict=True)]

    def user_columns_of(self, problem: cp.Problem) -> dict[int, tuple[int, int]]:
        """The columns ``(first, size)`` of ``problem``'s own variables in the program's ``x``, by variable id."""
        prog = self.prog
        program_vars = [prog.id_to_var[vid] for vid in prog.var_id_to_col]
        return {mine.id: (prog.var_id_to_col[var.id], var.size)
                for var, mine in zip(program_vars, _matching(problem.variables(), program_vars), strict=True)
                if mine is not None}


def _matching(leaves: list, program_leaves: list) -> list:
    """For each of a program's Parameters or variables, the one of ``leaves`` (a problem's) it stands for: itself
    where the problem has it (the program was compiled from that problem), else the one of the same name (None if
    there is none)."""
    by_id = {leaf.id: leaf for leaf in leaves}
    by_name = {leaf.name(): leaf for leaf in leaves}
    return [by_id[leaf.id] if leaf.id in by_id else by_name.get(leaf.name()) for leaf in program_leaves]


def _signature(problem: cp.Problem) -> tuple | None:
    """The names and shapes of a problem's Parameters and variables (sorted), or None where names repeat: such a
    problem cannot be mapped by name (its compilation is not stored)."""
    parts = []
    for leaves in (problem.parameters(), problem.variables()):
        named = sorted((leaf.name(), leaf.shape) for leaf in leaves)
        if len({name for name, _ in named}) < len(named):
            return None
        parts.append(tuple(named))
    return tuple(parts)


def _compile(problem: cp.Problem) -> object:
    """cvxpy's parametrized program of a DPP QP (:class:`ControllerError` if it is not a QP)."""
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
    return data[cp.settings.PARAM_PROB]


def _all_finite(values: np.ndarray) -> bool:
    """No inf or NaN in ``values``: one sum where it is finite (the usual case), else the elementwise test."""
    return math.isfinite(np.add.reduce(values, axis=None)) or bool(np.isfinite(values).all())


def _valid_data(H: np.ndarray, data: np.ndarray, A: np.ndarray, f: np.ndarray, matrices: bool) -> bool:
    """The QP data DAQP may take: ``f`` finite, no NaN bound (an infinite bound is no bound) and, where
    ``matrices`` (a Parameter changes them), ``H`` and ``A`` finite. ``data`` is the array ``f`` and the bounds are
    views of (:meth:`FastQp._data`): where its sum is finite, so is all of the data."""
    if matrices and not (_all_finite(H) and _all_finite(A)):
        return False
    if math.isfinite(np.add.reduce(data, axis=None)):  # the usual case, in one test
        return True
    return bool(np.isfinite(f).all() and not np.isnan(data).any())


@dataclass(frozen=True)
class _Recovery:
    """The map ``x_from_z z + x_from_p p`` of one user variable: sparse products, or an index into ``z`` where the
    variable is a part of ``z`` (the usual case, a slice where it is a contiguous one; ``+ 0.0`` gives the sparse
    product's signed zeros)."""

    from_z: sp.csr_array
    from_p: sp.csr_array
    index: np.ndarray | slice | None

    @classmethod
    def of(cls, from_z: np.ndarray, from_p: np.ndarray) -> _Recovery:
        selects = (not from_p.any() and np.all(np.count_nonzero(from_z, axis=1) == 1)
                   and np.all(from_z[from_z != 0] == 1.0))
        index = np.argmax(from_z != 0, axis=1) if selects else None
        if index is not None and index.size and np.array_equal(index, np.arange(index[0], index[0] + index.size)):
            index = slice(int(index[0]), int(index[0]) + index.size)
        return cls(sp.csr_array(from_z), sp.csr_array(from_p), index)

    def at(self, z: np.ndarray, param_vector: np.ndarray) -> np.ndarray:
        if self.index is not None:
            return z[self.index] + 0.0
        return self.from_z @ z + self.from_p @ param_vector


@dataclass(frozen=True)
class _Program:
    """cvxpy's parametrized QP: ``min 1/2 x' P x + q(p)' x`` s.t. ``A(p) x + b(p)`` in the zero cone (first
    ``n_eq`` rows) or the nonnegative cone, ``lb(p) <= x <= ub(p)``. Each ``*_map`` times the parameter vector
    ``p`` is that data at ``p``; ``A`` is the constant part of ``A(p)`` and ``varies`` marks its entries that a
    Parameter multiplies (``tensor`` gives ``vec(A(p))``, column-major, from ``p``).
    """

    P: np.ndarray
    q_map: np.ndarray
    A: np.ndarray
    varies: np.ndarray
    tensor: sp.csr_array
    b_map: np.ndarray
    lb_map: np.ndarray
    ub_map: np.ndarray
    n_eq: int

    @classmethod
    def from_cvxpy(cls, prog: object, n: int, kept: np.ndarray, frozen: np.ndarray) -> _Program:
        """The program's maps, read from cvxpy's compiled (private) layout, which only :data:`TESTED_CVXPY` has.

        ``kept`` are the columns of cvxpy's parameter vector that stay (the trailing 1 last); the others are frozen:
        their values in ``frozen`` (cvxpy's parameter vector, zeros elsewhere) are folded into the constant part.
        """
        try:
            n_con = prog.constr_size
            folded = np.setdiff1d(np.arange(frozen.size), kept[:-1])  # the frozen columns and the trailing 1

            def fold(tensor: object) -> sp.csc_array:  # the kept columns; the frozen ones' products in the last one
                full = sp.csc_array(tensor)
                if folded.size == 1:
                    return full
                constant = full[:, folded] @ frozen[folded]
                return sp.hstack([full[:, kept[:-1]], sp.csc_array(constant[:, None])], format="csc")

            def bounds(tensor: object, constant: np.ndarray | None, default: float) -> np.ndarray:
                if tensor is None:  # a constant bound (or none), in the last column
                    out = np.zeros((n, kept.size))
                    out[:, -1] = default if constant is None else constant
                else:
                    out = fold(tensor).toarray()
                out[:, -1] = np.clip(out[:, -1], -DAQP_INF, DAQP_INF)
                return out

            a_tensor = fold(prog.A)
            p_tensor = fold(prog.P)
            if p_tensor[:, :-1].nnz:
                names = ", ".join(p.name() for p in prog.parameters)
                raise ControllerError(f"the fast backend needs a constant quadratic term, but one of ({names}) enters "
                                      "it; use backend='cvxpy'")
            matrix = sp.csr_array(a_tensor[: n * n_con])
            varies = np.zeros(n * n_con, dtype=bool)
            varies[np.unique(matrix[:, :-1].nonzero()[0])] = True
            return cls(
                P=p_tensor[:, [-1]].toarray().reshape((n, n), order="F"),
                q_map=fold(prog.q).toarray()[:n],
                A=matrix[:, [-1]].toarray().reshape((n_con, n), order="F"),
                varies=varies.reshape((n_con, n), order="F"),
                tensor=matrix,
                b_map=a_tensor[n * n_con :, :].toarray(),
                lb_map=bounds(prog.lb_tensor, prog.lower_bounds, -np.inf),
                ub_map=bounds(prog.ub_tensor, prog.upper_bounds, np.inf),
                n_eq=prog.cone_dims.zero,
            )
        except AttributeError as exc:
            raise ControllerError(f"the fast backend cannot read cvxpy {cp.__version__}'s compiled problem ({exc}); "
                                  f"it is tested with cvxpy {TESTED_CVXPY}: install that or use backend='cvxpy'"
                                  ) from None

    def block(self, rows: np.ndarray, cols: np.ndarray) -> _MatrixMap:
        """The map from ``p`` to the dense block ``A(p)[rows][:, cols]``."""
        n_con = self.A.shape[0]
        index = (rows[:, None] + n_con * cols[None, :]).ravel()
        return _MatrixMap(sp.csr_array(self.tensor[index]), (rows.size, cols.size))


@dataclass(frozen=True)
class _MatrixMap:
    """A dense matrix affine in the parameter vector: ``reshape(tensor @ p, shape)`` (row-major)."""

    tensor: sp.csr_array
    shape: tuple[int, int]

    def at(self, param_vector: np.ndarray) -> np.ndarray:
        return (self.tensor @ param_vector).reshape(self.shape)


def _reaches(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Boolean product of sparsity patterns: where ``a @ b`` can be nonzero (``a``, ``b`` bool; a sparse product,
    since the patterns are sparse and large)."""
    product = sp.csr_array(a, dtype=np.float64) @ sp.csr_array(b.reshape(b.shape[0], -1), dtype=np.float64)
    return (product.toarray() > 0).reshape(a.shape[:1] + b.shape[1:])


@dataclass(frozen=True)
class _Reduction:
    """The reduced QP in ``z`` with ``x = x_from_z z + x_from_p p`` and every data vector affine in ``p``.

    ``lb_map p <= z <= ub_map p`` (simple bounds) and ``A z >= row_map p`` (rows); ``conditions p >= 0`` are rows
    left without variables, which the Parameters alone must satisfy. When a Parameter multiplies a variable,
    ``varying`` recomputes, at every solve, the entries of ``H``, ``f`` and the rows of ``A`` it changes (their
    values here are those of the constant part only).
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
    varying: _Varying | None

    @classmethod
    def from_program(cls, prog: _Program, user: np.ndarray) -> _Reduction:
        P, q_map, A, b_map, lb_map, ub_map, n_eq = (prog.P, prog.q_map, prog.A, prog.b_map, prog.lb_map,
                                                    prog.ub_map, prog.n_eq)
        n = P.shape[0]
        has_lb = (np.abs(lb_map[:, -1]) < DAQP_INF) | (lb_map[:, :-1] != 0).any(axis=1)
        has_ub = (np.abs(ub_map[:, -1]) < DAQP_INF) | (ub_map[:, :-1] != 0).any(axis=1)
        bounded = has_lb | has_ub
        # 1. equalities A_eq x + b_eq(p) = 0: x_B = -A_B^-1 (A_N(p) x_N + b_eq(p)), unbounded auxiliaries first;
        #    the basis block A_B must be constant (a Parameter may multiply the other columns: x_B is then
        #    affine in p, recomputed at every solve)
        eq_varies = prog.varies[:n_eq]
        order = [j for j in np.lexsort((user, bounded)) if not eq_varies[:, j].any()]
        basis = _pick_basis(A[:n_eq], order)
        free = np.setdiff1d(np.arange(n), basis)
        x_from_z = np.zeros((n, free.size))
        x_from_z[free, np.arange(free.size)] = 1.0
        x_from_p = np.zeros((n, b_map.shape[1]))
        x_varies = np.zeros((n, free.size), dtype=bool)
        a_b_inv = np.linalg.inv(A[:n_eq][:, basis]) if basis.size else np.zeros((0, 0))
        if basis.size:
            x_from_z[basis] = -a_b_inv @ A[:n_eq][:, free]
            x_from_p[basis] = -a_b_inv @ b_map[:n_eq]
            x_varies[basis] = _reaches(np.abs(a_b_inv) > 0, eq_varies[:, free])
        if x_varies[user].any():
            raise ControllerError("the fast backend eliminates equality constraints, but one that defines a "
                                  "problem variable has a Parameter-dependent coefficient; use backend='cvxpy'")
        x_rows_vary = x_varies.any(axis=1)
        # rows G z + h(p) >= 0: inequalities, then bounds of eliminated variables; rows a Parameter changes
        # beyond the affine right-hand side are recomputed at every solve
        lb_rows, ub_rows = basis[has_lb[basis]], basis[has_ub[basis]]
        A_in, in_varies = A[n_eq:], prog.varies[n_eq:]
        A_in_sparse = sp.csr_array(A_in)  # cvxpy's rows are sparse: the products below are the bulk of the work
        G = np.vstack([A_in_sparse @ x_from_z, x_from_z[lb_rows], -x_from_z[ub_rows]])
        h = np.vstack([b_map[n_eq:] + A_in_sparse @ x_from_p, x_from_p[lb_rows] - lb_map[lb_rows],
                       ub_map[ub_rows] - x_from_p[ub_rows]])
        x_used = (x_from_z != 0).any(axis=1) | x_varies.any(axis=1) | (x_from_p != 0).any(axis=1)
        row_varies = np.concatenate([_reaches(in_varies, x_used) | _reaches((A_in != 0) | in_varies, x_rows_vary),
                                     x_rows_vary[lb_rows], x_rows_vary[ub_rows]])
        x_pattern = (x_from_z != 0) | x_varies
        g_pattern = np.vstack([_reaches((A_in != 0) | in_varies, x_pattern), x_pattern[lb_rows], x_pattern[ub_rows]])
        H = x_from_z.T @ P @ x_from_z
        w_map = q_map + P @ x_from_p  # the linear term is x_from_z(p)' w_map p
        f_map = x_from_z.T @ w_map
        z_lb, z_ub = lb_map[free], ub_map[free]
        # 2. Fourier-Motzkin on cost-free auxiliaries that no user variable depends on, on constant rows only
        scale_h = np.abs(H).max(initial=1.0)
        cost_varies = np.zeros(free.size, dtype=bool)
        if x_varies.any():  # H or f may become nonzero on these columns at some p
            reach = _reaches(np.abs(P) > 0, x_pattern.any(axis=1)) | (w_map != 0).any(axis=1)
            cost_varies = _reaches(x_pattern.T, reach)
        candidates = np.flatnonzero(~user[free] & ~x_from_z[user].any(axis=0) & ~x_varies.any(axis=0)
                                    & ~(np.abs(H) > ZERO_TOL * scale_h).any(axis=1) & ~f_map.any(axis=1)
                                    & ~cost_varies & ~g_pattern[row_varies].any(axis=0))
        source = np.where(row_varies, np.arange(G.shape[0]) + 1.0, 0.0)  # carried through as a last column of h
        untagged = np.zeros((free.size, 1))
        G, h_tagged, removed = _eliminate_auxiliaries(G, np.column_stack([h, source]), candidates,
                                                      np.hstack([z_lb, untagged]), np.hstack([z_ub, untagged]),
                                                      has_lb[free], has_ub[free])
        h, source = h_tagged[:, :-1], h_tagged[:, -1].round().astype(int) - 1
        keep = ~removed
        has_lb[free[removed]] = has_ub[free[removed]] = False
        # 3. rows without variables are conditions on p alone; a constant row on one variable becomes its simple
        #    bound where it has none on that side; the other rows are scaled to unit norm
        G, z_lb, z_ub, z_has_lb, z_has_ub = G[:, keep], z_lb[keep], z_ub[keep], has_lb[free][keep], has_ub[free][keep]
        vary = source >= 0
        nonzero = np.abs(G) > ZERO_TOL * np.abs(G).max(initial=1.0)
        counts = np.where(vary, -1, nonzero.sum(axis=1))
        conditions = h[counts == 0]
        as_bound = np.zeros(G.shape[0], dtype=bool)
        for i in np.flatnonzero(counts == 1):
            j = int(np.flatnonzero(nonzero[i])[0])
            coef = G[i, j]
            bound, exists = (z_lb, z_has_lb) if coef > 0 else (z_ub, z_has_ub)
            if not exists[j]:
                bound[j] = -h[i] / coef  # coef z_j + h(p) >= 0
                exists[j] = as_bound[i] = True
        rows = ((counts > 0) & ~as_bound) | vary
        G, h, source = G[rows], h[rows], source[rows]
        norms = np.linalg.norm(G, axis=1)
        norms[(source >= 0) | (norms == 0)] = 1.0  # recomputed rows are scaled at every solve
        varying = None
        if x_varies.any() or row_varies.any():
            varying = _Varying.build(prog, a_b_inv, basis, free[keep], x_from_z[:, keep], x_varies[:, keep],
                                     x_from_p, w_map, lb_rows, ub_rows, source)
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
            varying=varying,
        )


@dataclass(frozen=True)
class _Varying:
    """What Parameters that multiply variables change in the reduced QP, recomputed at every solve.

    Only the entries ``E = X[V][:, C]`` of ``X = x_from_z`` depend on ``p`` (rows ``V`` of eliminated variables
    whose equalities have Parameter coefficients; ``E = -A_B^-1[V] A_eq(p)[:, C]``). With ``X = X_c + E``
    (embedded) and ``w = q(p) + P x_from_p p``: ``H = X_c' P X_c + K E + (K E)' + E' P_VV E`` with
    ``K = X_c' P[:, V]``, and ``f = X_c' w + E' w_V``. The rows of ``A`` that Parameters change are
    ``S(p) X(p) z + S(p) x_from_p p + c(p) >= 0`` (``S`` the inequality rows ``A_in(p)`` or ``+-e_k`` for the bounds
    of an eliminated variable), recomputed and scaled to unit norm.
    """

    e_map: _MatrixMap
    e_rows: np.ndarray
    V: np.ndarray
    C: np.ndarray
    CC: tuple[slice, slice] | tuple[np.ndarray, np.ndarray]  # the block H[C][:, C], by slices where C is a range
    H_fixed: np.ndarray
    K: np.ndarray
    P_VV: np.ndarray
    f_fixed_map: sp.csr_array
    w_V_map: sp.csr_array | None  # None where no linear cost reaches the eliminated variables (w_V = 0)
    x_c_t: sp.csr_array
    x_from_p: sp.csr_array  # sparse, like the other maps of p: p is long (every Parameter entry) and they are mostly 0
    row_pos: np.ndarray
    S: np.ndarray
    s_map: _MatrixMap | None
    s_rows: np.ndarray
    c_map: sp.csr_array

    @classmethod
    def build(cls, prog: _Program, a_b_inv: np.ndarray, basis: np.ndarray, free: np.ndarray, x_from_z: np.ndarray,
              x_varies: np.ndarray, x_from_p: np.ndarray, w_map: np.ndarray, lb_rows: np.ndarray,
              ub_rows: np.ndarray, source: np.ndarray) -> _Varying:
        n_eq, n_in = prog.n_eq, prog.A.shape[0] - prog.n_eq
        V = np.flatnonzero(x_varies.any(axis=1))
        C = np.flatnonzero(x_varies.any(axis=0))
        position = {int(k): i for i, k in enumerate(basis)}
        x_c = x_from_z.copy()
        x_c[np.ix_(V, C)] = 0.0
        P = prog.P
        recomputed = np.flatnonzero(source >= 0)
        n, src = P.shape[0], source[recomputed]
        S = np.zeros((src.size, n))
        c_map = np.zeros((src.size, w_map.shape[1]))
        is_in = src < n_in
        in_rows = src[is_in]
        S[is_in] = prog.A[n_eq + in_rows]
        c_map[is_in] = prog.b_map[n_eq + in_rows]
        for i in np.flatnonzero(~is_in):
            j = src[i] - n_in
            k, sign = (lb_rows[j], 1.0) if j < lb_rows.size else (ub_rows[j - lb_rows.size], -1.0)
            S[i, k] = sign
            c_map[i] = -prog.lb_map[k] if sign > 0 else prog.ub_map[k]
        is_range = C.size > 0 and np.array_equal(C, np.arange(C[0], C[0] + C.size))
        block = slice(int(C[0]), int(C[0]) + C.size) if is_range else C
        return cls(
            e_map=prog.block(np.arange(n_eq), free[C]),
            e_rows=-a_b_inv[[position[int(k)] for k in V]],
            V=V, C=C,
            CC=(block, block) if is_range else np.ix_(C, C),
            H_fixed=x_c.T @ P @ x_c,
            K=x_c.T @ P[:, V],
            P_VV=P[np.ix_(V, V)],
            f_fixed_map=sp.csr_array(x_c.T @ w_map),
            w_V_map=sp.csr_array(w_map[V]) if w_map[V].any() else None,
            x_c_t=sp.csr_array(x_c.T),
            x_from_p=sp.csr_array(x_from_p),
            row_pos=recomputed,
            S=S,
            s_map=prog.block(n_eq + in_rows, np.arange(n)) if in_rows.size else None,
            s_rows=np.flatnonzero(is_in),
            c_map=sp.csr_array(c_map),
        )

    def apply(self, param_vector: np.ndarray, f: np.ndarray, A: np.ndarray, lower: np.ndarray) -> np.ndarray:
        """The Hessian at ``p``; ``f``, the recomputed rows of ``A`` and their lower bounds are updated in place."""
        E = self.e_rows @ self.e_map.at(param_vector)  # (|V|, |C|)
        H = self.H_fixed.copy()
        C = self.C
        if self.K.any():
            KE = self.K @ E
            H[:, C] += KE
            H[C, :] += KE.T
        H[self.CC] += E.T @ self.P_VV @ E
        f[:] = self.f_fixed_map @ param_vector
        if self.w_V_map is not None:
            f[C] += E.T @ (self.w_V_map @ param_vector)
        if self.row_pos.size:
            S = self.S
            if self.s_map is not None:
                S = S.copy()
                S[self.s_rows] = self.s_map.at(param_vector)
            G = (self.x_c_t @ S.T).T
            G[:, C] += S[:, self.V] @ E
            h = S @ (self.x_from_p @ param_vector) + self.c_map @ param_vector
            norms = np.linalg.norm(G, axis=1)
            A[self.row_pos] = G / norms[:, None]
            lower[A.shape[1] + self.row_pos] = -h / norms
        return H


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
            exists = [has_lb[j], has_ub[j]]  # its simple bounds lb(p) <= z_j <= ub(p) as rows g z + h(p) >= 0
            bound_rows = np.zeros((2, G.shape[1]))
            bound_rows[:, j] = 1.0, -1.0
            G_j = np.vstack([G[rows], bound_rows[exists]])
            h_j = np.vstack([h[rows], np.stack([-lb[j], ub[j]])[exists]])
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
