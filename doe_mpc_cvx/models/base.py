"""Plant models and their parameter derivatives (paper section 2.1).

The sensitivity machinery (:mod:`doe_mpc_cvx.maths.sensitivity`) is written against matrices, not scalars: a model is
anything that satisfies :class:`LinearGreyBoxModel`, i.e. it gives its continuous-time deviation model
``dx~/dt = A x~ + B u~``, ``y~ = C x~`` around a steady operating point (paper eq. 3), the derivatives of
``A, B, C`` with respect to each unknown parameter, and the operating point with its output sensitivity.
The paper's PEM fuel-cell cathode is :class:`~doe_mpc_cvx.models.cathode.CathodeModel`.
:class:`Limits` are a bench's limits; a model gives its defaults through ``default_limits()``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Self, runtime_checkable

import numpy as np

from ..errors import ControllerError


@dataclass(frozen=True)
class StateSpace:
    """Continuous-time deviation model ``dx/dt = A x + B u``, ``y = C x + D u`` (paper eq. 3), or its derivative.

    Shapes: ``A`` (n, n), ``B`` (n, m), ``C`` (p, n), ``D`` (p, m) or None (no feedthrough: zero). A stack of
    derivatives has a leading parameter axis on each. The output sample at ``t_k`` sees the input held just before
    ``t_k`` (``y_k = C x_k + D u_(k-1)``, docs/method.md), so a bench never has an algebraic loop.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray | None = None

    def feedthrough(self) -> np.ndarray:
        """``D``, zeros of the right shape where there is none."""
        if self.D is not None:
            return self.D
        return np.zeros((*self.C.shape[:-1], self.B.shape[-1]))

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def n_inputs(self) -> int:
        return self.B.shape[1]

    @property
    def n_outputs(self) -> int:
        return self.C.shape[0]


@dataclass(frozen=True)
class OperatingPoint:
    """The point ``(x0, u0, y0)`` an experiment starts from: the steady operating point around which the deviation
    model holds (``dx0/dt = 0``), or for a model built with ``steady_state=False`` the given start state with the
    input held before the start (``y0 = g(x0, u0, theta)``)."""

    x0: np.ndarray
    u0: np.ndarray
    y0: np.ndarray


@dataclass(frozen=True)
class Limits:
    """Bench limits in absolute units: per input ``u_min, u_max`` and ``du_dt_max`` (per second), per output
    ``y_min, y_max``; each a number (the same for every channel) or one value per channel.

    The input limits and the rate limit are hard constraints on the commanded input and must be given; the output
    limits are soft (slack with an exact L1 penalty), so that every step stays feasible after a disturbance, and
    default to none. A model gives its bench's defaults through ``default_limits()`` (the cathode's are
    :data:`CATHODE_LIMITS`, eq. 23 of the paper in absolute units).
    """

    u_min: float | tuple[float, ...]
    u_max: float | tuple[float, ...]
    du_dt_max: float | tuple[float, ...]
    y_min: float | tuple[float, ...] | None = None
    y_max: float | tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if not np.all(np.asarray(self.u_min) < np.asarray(self.u_max)):
            raise ControllerError(f"limits.u_min = {self.u_min} must be below limits.u_max = {self.u_max}")
        y_min = -np.inf if self.y_min is None else np.asarray(self.y_min)
        y_max = np.inf if self.y_max is None else np.asarray(self.y_max)
        if not np.all(y_min < y_max):
            raise ControllerError(f"limits.y_min = {self.y_min} must be below limits.y_max = {self.y_max}")
        if not np.all(np.asarray(self.du_dt_max) > 0):
            raise ControllerError(f"limits.du_dt_max = {self.du_dt_max} must be positive (units per second)")

    @classmethod
    def unbounded(cls, n_inputs: int, n_outputs: int) -> Limits:
        """Wide input limits (1e4 model units) and no output limits, for models that give none; give real ones
        (interior-point solvers lose accuracy with bounds far beyond the signals' scale). ``n_outputs`` is kept for
        the callers' symmetry: without output limits it sizes nothing."""
        big = 1e4
        return cls(u_min=(-big,) * n_inputs, u_max=(big,) * n_inputs, du_dt_max=(big,) * n_inputs)

    def inputs(self, n_inputs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``u_min, u_max, du_dt_max`` as arrays of one value per input."""
        return tuple(_per_channel(v, n_inputs, name) for v, name in  # type: ignore[return-value]
                     ((self.u_min, "u_min"), (self.u_max, "u_max"), (self.du_dt_max, "du_dt_max")))

    def outputs(self, n_outputs: int) -> tuple[np.ndarray, np.ndarray]:
        """``y_min, y_max`` as arrays of one value per output (``-inf``, ``inf`` where none is given)."""
        y_min = -np.inf if self.y_min is None else self.y_min
        y_max = np.inf if self.y_max is None else self.y_max
        return _per_channel(y_min, n_outputs, "y_min"), _per_channel(y_max, n_outputs, "y_max")


def _per_channel(value: float | tuple[float, ...], size: int, name: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.size == 1:
        return np.full(size, arr[0])
    if arr.size != size:
        raise ControllerError(f"limits.{name} = {value} has {arr.size} values; give one or {size}")
    return arr


@runtime_checkable
class LinearGreyBoxModel(Protocol):
    """What the sensitivity model, the MPC and the closed loop need from a plant model.

    The model is exact in deviation coordinates around its operating point: ``x = x0 + x~``, ``u = u0 + u~``,
    ``y = y0 + y~``. Parameter derivatives are partial derivatives at fixed ``u0``.
    """

    @property
    def param_names(self) -> tuple[str, ...]: ...

    def parameter(self, name: str) -> float: ...

    def state_space(self) -> StateSpace: ...

    def state_space_derivative(self, name: str) -> StateSpace: ...

    def operating_point(self) -> OperatingPoint: ...

    def operating_point_sensitivity(self, name: str) -> np.ndarray: ...

    def with_parameters(self, **values: float) -> Self: ...
