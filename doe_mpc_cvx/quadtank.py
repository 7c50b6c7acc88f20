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
API (:meth:`~doe_mpc_cvx.greybox.GreyBoxModel.nonlinear`): no derivative is written by hand.
"""

from __future__ import annotations

import numpy as np

from .greybox import GreyBoxModel, ModelInfo
from .models import Limits

GRAVITY = 981.0  # cm/s^2
AREAS = (28.0, 32.0, 28.0, 32.0)  # tank cross sections A1..A4, cm^2
PUMP_GAINS = (3.33, 3.35)  # k1, k2, cm^3/(V s)
NOMINAL = {"a1": 0.071, "a2": 0.057, "a3": 0.071, "a4": 0.057, "gamma1": 0.70, "gamma2": 0.60}

#: Bench limits: pump voltages 0.5-6 V (the upper tanks never run dry), 0.1 V/s slew rate, lower levels 4-19 cm
#: (the tanks are 20 cm high).
QUADTANK_LIMITS = Limits(u_min=0.5, u_max=6.0, du_dt_max=0.1, y_min=4.0, y_max=19.0)


def _dynamics(h: np.ndarray, v: np.ndarray, th: np.ndarray) -> np.ndarray:
    a1, a2, a3, a4, g1, g2 = th
    q = np.sqrt(2.0 * GRAVITY * h)  # Torricelli outflow velocity per tank, cm/s
    big_a1, big_a2, big_a3, big_a4 = AREAS
    k1, k2 = PUMP_GAINS
    return np.array([
        (-a1 * q[0] + a3 * q[2] + g1 * k1 * v[0]) / big_a1,
        (-a2 * q[1] + a4 * q[3] + g2 * k2 * v[1]) / big_a2,
        (-a3 * q[2] + (1.0 - g2) * k2 * v[1]) / big_a3,
        (-a4 * q[3] + (1.0 - g1) * k1 * v[0]) / big_a4,
    ])


def _levels(h: np.ndarray, th: np.ndarray) -> np.ndarray:
    return h[:2]


def quadruple_tank(
    theta: dict[str, float] | None = None, v0: tuple[float, float] = (3.0, 3.0), limits: Limits = QUADTANK_LIMITS,
) -> GreyBoxModel:
    """The quadruple-tank process at the steady state of pump voltages ``v0``, parameters ``theta`` (by name).

    Outputs ``h1, h2`` in cm (QP unit 1 cm); inputs ``v1, v2`` in V; sample time for studies 1 s.
    """
    values = {**NOMINAL, **(theta or {})}
    info = ModelInfo(input_names=("v1", "v2"), output_names=("h1", "h2"), input_units=("V", "V"),
                     output_units=("cm", "cm"), output_scale=(1.0, 1.0), limits=limits)
    return GreyBoxModel.nonlinear(_dynamics, _levels, values, u0=v0, x0=(12.0, 12.0, 2.0, 1.5), info=info,
                                  substeps=4)
