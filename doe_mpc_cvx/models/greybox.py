"""General grey-box models from user functions, with derivatives computed by the complex step (paper eqs. 3-4).

A user describes the continuous-time model as plain numpy functions of the parameters ``theta``:

* :meth:`GreyBoxModel.linear`: matrices ``A(theta), B(theta), C(theta)`` of the deviation model (eq. 3), and
  optionally the operating point ``(x0(theta), y0(theta))`` and the derivatives;
* :meth:`GreyBoxModel.nonlinear`: ``dx/dt = f(x, u, theta)``, ``y = g(x, theta)`` and an input operating point
  ``u0``; the steady state ``x0`` is solved (Newton, from a guess) and the model is linearised there.

Missing derivatives are computed by the **complex step** ``dF/dv = Im F(v + i h) / h``: without subtractive
cancellation it is exact to machine precision (``h = 1e-30``) for real-analytic numpy code (not ``abs``, ``maximum``
or comparisons on the variable), with no extra dependency and no change to the user's code (automatic
differentiation would force the user to write in its namespace). Second derivatives (nonlinear models: the
parameter derivative of the Jacobian) are central differences of complex-step first derivatives.
:func:`check_derivatives` reports every derivative against central differences of the model itself.

Nonlinear plants are simulated by Runge-Kutta 4 with ``substeps`` steps per zero-order-hold interval, the complex
step going through the integrator. Every derivative is a set of evaluation *points* (the total derivative along
the state sensitivities ``xi`` (P, n) is ``Im F(x + i h_i xi_i, u, theta + i h_i e_i) / h_i``, one point per
parameter), evaluated one call per point, or one call per derivative with ``vectorized=True`` (docs/method.md,
"Nonlinear models").
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol, Self, runtime_checkable

import numpy as np

from ..errors import ModelError
from .base import Limits, LinearGreyBoxModel, OperatingPoint, StateSpace

#: Complex-step size relative to ``max(|v|, 1)``: far below rounding, so the derivative is exact.
CS_STEP = 1e-30
#: The units of a model's time (``ModelInfo.time_unit``).
TIME_UNITS = ("s", "min", "h")
#: Central-difference step relative to ``max(|v|, |v_ref|, 1e-8)``, about ``eps**(1/3)``.
FD_STEP = 6e-6

ArrayFn = Callable[..., np.ndarray]
Matrices = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
MatrixDerivatives = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


@runtime_checkable
class NonlinearModel(Protocol):
    """A model the closed loop simulates by its nonlinear equations and the MPC re-linearises at every step
    (when ``is_nonlinear`` is true)."""

    @property
    def is_nonlinear(self) -> bool: ...

    @property
    def param_names(self) -> tuple[str, ...]: ...

    def steady_state_sensitivity(self) -> np.ndarray: ...

    def linearise(self, x: np.ndarray, u: np.ndarray, xi: np.ndarray) -> tuple[StateSpace, StateSpace]: ...

    def rk4_step(self, x: np.ndarray, u: np.ndarray, dt: float, xi: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray | None]: ...

    def output(self, x: np.ndarray, xi: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]: ...


def complex_step_jacobian(fun: Callable[[np.ndarray], np.ndarray], v: np.ndarray) -> np.ndarray:
    """Exact Jacobian ``d fun / d v`` (rows: outputs, columns: ``v``) by the complex step, one call per column."""
    v = np.asarray(v, dtype=float)
    points, h = _cs_points(v)
    cols = [np.imag(np.asarray(fun(points[:, j]))).ravel() / h[j] for j in range(v.size)]
    return np.array(cols).T.reshape(*np.shape(fun(v)), v.size)


def _cs_points(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Complex-step points ``v + i h_j e_j`` as columns (v.size, v.size) and their steps
    ``h_j = CS_STEP max(|v_j|, 1)``."""
    h = CS_STEP * np.maximum(np.abs(v), 1.0)
    return v[:, None] + 1j * np.diag(h), h


def _fd_points(v: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference points ``v + h_j e_j``, then ``v - h_j e_j``, as columns (v.size, 2 v.size) and their
    steps ``h_j = FD_STEP max(|v_j|, |ref_j|, 1e-8)``."""
    h = FD_STEP * np.maximum(np.maximum(np.abs(v), np.abs(ref)), 1e-8)
    shift = np.diag(h)
    return v[:, None] + np.hstack([shift, -shift]), h


def _columns(v: np.ndarray, count: int) -> np.ndarray:
    """``v`` repeated as ``count`` columns."""
    return np.repeat(v[:, None], count, axis=1)


def _evaluate(fun: ArrayFn, batches: Sequence[tuple[np.ndarray, ...]], vectorized: bool) -> list[np.ndarray]:
    """``fun`` at the points of several batches; a batch is the tuple of ``fun``'s arguments, one column per point.

    Vectorized: one call on all points (the batches joined column-wise); otherwise one call per point on 1-D
    arguments. Returns one array per batch, its points along the last axis.
    """
    if vectorized:
        out = np.asarray(fun(*(np.concatenate(args, axis=1) for args in zip(*batches, strict=True))))
        ends = list(itertools.accumulate(batch[0].shape[1] for batch in batches))
        return [out[..., end - batch[0].shape[1] : end] for batch, end in zip(batches, ends, strict=True)]
    return [np.stack([np.asarray(fun(*(a[:, j] for a in batch))) for j in range(batch[0].shape[1])], axis=-1)
            for batch in batches]


def _check_broadcasting(f: ArrayFn, g: ArrayFn, x: np.ndarray, u: np.ndarray, theta: np.ndarray,
                        feedthrough: bool) -> None:
    """Refuse ``vectorized=True`` unless ``f`` and ``g`` on a batch of three random complex points near
    ``(x, u, theta)`` return one column per point, equal (to rounding) to their calls point by point."""
    rng = np.random.default_rng(0)

    def points(v: np.ndarray) -> np.ndarray:
        return v[:, None] * (1.0 + 1e-3 * rng.uniform(-1, 1, (v.size, 3))) + 1j * CS_STEP * rng.normal(size=(v.size, 3))

    xs, us, ths = points(x), points(u), points(theta)
    for name, fun, batch in (("f(x (n, 3), u (m, 3), theta (P, 3))", f, (xs, us, ths)),
                             ("g(x (n, 3), u (m, 3), theta (P, 3))" if feedthrough else "g(x (n, 3), theta (P, 3))",
                              g, (xs, us, ths))):
        expected = _evaluate(fun, [batch], vectorized=False)[0]
        try:
            batched = np.asarray(fun(*batch))
            problem = "" if batched.shape == expected.shape else f"returned shape {batched.shape}"
        except Exception as exc:  # whatever the user's code raises on 2-D arrays
            problem = f"raised {type(exc).__name__}: {exc}"
        if not problem and not all(np.allclose(part(batched), part(expected), rtol=1e-12, equal_nan=True,
                                               atol=1e-12 * np.abs(part(expected)).max(initial=0.0))
                                   for part in (np.real, np.imag)):
            problem = "returned columns that differ from the calls on each column"
        if problem:
            raise ModelError(f"vectorized=True, but the functions do not broadcast over a batch of points: {name} "
                             f"{problem} (expected shape {expected.shape}, column j equal to the call on column j). "
                             "Write f and g with elementwise operations on the rows (x[0], theta[1], ..) or drop "
                             "vectorized=True")


@dataclass(frozen=True)
class ModelInfo:
    """What a study and the MPC need to know about a model besides its equations: names, units, scales, limits.

    ``output_scale`` is the output unit inside the QP (1000 Pa: the cathode's pressure in kPa); the default noise
    standard deviation of the MPC is one such unit, and ``output_units`` name that unit: figures and tables show an
    output as ``y / output_scale`` in ``output_units`` (the cathode's pressure, in Pa in the arrays, as kPa).
    ``limits`` are the bench's default limits; ``sample_time_s`` the model's sample time, which
    :func:`~doe_mpc_cvx.maths.sensitivity.fisher_information`, :class:`~doe_mpc_cvx.control.controller.DoeMpc` and the
    identification use when no ``dt`` is given (without it they require ``dt``). ``time_unit`` (``"s"``, ``"min"``
    or ``"h"``) is the unit of the model's time: of ``dt`` and ``sample_time_s``, of the derivatives ``f`` returns,
    of the rate limits ``du_dt_max`` and of the time columns and axes of tables and figures.
    """

    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    input_units: tuple[str, ...] = ()
    output_units: tuple[str, ...] = ()
    output_scale: tuple[float, ...] = ()
    limits: Limits | None = None
    sample_time_s: float | None = None
    time_unit: str = "s"


@dataclass(frozen=True)
class GreyBoxModel:
    """A grey-box model given by user functions; satisfies :class:`~doe_mpc_cvx.models.LinearGreyBoxModel`.

    Build it with :meth:`linear` or :meth:`nonlinear`; do not call the constructor directly.
    """

    param_names: tuple[str, ...]
    theta: np.ndarray
    u0: np.ndarray
    info: ModelInfo
    matrices: Matrices | None = None
    operating: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None
    derivatives: MatrixDerivatives | None = None
    f: ArrayFn | None = None
    g: ArrayFn | None = None
    substeps: int = 10
    vectorized: bool = False
    feedthrough: bool = False
    steady_state: bool = True
    _x0: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    # --- construction ---------------------------------------------------------------------------------------
    @classmethod
    def linear(
        cls,
        matrices: Matrices,
        theta: dict[str, float],
        n_inputs: int,
        operating_point: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
        u0: Sequence[float] | float = 0.0,
        derivatives: MatrixDerivatives | None = None,
        info: ModelInfo | None = None,
    ) -> GreyBoxModel:
        """A linear deviation model ``dx~/dt = A x~ + B u~, y~ = C x~`` around ``(x0, u0, y0)`` (eq. 3).

        Parameters
        ----------
        matrices
            ``theta -> (A, B, C)`` with shapes (n, n), (n, m), (p, n), or ``(A, B, C, D)`` with a feedthrough
            ``D`` (p, m) (``y_k = C x_k + D u_(k-1)``: the sample sees the input held before it); must accept a
            complex ``theta``.
        theta
            Nominal parameter values by name, e.g. ``{"c": 4.665e-7, "V": 0.01}``.
        n_inputs
            Number of inputs m (to size the default operating point).
        operating_point
            ``theta -> (x0, y0)`` in absolute units; default zeros (a pure deviation model).
        u0
            Input at the operating point.
        derivatives
            Optional ``theta -> (dA, dB, dC, dy0)`` stacked per parameter, shapes (P, n, n), (P, n, m),
            (P, p, n), (P, p) (with a ``D``: ``(dA, dB, dC, dD, dy0)``, dD (P, p, m)); computed by the complex step
            when omitted, and checked against it here when given (a :class:`ModelError` names the first wrong one).
        info
            Names, units, output scales and default limits.
        """
        names, values = _theta(theta)
        given = tuple(np.asarray(m, dtype=float) for m in _call("matrices(theta)", matrices, values))
        if len(given) not in (3, 4):
            raise ModelError(f"matrices(theta) returned {len(given)} arrays: return (A, B, C) or (A, B, C, D)")
        a, b, c = given[:3]
        n = a.shape[0] if a.ndim == 2 else -1
        if a.shape != (n, n) or b.shape != (n, n_inputs) or c.ndim != 2 or c.shape[1] != n:
            raise ModelError(f"matrices(theta) returned A {a.shape}, B {b.shape}, C {c.shape}: expected (n, n), "
                             f"(n, {n_inputs}), (p, n)")
        if len(given) == 4 and given[3].shape != (c.shape[0], n_inputs):
            raise ModelError(f"matrices(theta) returned D {given[3].shape}: expected ({c.shape[0]}, {n_inputs})")
        for what, arr in zip("ABCD", given, strict=False):
            _check_finite(f"matrices(theta)'s {what}", arr)
        start = np.atleast_1d(np.asarray(u0, dtype=float))
        start = np.full(n_inputs, start[0]) if start.size == 1 else start
        if start.shape != (n_inputs,):
            raise ModelError(f"u0 has shape {start.shape}; expected ({n_inputs},)")
        model = cls(
            param_names=names, theta=values, u0=start, info=_checked_info(info, b.shape[1], c.shape[0]),
            matrices=matrices, operating=operating_point, derivatives=derivatives, feedthrough=len(given) == 4,
        )
        if derivatives is not None:
            _check_supplied_derivatives(model)
        return model

    @classmethod
    def nonlinear(
        cls,
        f: ArrayFn,
        g: ArrayFn,
        theta: dict[str, float],
        u0: Sequence[float] | float,
        x0: Sequence[float],
        info: ModelInfo | None = None,
        substeps: int = 10,
        vectorized: bool = False,
        steady_state: bool = True,
    ) -> GreyBoxModel:
        """A nonlinear model ``dx/dt = f(x, u, theta)``, ``y = g(x, theta)`` or ``g(x, u, theta)``, started at the
        steady state for input ``u0`` or at a given state.

        Parameters
        ----------
        f, g
            Plain numpy functions of 1-D arrays ``x`` (n), ``u`` (m), ``theta`` (P) that accept complex arrays. An
            output function of three arguments ``g(x, u, theta)`` has a feedthrough: the sample at ``t_k`` sees the
            input held just before it, ``y_k = g(x_k, u_(k-1))`` (docs/method.md).
        theta
            Nominal parameter values by name.
        u0
            Input at the operating point; with ``steady_state=False`` the input held before the start (the
            feedthrough's input of the first sample, and the first command's rate-limit reference).
        x0
            Steady state at ``u0`` or a guess of it: Newton refines it (``f(x0, u0, theta) = 0``); with
            ``steady_state=False`` the start state as given.
        info
            Names, units, output scales and default limits.
        substeps
            Runge-Kutta 4 steps per sample interval for the plant simulation.
        vectorized
            Declare that ``f`` and ``g`` also broadcast over a batch of points, one per column: ``x`` (n, B), ``u``
            (m, B) and ``theta`` (P, B) give (n, B) and (p, B), column ``j`` equal to the call on column ``j``. Every
            derivative is then one call on all its points; checked here on a few random points.
        steady_state
            True (default): start at the steady state of ``u0``. False: start at ``x0`` as given, with zero state
            sensitivities: integrating states, batch processes, any start not at rest (the predictions are
            linearised along the trajectory, which needs no steady state).

        The functions are checked at the start point, each failure one :class:`ModelError` naming the function:
        shapes, NaN or inf, derivatives the complex step cannot see (against central differences) and, given the
        sample time, one integration step that explodes.
        """
        names, values = _theta(theta)
        u0_arr = np.atleast_1d(np.asarray(u0, dtype=float))
        guess = np.atleast_1d(np.asarray(x0, dtype=float))
        _check_finite("x0", guess)
        _check_finite("u0", u0_arr)
        feedthrough = _takes_input(g)
        out = g if feedthrough else (lambda x, u, th: g(x, th))
        fx = np.asarray(_call("f(x0, u0, theta)", f, guess, u0_arr, values))
        y = np.asarray(_call("g(x0, u0, theta)" if feedthrough else "g(x0, theta)", out, guess, u0_arr, values))
        if fx.shape != guess.shape or y.ndim != 1:
            raise ModelError(f"f(x0, u0, theta) has shape {fx.shape} (expected {guess.shape}) and g "
                             f"{y.shape} (expected (p,)): return 1-D arrays")
        _check_finite("f(x0, u0, theta)", fx)
        _check_finite("g at x0", y)
        if not isinstance(substeps, int) or substeps < 1:
            raise ModelError(f"substeps = {substeps!r} must be an integer >= 1")
        if vectorized:
            _check_broadcasting(f, out, guess, u0_arr, values, feedthrough)
        model = cls(
            param_names=names, theta=values, u0=u0_arr, info=_checked_info(info, u0_arr.size, y.size), f=f, g=g,
            substeps=substeps, vectorized=bool(vectorized), feedthrough=feedthrough, steady_state=bool(steady_state),
        )
        model = model._with_steady_state(guess) if steady_state else dataclasses.replace(model, _x0=guess.copy())
        model._check_functions()
        return model

    def _g(self, x: np.ndarray, u: np.ndarray, th: np.ndarray) -> np.ndarray:
        """The output function with the input argument, whether or not the user's ``g`` takes one."""
        return self.g(x, u, th) if self.feedthrough else self.g(x, th)

    def _check_functions(self) -> None:
        """At the start point: complex-step Jacobians of ``f`` and ``g`` against central differences (a function
        the complex step cannot differentiate, such as ``abs``, gives wrong sensitivities silently), and one
        integration step at the model's sample time, if it has one."""
        x, u, th = self._x0, self.u0, self.theta
        v = np.concatenate([x, u, th])
        cuts = (x.size, x.size + u.size)
        for name, user in (("f", self.f), ("g", self._g)):
            def fun(z: np.ndarray, user: ArrayFn = user) -> np.ndarray:
                return np.asarray(user(*np.split(z, cuts)))

            exact = complex_step_jacobian(fun, v)
            points, h = _fd_points(v, v)
            values = [np.real(fun(points[:, j])) for j in range(points.shape[1])]
            central = np.array([(values[j] - values[j + v.size]) / (2 * h[j]) for j in range(v.size)]).T
            size = max(np.abs(central).max(initial=0.0), np.abs(exact).max(initial=0.0), 1e-300)
            rounding = 1e-12 * max(float(np.abs(values).max(initial=0.0)), 1e-300) / h  # per column
            if not np.all(np.isfinite(exact)) or np.any(np.abs(exact - central) > 1e-4 * size + rounding):
                raise ModelError(f"{name}'s derivatives by the complex step disagree with central differences at the "
                                 "start point: write it in real-analytic numpy (no abs, maximum, minimum, clip or "
                                 "comparisons on x, u or theta; e.g. sqrt(x**2 + eps) for |x|)")
        dt = self.info.sample_time_s
        if dt is not None:
            with np.errstate(all="ignore"):  # a trial step: a stiff model's NaN is the refusal below, not a warning
                x1 = self._rk4(x, u, dt, th)
                moved = float(np.abs(x1 - x).max())
                scale = 100 * dt * float(np.abs(self.f(x, u, th)).max()) + 1e-9 * (float(np.abs(x).max()) + 1.0)
            if not np.all(np.isfinite(x1)) or moved > scale:
                raise ModelError(f"one integration step of dt = {dt:g} {self.info.time_unit} from x0 gives "
                                 f"{x1.tolist()}: the model is too stiff for {self.substeps} RK4 substeps; raise "
                                 "substeps= or shorten the sample time")

    def _with_steady_state(self, guess: np.ndarray) -> GreyBoxModel:
        u0, th = self.u0, self.theta

        def residual(x: np.ndarray) -> np.ndarray:
            return np.asarray(self.f(x, u0, th))

        import scipy.optimize  # lazy: a second of import (with scipy.stats), only for a nonlinear model's steady state

        advice = ("give a better x0 guess or an input with a steady state, or start where the process is with "
                  "steady_state=False (integrating states, batch processes)")
        with np.errstate(all="ignore"):
            sol = scipy.optimize.root(residual, guess, jac=lambda x: complex_step_jacobian(residual, x), tol=1e-14)
            scale = max(np.abs(residual(guess)).max(), 1e-300)
            solved = np.all(np.isfinite(sol.x)) and np.abs(residual(sol.x)).max() <= 1e-9 * max(scale, 1.0)
            jac = complex_step_jacobian(residual, sol.x) if solved else None
        if not solved:
            raise ModelError(f"no steady state found near x0 = {guess.tolist()} for u0 = {u0.tolist()}: {advice}")
        if not np.all(np.isfinite(jac)) or np.linalg.cond(jac) > 1e12:
            raise ModelError(f"the steady state x0 = {sol.x.tolist()} for u0 = {u0.tolist()} is singular (df/dx is "
                             f"not invertible there: an integrator, or a state that nothing pins): {advice}")
        return dataclasses.replace(self, _x0=sol.x)

    # --- LinearGreyBoxModel ------------------------------------------------------------------------------------
    @property
    def is_nonlinear(self) -> bool:
        return self.f is not None

    def parameter(self, name: str) -> float:
        return float(self.theta[self._index(name)])

    def state_space(self) -> StateSpace:
        """The deviation model at the operating point: the user's matrices or the Jacobians of ``f`` and ``g``."""
        if not self.is_nonlinear:
            a, b, c, *d = (np.asarray(m, dtype=float) for m in self.matrices(self.theta))
            return StateSpace(A=a, B=b, C=c, D=d[0] if d else None)
        ss, _ = self.linearise(self._x0, self.u0, np.zeros((len(self.param_names), self._x0.size)))
        return ss

    def state_space_derivative(self, name: str) -> StateSpace:
        """``dA/dtheta, dB/dtheta, dC/dtheta, dD/dtheta`` at fixed ``u0`` (for nonlinear models including the shift of
        a steady x0)."""
        i = self._index(name)
        if not self.is_nonlinear:
            da, db, dc, dd, _ = self._linear_derivatives
            return StateSpace(A=da[i], B=db[i], C=dc[i], D=dd[i] if self.feedthrough else None)
        _, d = self.linearise(self._x0, self.u0, self.steady_state_sensitivity())
        return StateSpace(A=d.A[i], B=d.B[i], C=d.C[i], D=None if d.D is None else d.D[i])

    def operating_point(self) -> OperatingPoint:
        if self.is_nonlinear:
            return OperatingPoint(x0=self._x0.copy(), u0=self.u0.copy(), y0=self.output(self._x0, u=self.u0)[0])
        if self.operating:
            x0, y0 = self.operating(self.theta)
        else:
            ss = self.state_space()
            x0, y0 = np.zeros(ss.n_states), np.zeros(ss.n_outputs)
        return OperatingPoint(x0=np.asarray(x0, dtype=float), u0=self.u0.copy(), y0=np.asarray(y0, dtype=float))

    def operating_point_sensitivity(self, name: str) -> np.ndarray:
        """``psi_0 = dy0/dtheta`` at fixed ``u0``."""
        i = self._index(name)
        if self.is_nonlinear:
            xi0 = self.steady_state_sensitivity()
            _, psi = self.output(self._x0, xi0, self.u0)
            return psi[i]
        return self._linear_derivatives[4][i]

    def with_parameters(self, **values: float) -> Self:
        """A copy with some parameters replaced (for nonlinear models the steady state is solved again)."""
        for name in sorted(values):  # an unknown one is a ModelError naming it
            self._index(name)
        theta = np.array([float(values.get(n, v)) for n, v in zip(self.param_names, self.theta, strict=True)])
        copy = dataclasses.replace(self, theta=theta)
        return copy._with_steady_state(self._x0) if self.is_nonlinear and self.steady_state else copy

    # --- metadata ------------------------------------------------------------------------------------------
    @property
    def output_scale(self) -> np.ndarray:
        return _output_scale(self.info, self.n_outputs)

    @property
    def n_outputs(self) -> int:
        return len(self.info.output_names)

    def default_limits(self) -> Limits:
        """The bench's limits from :attr:`info`, or unbounded ones."""
        return self.info.limits or Limits.unbounded(self.u0.size, self.n_outputs)

    # --- derivatives ----------------------------------------------------------------------------------------
    @functools.cached_property
    def _linear_derivatives(self) -> tuple[np.ndarray, ...]:
        """``dA, dB, dC, dD, dy0`` stacked per parameter: the user's ``derivatives`` (``dD`` zero without a
        feedthrough) or the complex step of the matrices and the operating output; computed once per model and
        read-only (every :meth:`state_space_derivative` and :meth:`operating_point_sensitivity` returns views)."""
        ss = self.state_space()
        n, m, p, n_p = ss.n_states, ss.n_inputs, ss.n_outputs, len(self.theta)
        if self.derivatives is not None:
            stack = [np.array(d, dtype=float) for d in self.derivatives(self.theta)]
            if len(stack) == 4:
                stack.insert(3, np.zeros((n_p, p, m)))
        else:
            def stacked(th: np.ndarray) -> np.ndarray:
                parts = [np.asarray(mat).ravel() for mat in self.matrices(th)]
                if len(parts) == 3:
                    parts.append(np.zeros(p * m))
                if self.operating is not None:
                    parts.append(np.asarray(self.operating(th)[1]).ravel())
                return np.concatenate(parts)

            jac = complex_step_jacobian(stacked, self.theta).T  # (P, entries)
            da, db, dc, dd, rest = np.split(jac, np.cumsum([n * n, n * m, p * n, p * m]), axis=1)
            stack = [da.reshape(-1, n, n), db.reshape(-1, n, m), dc.reshape(-1, p, n), dd.reshape(-1, p, m),
                     rest if self.operating is not None else np.zeros((n_p, p))]
        for d in stack:
            d.setflags(write=False)
        return tuple(stack)

    @functools.cached_property
    def _theta_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The complex-step points ``theta + i h_i e_i`` (P, P) and steps ``h`` (P,) of the parameters, once."""
        return _cs_points(self.theta)

    def steady_state_sensitivity(self) -> np.ndarray:
        """``dx0/dtheta`` of the start, shape (P, n): ``-f_x^-1 f_theta`` at a steady state (implicit function
        theorem), zero at a start given with ``steady_state=False``."""
        x0, u0, th = self._x0, self.u0, self.theta
        n, n_p = x0.size, th.size
        if not self.steady_state:
            return np.zeros((n_p, n))
        (zx, hx), (zt, ht) = _cs_points(x0), self._theta_points
        fx, fth = _evaluate(self.f, [(zx, _columns(u0, n), _columns(th, n)),
                                     (_columns(x0, n_p), _columns(u0, n_p), zt)], self.vectorized)
        return -np.linalg.solve(fx.imag / hx, fth.imag / ht).T

    def _total_derivative(self, fun: ArrayFn, x: np.ndarray, xi: np.ndarray, *args: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
        """``fun(x, *args, theta)`` and its total parameter derivatives (P, ..) when ``dx/dtheta = xi`` (P, n).

        Derivative ``i`` is one complex step ``Im fun(x + i h xi_i, .., theta + i h e_i) / h``; the value and the P
        steps are one batch (one call when vectorized).
        """
        x, xi = np.asarray(x, dtype=float), np.asarray(xi, dtype=float)
        args = tuple(np.asarray(a, dtype=float) for a in args)
        th_points, h = self._theta_points
        n_p = h.size
        value, steps = _evaluate(fun, [(x[:, None], *(a[:, None] for a in args), self.theta[:, None]),
                                       (x[:, None] + 1j * (xi.T * h), *(_columns(a, n_p) for a in args), th_points)],
                                 self.vectorized)
        return np.real(value[..., 0]), (steps.imag / h).T

    def linearise(self, x: np.ndarray, u: np.ndarray, xi: np.ndarray) -> tuple[StateSpace, StateSpace]:
        """Jacobians of the model and of its sensitivity equations at ``(x, u)`` with state sensitivities ``xi``.

        Returns ``(A, B, C, D)`` and the stacked per-parameter ``(A_th, B_th, C_th, D_th)`` of the sensitivity model
        (eq. 4) linearised there: ``A_th,i = d/dx (f_x xi_i + f_theta_i)``, ``B_th,i = d/du (..)``,
        ``C_th,i = d/dx (g_x xi_i + g_theta_i)``, ``D_th,i = d/du (..)``; ``D`` and ``D_th`` are None for an output
        function without the input. ``u`` is the input held over the interval that ends at ``x``. At the steady
        state with ``xi = dx0/dtheta`` these are the total parameter derivatives of the deviation model; along a
        trajectory they give the velocity-form predictions of successive linearisation.

        ``A, B, C`` are complex steps in ``x`` and ``u``; the second derivatives central differences in ``x`` and
        ``u`` of the complex-step directional derivatives ``f_x xi_i + f_theta_i``, all points one batch per function.
        """
        x, u, th = np.asarray(x, dtype=float), np.asarray(u, dtype=float), self.theta
        n, m, n_p = x.size, u.size, th.size
        (zx, hx), (zu, hu), (zt, h) = _cs_points(x), _cs_points(u), self._theta_points
        (sx, dx), (su, du) = _fd_points(x, self._x0), _fd_points(u, self.u0)
        directions = 1j * (xi.T * h)  # (n, P): the imaginary parts of the directional steps
        # points (state, shift, parameter) flattened to columns: shift-major, parameter-minor
        x_shifted = (sx[:, :, None] + directions[:, None, :]).reshape(n, -1)
        th_x, th_u = np.tile(zt, (1, 2 * n)), np.tile(zt, (1, 2 * m))
        batches = [  # Jacobians in x and u, then the directional derivatives shifted in x and in u
            (zx, _columns(u, n), _columns(th, n)),
            (_columns(x, m), zu, _columns(th, m)),
            (x_shifted, _columns(u, 2 * n * n_p), th_x),
            (np.tile(x[:, None] + directions, (1, 2 * m)), np.repeat(su, n_p, axis=1), th_u),
        ]
        fa, fb, fda, fdb = _evaluate(self.f, batches, self.vectorized)

        def central(values: np.ndarray, steps: np.ndarray) -> np.ndarray:
            """(P, rows, variables) central differences of the directional derivatives at the shifted points."""
            d = values.reshape(values.shape[0], 2, steps.size, n_p).imag / h
            return ((d[:, 0] - d[:, 1]) / (2 * steps)[:, None]).transpose(2, 0, 1)

        if not self.feedthrough:  # g(x, theta): the batches in x, without the input
            gc, gdc = _evaluate(self.g, [(batch[0], batch[2]) for batch in batches[::2]], self.vectorized)
            return (StateSpace(A=fa.imag / hx, B=fb.imag / hu, C=gc.imag / hx),
                    StateSpace(A=central(fda, dx), B=central(fdb, du), C=central(gdc, dx)))
        gc, gd, gdc, gdd = _evaluate(self.g, batches, self.vectorized)
        return (StateSpace(A=fa.imag / hx, B=fb.imag / hu, C=gc.imag / hx, D=gd.imag / hu),
                StateSpace(A=central(fda, dx), B=central(fdb, du), C=central(gdc, dx), D=central(gdd, du)))

    # --- nonlinear simulation -------------------------------------------------------------------------------
    def rk4_step(self, x: np.ndarray, u: np.ndarray, dt: float, xi: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray | None]:
        """One zero-order-hold interval of ``dt`` by ``substeps`` RK4 steps; with ``xi`` (P, n) its sensitivities.

        The sensitivities are propagated by complex steps through the same integrator, so they are the exact
        derivatives of the simulated state; vectorized, the state and its P complex-step copies are one RK4 run.
        """
        if xi is None:
            return self._rk4(x, u, dt, self.theta), None
        return self._total_derivative(lambda z, v, th: self._rk4(z, v, dt, th), x, xi, u)

    def _rk4(self, x: np.ndarray, u: np.ndarray, dt: float, th: np.ndarray) -> np.ndarray:
        """RK4 over ``dt`` from ``x`` (n,), or from a batch of points (n, B) with ``u`` (m, B), ``th`` (P, B)."""
        h = dt / self.substeps
        half, sixth = 0.5 * h, h / 6.0
        for _ in range(self.substeps):
            k1 = np.asarray(self.f(x, u, th))
            k2 = np.asarray(self.f(x + half * k1, u, th))
            k3 = np.asarray(self.f(x + half * k2, u, th))
            k4 = np.asarray(self.f(x + h * k3, u, th))
            x = x + sixth * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    def output(self, x: np.ndarray, xi: np.ndarray | None = None, u: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray | None]:
        """``y = g(x, [u,] theta)`` and, with ``xi``, the total output sensitivities ``psi_i = g_x xi_i + g_theta_i``.

        ``u`` is the input held over the interval that ended at ``x`` (default ``u0``); only an output function
        with a feedthrough reads it.
        """
        u = self.u0 if u is None else np.atleast_1d(np.asarray(u, dtype=float))
        if xi is None:
            return np.real(np.asarray(self._g(x, u, self.theta))).astype(float), None
        return self._total_derivative(self._g, x, xi, u)

    def transition(self, x: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The state after ``u`` held for ``dt`` from ``x`` and its Jacobian ``d x_next / d x`` (n, n), by the
        complex step through the integrator (an extended Kalman filter's prediction)."""
        return self._value_and_state_jacobian(lambda z, v, th: self._rk4(z, v, dt, th), x, u)

    def measurement(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The output at ``x`` after input ``u`` and its Jacobian ``dy/dx`` (p, n), by the complex step (an extended
        Kalman filter's correction)."""
        return self._value_and_state_jacobian(self._g, x, u)

    def _value_and_state_jacobian(self, fun: ArrayFn, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``fun(x, u, theta)`` and its Jacobian in ``x`` by the complex step, one batch."""
        x, u = np.asarray(x, dtype=float), np.atleast_1d(np.asarray(u, dtype=float))
        zx, hx = _cs_points(x)
        n = x.size
        value, steps = _evaluate(fun, [(x[:, None], u[:, None], self.theta[:, None]),
                                       (zx, _columns(u, n), _columns(self.theta, n))], self.vectorized)
        return np.real(value[:, 0]), steps.imag / hx

    def simulate(self, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Outputs ``y_1..y_N`` (N, p), total sensitivities ``psi`` (N, P, p) and states (N, n) from the start.

        The experiment starts at the model's start (the steady state of ``u0`` for its ``theta``, or the given
        ``x0``), with ``xi_0 = dx0/dtheta``; sample ``k`` sees the input ``u_(k-1)`` (feedthrough).
        """
        x = self._x0.copy()
        xi = self.steady_state_sensitivity()
        ys, psis, xs = [], [], []
        for uk in u:
            uk = np.atleast_1d(uk)
            x, xi = self.rk4_step(x, uk, dt, xi)
            y, psi = self.output(x, xi, uk)
            ys.append(y)
            psis.append(psi)
            xs.append(x)
        return np.array(ys), np.array(psis), np.array(xs)

    def _index(self, name: str) -> int:
        if name not in self.param_names:
            raise ModelError(f"unknown parameter {name!r}; the model's parameters are {list(self.param_names)}")
        return self.param_names.index(name)


@dataclass(frozen=True)
class DerivativeCheck:
    """Largest relative error of each parameter derivative against central finite differences of the model.

    ``errors[name]`` maps ``A, B, C, y0`` to the largest relative error (see :func:`check_derivatives`).
    """

    errors: dict[str, dict[str, float]]

    @property
    def max_error(self) -> float:
        return max(e for per in self.errors.values() for e in per.values())

    def ok(self, tol: float = 1e-6) -> bool:
        return self.max_error <= tol

    def __str__(self) -> str:
        rows = [f"{name}: " + ", ".join(f"{k} {v:.1e}" for k, v in per.items()) for name, per in self.errors.items()]
        return "derivative check (relative error against central differences)\n  " + "\n  ".join(rows)


def check_derivatives(model: LinearGreyBoxModel, rel_step: float = 1e-5) -> DerivativeCheck:
    """Compare ``state_space_derivative`` and ``operating_point_sensitivity`` with central finite differences.

    The step is ``rel_step * |theta_i|`` (``rel_step`` if the parameter is 0). Errors are relative to
    ``max(max|fd|, max|X| / |theta_i|)`` for each differentiated quantity ``X`` (so an exactly zero derivative is
    judged against the size the quantity has); for smooth models the differences' own error is about
    ``rel_step**2``, so errors near 1e-9 mean the derivatives are right.
    """
    errors: dict[str, dict[str, float]] = {}
    for name in model.param_names:
        value = model.parameter(name)
        h = rel_step * (abs(value) if value != 0 else 1.0)
        per_unit = abs(value) if value != 0 else 1.0
        plus, minus = model.with_parameters(**{name: value + h}), model.with_parameters(**{name: value - h})
        ss, ss_p, ss_m = model.state_space(), plus.state_space(), minus.state_space()
        d = model.state_space_derivative(name)
        per = {}
        for attr in ("A", "B", "C"):
            fd = (getattr(ss_p, attr) - getattr(ss_m, attr)) / (2 * h)
            per[attr] = _rel_error(getattr(d, attr), fd, np.abs(getattr(ss, attr)).max() / per_unit)
        fd_y0 = (plus.operating_point().y0 - minus.operating_point().y0) / (2 * h)
        per["y0"] = _rel_error(model.operating_point_sensitivity(name), fd_y0,
                               np.abs(model.operating_point().y0).max() / per_unit)
        errors[name] = per
    return DerivativeCheck(errors)


def _rel_error(value: np.ndarray, reference: np.ndarray, size: float) -> float:
    scale = max(float(np.abs(reference).max(initial=0.0)), size, 1e-300)
    return float(np.abs(np.asarray(value) - reference).max(initial=0.0) / scale)


def _theta(theta: dict[str, float]) -> tuple[tuple[str, ...], np.ndarray]:
    if not isinstance(theta, dict) or not theta:
        raise ModelError("theta must be a non-empty mapping of parameter names to nominal values, e.g. {'a': 1.0}")
    values = np.array([float(v) for v in theta.values()])
    if not np.all(np.isfinite(values)):
        raise ModelError(f"theta = {theta!r}: every nominal value must be finite")
    return tuple(theta), values


def _checked_info(info: ModelInfo | None, m: int, p: int) -> ModelInfo:
    """``info`` checked against the model's ``m`` inputs and ``p`` outputs (one unique name per channel, units and
    output scales per channel or none, a positive sample time or none); default names ``u1..``, ``y1..``."""
    if info is None:
        return ModelInfo(input_names=tuple(f"u{j + 1}" for j in range(m)),
                         output_names=tuple(f"y{j + 1}" for j in range(p)))
    for field_name in ("input_names", "output_names", "input_units", "output_units", "output_scale"):
        values, what = getattr(info, field_name), field_name.split("_")[0]
        n, optional = m if what == "input" else p, not field_name.endswith("names")
        if len(values) != n and not (optional and len(values) == 0):
            entries = f"{len(values)} {'entry' if len(values) == 1 else 'entries'}"
            raise ModelError(f"ModelInfo.{field_name} = {tuple(values)!r} has {entries}; the model has {n} {what}"
                             f"{'s' if n != 1 else ''}: give one per {what}" + (" or none" if optional else ""))
    for field_name, names in (("input_names", info.input_names), ("output_names", info.output_names)):
        if len(set(names)) != len(names):
            raise ModelError(f"ModelInfo.{field_name} = {tuple(names)!r} repeats a name: the names label the "
                             "columns of tables and figures, give each channel its own")
    _output_scale(info, p)
    if info.time_unit not in TIME_UNITS:
        raise ModelError(f"ModelInfo.time_unit = {info.time_unit!r}: use one of {', '.join(TIME_UNITS)}")
    dt = info.sample_time_s
    if dt is not None and (isinstance(dt, bool) or not (np.isfinite(dt) and dt > 0)):
        raise ModelError(f"ModelInfo.sample_time_s = {dt!r} must be a positive number of seconds or None "
                         "(of minutes or hours with time_unit='min' or 'h')")
    return info


def _output_scale(info: ModelInfo, p: int) -> np.ndarray:
    scale = np.asarray(info.output_scale or (1.0,) * p, dtype=float)
    if scale.shape != (p,) or not np.all(scale > 0):
        raise ModelError(f"output_scale = {info.output_scale!r} must give one positive unit per output ({p})")
    return scale


def _takes_input(g: ArrayFn) -> bool:
    """Whether the output function is ``g(x, u, theta)`` (a feedthrough) rather than ``g(x, theta)``: by its
    signature's positional parameters (without defaults)."""
    import inspect

    try:
        params = inspect.signature(g).parameters.values()
    except (TypeError, ValueError):  # a builtin without a signature: the documented two-argument form
        return False
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) and p.default is p.empty]
    if any(p.kind is p.VAR_POSITIONAL for p in params):
        return False
    if len(positional) not in (2, 3):
        raise ModelError(f"the output function g takes {len(positional)} arguments: write g(x, theta), or "
                         "g(x, u, theta) for an output that the input feeds through")
    return len(positional) == 3


def _call(what: str, fun: Callable[..., object], *args: object) -> object:
    """``fun(*args)``, a failure in the user's code turned into one :class:`ModelError` naming the call."""
    try:
        return fun(*args)
    except Exception as exc:  # whatever the user's function raises
        raise ModelError(f"{what} raised {type(exc).__name__}: {exc}".splitlines()[0]) from None


def _check_finite(what: str, value: np.ndarray) -> None:
    if not np.all(np.isfinite(value)):
        raise ModelError(f"{what} = {np.asarray(value).tolist()} is not finite: check the function and the start "
                         "point for NaN or inf (a division by zero, log or sqrt of a negative number)")


def _check_supplied_derivatives(model: GreyBoxModel) -> None:
    """Refuse the user's ``derivatives`` where they differ from the complex-step ones of the same matrices."""
    names = ("dA", "dB", "dC", "dD", "dy0")
    exact_stack = dataclasses.replace(model, derivatives=None)._linear_derivatives
    for name, supplied, exact in zip(names, model._linear_derivatives, exact_stack, strict=True):
        if supplied.shape != exact.shape:
            raise ModelError(f"derivatives(theta)'s {name} has shape {supplied.shape}; expected {exact.shape}")
        error = _rel_error(supplied, exact, 0.0)
        if not error <= 1e-6:
            i = int(np.argmax(np.abs(supplied - exact).reshape(exact.shape[0], -1).max(axis=1)))
            raise ModelError(f"derivatives(theta)'s {name} for parameter {model.param_names[i]!r} differs from the "
                             f"complex-step derivative of matrices(theta) by {error:.1e} (relative): fix it, or "
                             "leave derivatives= out")
