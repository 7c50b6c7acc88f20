"""doe_mpc_cvx: an optimal-design-of-experiments MPC as one convex QP per step, built on cvxpy.

Implements Du, Kofler, Ritzberger, Jakubek, Hametner, *Optimal Design of Experiments Model Predictive Controller*
(IFAC 2023), with the errata and defaults of DESIGN.md.
"""

from .errors import (
    ConfigError,
    ControllerError,
    DoeMpcError,
    ExecutorError,
    HessianNotPositiveDefiniteError,
    ModelError,
    NotDppError,
    SignalError,
)
from .models import CathodeModel, LinearGreyBoxModel, OperatingPoint, StateSpace
from .mpc import DoeMpc, Limits, MpcStep, QpData, RMinFactor
from .sensitivity import AugmentedModel, DiscreteSensitivityModel, Predictions, condense, discretise, fisher_information
from .signals import polarization_curve, staircase
from .simulate import (
    ClosedLoopResult,
    InputStep,
    applied_current,
    benchmark_reference,
    output_response,
    run_closed_loop,
)

__all__ = [
    "AugmentedModel",
    "CathodeModel",
    "ClosedLoopResult",
    "ConfigError",
    "ControllerError",
    "DiscreteSensitivityModel",
    "DoeMpc",
    "DoeMpcError",
    "ExecutorError",
    "HessianNotPositiveDefiniteError",
    "InputStep",
    "Limits",
    "LinearGreyBoxModel",
    "ModelError",
    "MpcStep",
    "NotDppError",
    "OperatingPoint",
    "Predictions",
    "QpData",
    "RMinFactor",
    "SignalError",
    "StateSpace",
    "applied_current",
    "benchmark_reference",
    "condense",
    "discretise",
    "fisher_information",
    "output_response",
    "polarization_curve",
    "run_closed_loop",
    "staircase",
]
__version__ = "0.1.0"
