"""The paper's PEM fuel-cell cathode (section 2.1): its physical constants, bench limits and sample time, and
:class:`CathodeModel`, whose physical keywords build one instance of the general
:class:`~doe_mpc_cvx.models.greybox.GreyBoxModel` (matrices of ``theta = (c, V)``), to which it delegates.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property
from numbers import Integral, Real
from typing import Self

import numpy as np

from ..errors import ModelError
from .base import Limits, OperatingPoint, StateSpace
from .greybox import GreyBoxModel, ModelInfo

FARADAY = 96485.33212  # C/mol
GAS_CONSTANT = 8.314462618  # J/(mol K)
MOLAR_MASS_O2 = 0.031999  # kg/mol
MOLAR_MASS_H2O = 0.018015  # kg/mol
MOLAR_MASS_AIR = 0.028965  # kg/mol
MASS_FRACTION_O2 = 0.2314  # oxygen mass fraction of dry air

#: The paper's cathode bench (eq. 23 in absolute units): 0-350 A, 10 A/s, p_atm to 160 kPa.
CATHODE_LIMITS = Limits(u_min=0.0, u_max=350.0, du_dt_max=10.0, y_min=101325.0, y_max=160000.0)
#: The paper's sample time of the cathode (s).
CATHODE_SAMPLE_TIME_S = 0.1
#: The cathode's input, the stack current, is in amperes (also the unit of a disturbance step's amplitude).
CATHODE_CURRENT_UNIT = "A"
#: The physical range of each keyword of :class:`CathodeModel` ``(low, high, unit)``, inclusive: the model refuses
#: values outside it, and the study schema checks the same ranges before anything is built.
CATHODE_RANGES: dict[str, tuple[float, float, str]] = {
    "c": (1e-12, 1e-2, "kg/(s Pa)"), "V": (1e-6, 100.0, "m^3"), "T": (200.0, 500.0, "K"),
    "stoichiometry": (1.0, 20.0, ""), "n_cells": (1, 10_000, "cells"), "u0": (0.0, 1e4, "A"),
    "p_atm": (3e4, 2e5, "Pa"),
}


@dataclass(frozen=True)
class CathodeModel:
    """Linear PEM fuel-cell cathode of the paper (eqs. 1-3): state ``m_ca`` (kg), input ``I`` (A), output ``p_ca`` (Pa).

    ``dm/dt = k I - c (p_ca - p_atm)`` with ``p_ca = R T m / (V M_air)`` and
    ``k = lam M_O2 n / (4 F w_O2) - M_O2 n / (4 F) + M_H2O n / (2 F)`` (eq. 2). The unknown parameters are the
    nozzle coefficient ``c`` (kg/(s Pa)) and the cathode volume ``V`` (m^3). Defaults: ``c`` is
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
        for name, (low, high, unit) in CATHODE_RANGES.items():
            value = getattr(self, name)
            kind = Integral if name == "n_cells" else Real
            if isinstance(value, bool) or not isinstance(value, kind) or not low <= value <= high:
                whole = "a whole number" if name == "n_cells" else "a number"
                raise ModelError(f"CathodeModel.{name} = {value!r} must be {whole} from {low:g} to {high:g} "
                                 f"{unit}".rstrip())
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

    # --- the cathode as one instance of the general grey-box API -------------------------------------------
    def __getstate__(self) -> dict[str, object]:
        """Pickle the fields only: the cached :attr:`greybox` holds local functions (process pools, caches)."""
        state = dict(self.__dict__)
        state.pop("greybox", None)
        return state

    @cached_property
    def greybox(self) -> GreyBoxModel:
        """The cathode as a :class:`~doe_mpc_cvx.models.greybox.GreyBoxModel` in ``theta = (c, V)``, with the analytic
        partial derivatives of the model (``check_derivatives`` verifies them against finite differences)."""
        k, rt_m = self.k, GAS_CONSTANT * self.T / MOLAR_MASS_AIR

        def matrices(th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            c, v = th
            g = rt_m / v
            return np.array([[-c * g]]), np.array([[k]]), np.array([[g]])

        def operating_point(th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            c, v = th
            y0 = self.p_atm + k * self.u0 / c
            return np.array([y0 * v / rt_m]), np.array([y0])

        def derivatives(th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
            c, v = th
            g = rt_m / v
            d_a = np.array([[[-g]], [[c * g / v]]])
            d_c = np.array([[[0.0]], [[-g / v]]])
            d_y0 = np.array([[-k * self.u0 / c**2], [0.0]])
            return d_a, np.zeros((2, 1, 1)), d_c, d_y0

        info = ModelInfo(input_names=("I",), output_names=("p_ca",), input_units=(CATHODE_CURRENT_UNIT,),
                         output_units=("kPa",), output_scale=(1000.0,), limits=CATHODE_LIMITS,
                         sample_time_s=CATHODE_SAMPLE_TIME_S)
        return GreyBoxModel.linear(matrices, {"c": self.c, "V": self.V}, n_inputs=1,
                                   operating_point=operating_point, u0=self.u0, derivatives=derivatives, info=info)

    # --- LinearGreyBoxModel (delegated to the general model) ---------------------------------------------------
    @property
    def param_names(self) -> tuple[str, ...]:
        return self.greybox.param_names

    def parameter(self, name: str) -> float:
        self._check_param(name)
        return self.greybox.parameter(name)

    def state_space(self) -> StateSpace:
        """``A_c = -c g``, ``b_c = k``, ``c_m = g`` (eq. 3, exact: the model is affine)."""
        return self.greybox.state_space()

    def state_space_derivative(self, name: str) -> StateSpace:
        """``A_c,c = -g``, ``A_c,V = c g / V``, ``c_m,c = 0``, ``c_m,V = -g / V``, ``b_c,theta = 0``."""
        self._check_param(name)
        return self.greybox.state_space_derivative(name)

    def operating_point(self) -> OperatingPoint:
        """``y0 = p_atm + k u0 / c`` and ``x0 = y0 V M_air / (R T)``."""
        return self.greybox.operating_point()

    def operating_point_sensitivity(self, name: str) -> np.ndarray:
        """``psi_0 = dy0/dtheta``: ``-k u0 / c**2`` for ``c``, ``0`` for ``V``."""
        self._check_param(name)
        return self.greybox.operating_point_sensitivity(name)

    @property
    def info(self) -> ModelInfo:
        """Names, units (kPa inside the QP), output scale and the bench's limits."""
        return self.greybox.info

    @property
    def output_scale(self) -> np.ndarray:
        """Pressure in kPa inside the QP."""
        return self.greybox.output_scale

    def default_limits(self) -> Limits:
        """The paper's bench limits (eq. 23 in absolute units)."""
        return self.greybox.default_limits()

    def with_parameters(self, **values: float) -> Self:
        """A copy with some fields replaced, e.g. a plant whose true ``V`` differs from the guess."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ModelError(f"CathodeModel has no field {unknown[0]!r}; fields are {sorted(known)}")
        copy = dataclasses.replace(self, **values)
        if "greybox" in self.__dict__ and set(values) <= set(self.param_names):
            # only c and V change: the grey-box model re-parametrised (the same functions of theta, the same
            # numbers) instead of built again, as an identification does at every evaluation
            copy.__dict__["greybox"] = self.greybox.with_parameters(c=copy.c, V=copy.V)
        return copy

    def _check_param(self, name: str) -> None:
        if name not in self.param_names:
            raise ModelError(f"unknown parameter {name!r}: the cathode's identifiable parameters are c and V")
