"""Plant models and their parameter derivatives (paper section 2.1).

The sensitivity machinery (:mod:`doe_mpc_cvx.sensitivity`) is written against matrices, not scalars: a model is
anything that satisfies :class:`LinearGreyBoxModel`, i.e. it gives its continuous-time deviation model
``dx~/dt = A x~ + B u~``, ``y~ = C x~`` around a steady operating point (paper eq. 3), the derivatives of
``A, B, C`` with respect to each unknown parameter, and the operating point with its output sensitivity.
:class:`CathodeModel` is the paper's PEM fuel-cell cathode, one instance of that protocol.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Protocol, Self, runtime_checkable

import numpy as np

from .errors import ModelError

FARADAY = 96485.33212  # C/mol
GAS_CONSTANT = 8.314462618  # J/(mol K)
MOLAR_MASS_O2 = 0.031999  # kg/mol
MOLAR_MASS_H2O = 0.018015  # kg/mol
MOLAR_MASS_AIR = 0.028965  # kg/mol
MASS_FRACTION_O2 = 0.2314  # oxygen mass fraction of dry air


@dataclass(frozen=True)
class StateSpace:
    """Continuous-time deviation model ``dx/dt = A x + B u``, ``y = C x`` (paper eq. 3), or its derivative.

    Shapes: ``A`` (n, n), ``B`` (n, m), ``C`` (p, n).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray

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
    """Steady operating point ``(x0, u0, y0)`` around which the deviation model holds (``dx0/dt = 0``)."""

    x0: np.ndarray
    u0: np.ndarray
    y0: np.ndarray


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


@dataclass(frozen=True)
class CathodeModel:
    """Linear PEM fuel-cell cathode of the paper (eqs. 1-3): state ``m_ca`` (kg), input ``I`` (A), output ``p_ca`` (Pa).

    ``dm/dt = k I - c (p_ca - p_atm)`` with ``p_ca = R T m / (V M_air)`` and
    ``k = lam M_O2 n / (4 F w_O2) - M_O2 n / (4 F) + M_H2O n / (2 F)`` (eq. 2). The unknown parameters are the
    nozzle coefficient ``c`` (kg/(s Pa)) and the cathode volume ``V`` (m^3). Defaults are DESIGN.md's: ``c`` is
    chosen so that ``p_ca = 108.805 kPa`` at ``u0 = 50 A``.
    """

    c: float = 4.665e-7
    V: float = 0.01
    T: float = 343.15
    stoichiometry: float = 2.0
    n_cells: int = 96
    u0: float = 50.0
    p_atm: float = 101325.0

    def __post_init__(self) -> None:
        for name in ("c", "V", "T", "stoichiometry", "n_cells", "p_atm"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ModelError(f"CathodeModel.{name} = {value!r} must be a positive finite number")
        if not np.isfinite(self.u0) or self.u0 < 0:
            raise ModelError(f"CathodeModel.u0 = {self.u0!r} must be a finite current >= 0 A")
        if self.stoichiometry * MOLAR_MASS_O2 / MASS_FRACTION_O2 <= MOLAR_MASS_O2 - 2 * MOLAR_MASS_H2O:
            raise ModelError(f"CathodeModel.stoichiometry = {self.stoichiometry!r} gives no net inflow; raise it")

    # --- physics (eq. 2) -------------------------------------------------------------------------------------
    @property
    def k(self) -> float:
        """Net mass inflow per ampere, kg/(A s) (eq. 2)."""
        n, lam = self.n_cells, self.stoichiometry
        return (
            lam * MOLAR_MASS_O2 * n / (4 * FARADAY * MASS_FRACTION_O2)
            - MOLAR_MASS_O2 * n / (4 * FARADAY)
            + MOLAR_MASS_H2O * n / (2 * FARADAY)
        )

    @property
    def g(self) -> float:
        """Ideal-gas factor ``dp_ca/dm_ca = R T / (V M_air)``, Pa/kg."""
        return GAS_CONSTANT * self.T / (self.V * MOLAR_MASS_AIR)

    @property
    def time_constant_s(self) -> float:
        """Pressure time constant ``1 / (c g)``, s."""
        return 1.0 / (self.c * self.g)

    # --- LinearGreyBoxModel -----------------------------------------------------------------------------------
    @property
    def param_names(self) -> tuple[str, ...]:
        return ("c", "V")

    def parameter(self, name: str) -> float:
        self._check_param(name)
        return float(getattr(self, name))

    def state_space(self) -> StateSpace:
        """``A_c = -c g``, ``b_c = k``, ``c_m = g`` (eq. 3, exact: the model is affine)."""
        g = self.g
        return StateSpace(A=np.array([[-self.c * g]]), B=np.array([[self.k]]), C=np.array([[g]]))

    def state_space_derivative(self, name: str) -> StateSpace:
        """``A_c,c = -g``, ``A_c,V = c g / V``, ``c_m,c = 0``, ``c_m,V = -g / V``, ``b_c,theta = 0``."""
        self._check_param(name)
        g = self.g
        if name == "c":
            return StateSpace(A=np.array([[-g]]), B=np.zeros((1, 1)), C=np.zeros((1, 1)))
        return StateSpace(A=np.array([[self.c * g / self.V]]), B=np.zeros((1, 1)), C=np.array([[-g / self.V]]))

    def operating_point(self) -> OperatingPoint:
        """``y0 = p_atm + k u0 / c`` and ``x0 = y0 V M_air / (R T)``."""
        y0 = self.p_atm + self.k * self.u0 / self.c
        x0 = y0 / self.g
        return OperatingPoint(x0=np.array([x0]), u0=np.array([self.u0]), y0=np.array([y0]))

    def operating_point_sensitivity(self, name: str) -> np.ndarray:
        """``psi_0 = dy0/dtheta``: ``-k u0 / c**2`` for ``c``, ``0`` for ``V``."""
        self._check_param(name)
        if name == "c":
            return np.array([-self.k * self.u0 / self.c**2])
        return np.zeros(1)

    def with_parameters(self, **values: float) -> Self:
        """A copy with some fields replaced, e.g. a plant whose true ``V`` differs from the guess."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ModelError(f"CathodeModel has no field {unknown[0]!r}; fields are {sorted(known)}")
        return dataclasses.replace(self, **values)

    def _check_param(self, name: str) -> None:
        if name not in self.param_names:
            raise ModelError(f"unknown parameter {name!r}: the cathode's identifiable parameters are c and V")
