"""The quadruple-tank process (Johansson, IEEE TCST 8(3), 2000) as a nonlinear grey-box model.

Two pumps (voltages ``v1, v2`` in V) fill four tanks; valve ratio ``gamma1`` of pump 1 goes to tank 1 and the rest
to tank 4, ``gamma2`` of pump 2 to tank 2 and the rest to tank 3; the upper tanks 3 and 4 drain into the lower tanks
1 and 2 (Torricelli outflows). The lower levels ``h1, h2`` (cm) are measured::

    dh1/dt = -a1/A1 sqrt(2 g h1) + a3/A1 sqrt(2 g h3) + gamma1 k1 v1 / A1
    dh2/dt = -a2/A2 sqrt(2 g h2) + a4/A2 sqrt(2 g h4) + gamma2 k2 v2 / A2
    dh3/dt = -a3/A3 sqrt(2 g h3) + (1 - gamma2) k2 v2 / A3
    dh4/dt = -a4/A4 sqrt(2 g h4) + (1 - gamma1) k1 v1 / A4

Unknown parameters: the outlet areas ``a1..a4`` (cm^2) and the valve ratios ``gamma1, gamma2``. Defaults are the
paper's minimum-phase operating point P-: ``A1 = A3 = 28``, ``A2 = A4 = 32`` cm^2, ``a1 = a3 = 0.071``,
``a2 = a4 = 0.057`` cm^2, ``k1 = 3.33``, ``k2 = 3.35`` cm^3/(V s), ``gamma1 = 0.70``, ``gamma2 = 0.60``,
``g = 981`` cm/s^2, ``v1 = v2 = 3`` V (levels about 12.3, 12.8, 1.6, 1.4 cm). The model uses only the general
API (:meth:`~doe_mpc_cvx.models.greybox.GreyBoxModel.nonlinear`, ``vectorized=True``): no derivative by hand.

At rest the equations solve upward from the upper tanks (:func:`steady_levels`): every parameter set with positive
areas and valve ratios in (0, 1) has one steady state, with positive levels. Newton refines it from the fixed guess
``(12, 12, 2, 1.5)`` cm (the nominal model's numbers), or, where that guess is too far off, from
:func:`steady_levels` itself.
"""

from __future__ import annotations

import functools

import numpy as np

from ..errors import ModelError
from .base import Limits
from .greybox import GreyBoxModel, ModelInfo

GRAVITY = 981.0  # cm/s^2
AREAS = (28.0, 32.0, 28.0, 32.0)  # tank cross sections A1..A4, cm^2
PUMP_GAINS = (3.33, 3.35)  # k1, k2, cm^3/(V s)
NOMINAL = {"a1": 0.071, "a2": 0.057, "a3": 0.071, "a4": 0.057, "gamma1": 0.70, "gamma2": 0.60}
#: The inputs: the two pump voltages.
N_INPUTS = 2
#: The pump voltages (V) of the operating point P-.
V0 = (3.0, 3.0)
#: Newton's first guess of the steady state (cm).
GUESS = (12.0, 12.0, 2.0, 1.5)
#: Height of the four tanks (cm): no steady level of the real process is above it.
TANK_HEIGHT_CM = 20.0

#: Bench limits: pump voltages 0.5-6 V (the upper tanks never run dry), 0.1 V/s slew rate, lower levels 4-19 cm
#: (the tanks are 20 cm high).
QUADTANK_LIMITS = Limits(u_min=0.5, u_max=6.0, du_dt_max=0.1, y_min=4.0, y_max=19.0)

_GAINS = np.array(PUMP_GAINS)


@functools.cache
def _constants(dtype: np.dtype, ndim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pump gains ``(k1, k2)``, the crossed gains ``(k2, k1)`` and the areas ``A1..A4`` in ``dtype``, shaped to
    broadcast along the rows of one point (``ndim`` 1) or of a batch (``ndim`` 2): numpy would cast them to the
    arguments' type at every call, to the same values."""
    shape = (-1,) + (1,) * (ndim - 1)
    constants = tuple(np.array(c, dtype=dtype).reshape(shape) for c in (PUMP_GAINS, PUMP_GAINS[::-1], AREAS))
    for c in constants:
        c.setflags(write=False)  # shared by every call
    return constants


def _dynamics(h: np.ndarray, v: np.ndarray, th: np.ndarray) -> np.ndarray:
    """The level rates (cm/s) at one point (1-D arguments) or at a batch of points (one per column).

    The rows are the tanks, pumps and parameters; the operations per point are those of the equations in the module
    docstring, in the same order (the lower tanks' two terms, then the pumps' share; each sum divided by its area).
    """
    gains, crossed_gains, _ = _constants(np.result_type(th, _GAINS), h.ndim)
    v = np.asarray(v, dtype=np.result_type(gains, v))
    # a_i sqrt(2 g h_i): Torricelli outflows, cm^3/s; an empty tank (a sample step may take a nearly dry upper tank
    # below 0) has none (where h > 0 it is h itself, so the complex step and every positive level are unchanged)
    outflow = th[:4] * np.sqrt(2.0 * GRAVITY * np.where(h.real > 0.0, h, 0.0))
    pumped = th[4:] * gains * v  # gamma1 k1 v1, gamma2 k2 v2: the pumps' flows to the lower tanks
    crossed = (1.0 - th[5:3:-1]) * crossed_gains * v[::-1]  # (1 - gamma2) k2 v2, (1 - gamma1) k1 v1
    rates = np.concatenate([outflow[2:] - outflow[:2] + pumped, crossed - outflow[2:]])
    return rates / _constants(np.result_type(rates, _GAINS), h.ndim)[2]


def _levels(h: np.ndarray, th: np.ndarray) -> np.ndarray:
    return h[:2]


def steady_levels(theta: dict[str, float], v0: tuple[float, float]) -> np.ndarray:
    """The four levels (cm) at which pump voltages ``v0`` hold the tanks still: each outflow ``a_i sqrt(2 g h_i)``
    equals the tank's inflow, the upper tanks' first (``(1 - gamma2) k2 v2``, ``(1 - gamma1) k1 v1``), then the lower
    tanks' (their pump's share plus the upper tank's outflow)."""
    a = np.array([theta[f"a{i}"] for i in range(1, 5)])
    gamma = np.array([theta["gamma1"], theta["gamma2"]])
    pumped = gamma * _GAINS * np.asarray(v0, dtype=float)
    upper_in = ((1.0 - gamma) * _GAINS * np.asarray(v0, dtype=float))[::-1]  # tank 3 from pump 2, tank 4 from pump 1
    lower_in = pumped + upper_in
    inflow = np.concatenate([lower_in, upper_in])
    return (inflow / a) ** 2 / (2.0 * GRAVITY)


def quadruple_tank(
    theta: dict[str, float] | None = None, v0: tuple[float, float] = V0, limits: Limits = QUADTANK_LIMITS,
) -> GreyBoxModel:
    """The quadruple-tank process at the steady state of pump voltages ``v0``, parameters ``theta`` (by name).

    Outputs ``h1, h2`` in cm (QP unit 1 cm); inputs ``v1, v2`` in V; sample time for studies 1 s.
    """
    values = {**NOMINAL, **(theta or {})}
    info = ModelInfo(input_names=("v1", "v2"), output_names=("h1", "h2"), input_units=("V", "V"),
                     output_units=("cm", "cm"), output_scale=(1.0, 1.0), limits=limits,
                     sample_time_s=1.0)

    def build(guess: tuple[float, ...] | np.ndarray) -> GreyBoxModel:
        return GreyBoxModel.nonlinear(_dynamics, _levels, values, u0=v0, x0=guess, info=info, substeps=4,
                                      vectorized=True)

    try:
        with np.errstate(invalid="ignore"):  # a Newton step past an empty tank takes a square root of h < 0
            return build(GUESS)
    except ModelError:  # Newton missed the steady state from the fixed guess: start at it (module docstring)
        return build(steady_levels(values, v0))
