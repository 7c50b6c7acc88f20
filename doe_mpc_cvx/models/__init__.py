"""Layer 1, the models: the base types and the protocol (:mod:`.base`), the grey-box API (:mod:`.greybox`), the
cathode (:mod:`.cathode`) and the quadruple tank (:mod:`.quadtank`)."""

from .base import Limits, LinearGreyBoxModel, OperatingPoint, StateSpace
from .cathode import CATHODE_LIMITS, CATHODE_SAMPLE_TIME_S, CathodeModel
from .greybox import DerivativeCheck, GreyBoxModel, ModelInfo, NonlinearModel, check_derivatives
from .quadtank import QUADTANK_LIMITS, quadruple_tank

__all__ = [
    "CATHODE_LIMITS",
    "CATHODE_SAMPLE_TIME_S",
    "QUADTANK_LIMITS",
    "CathodeModel",
    "DerivativeCheck",
    "GreyBoxModel",
    "Limits",
    "LinearGreyBoxModel",
    "ModelInfo",
    "NonlinearModel",
    "OperatingPoint",
    "StateSpace",
    "check_derivatives",
    "quadruple_tank",
]
