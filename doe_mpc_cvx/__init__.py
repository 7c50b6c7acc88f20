"""doe_mpc_cvx: an optimal-design-of-experiments MPC as one convex QP per step, built on cvxpy.

Implements Du, Kofler, Ritzberger, Jakubek, Hametner, *Optimal Design of Experiments Model Predictive Controller*
(IFAC 2023); the method and the errata of its printed equations are in docs/method.md.
"""

from .control.closed_loop import (
    ClosedLoopResult,
    InputStep,
    applied_current,
    benchmark_reference,
    output_response,
    run_closed_loop,
)
from .control.controller import CRITERIA, DoeMpc, MpcStep, QpData, RMinFactor, criterion_weight
from .control.estimator import KalmanFilter
from .control.session import ExperimentSession
from .control.tuning import InformationWeight, information_weight_for_rmse
from .errors import (
    ConfigError,
    ControllerError,
    DoeMpcError,
    ExecutorError,
    HessianNotPositiveDefiniteError,
    IllConditionedHessianWarning,
    IllConditionedQpError,
    ModelError,
    NotDppError,
    SignalError,
)
from .maths.sensitivity import (
    AugmentedModel,
    DiscreteSensitivityModel,
    Predictions,
    condense,
    discretise,
    fisher_information,
    output_sensitivities,
)
from .maths.signals import polarization_curve, random_steps, staircase
from .models import CATHODE_LIMITS, CathodeModel, Limits, LinearGreyBoxModel, OperatingPoint, StateSpace
from .models.greybox import DerivativeCheck, GreyBoxModel, ModelInfo, check_derivatives
from .models.quadtank import quadruple_tank
from .version import __version__ as __version__

__all__ = [
    "CATHODE_LIMITS",
    "CRITERIA",
    "AugmentedModel",
    "CathodeModel",
    "ClosedLoopResult",
    "ConfigError",
    "ControllerError",
    "DerivativeCheck",
    "DiscreteSensitivityModel",
    "DoeMpc",
    "DoeMpcError",
    "ExecutorError",
    "ExperimentSession",
    "GreyBoxModel",
    "HessianNotPositiveDefiniteError",
    "IllConditionedHessianWarning",
    "IllConditionedQpError",
    "InformationWeight",
    "InputStep",
    "KalmanFilter",
    "Limits",
    "LinearGreyBoxModel",
    "ModelError",
    "ModelInfo",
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
    "check_derivatives",
    "condense",
    "criterion_weight",
    "discretise",
    "fisher_information",
    "information_weight_for_rmse",
    "output_response",
    "output_sensitivities",
    "polarization_curve",
    "quadruple_tank",
    "random_steps",
    "run_closed_loop",
    "staircase",
]
