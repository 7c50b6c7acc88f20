"""doe_mpc_cvx: an optimal-design-of-experiments MPC as one convex QP per step, built on cvxpy.

Implements Du, Kofler, Ritzberger, Jakubek, Hametner, *Optimal Design of Experiments Model Predictive Controller*
(IFAC 2023); the method and the errata of its printed equations are in docs/method.md.
"""

from .analysis.ceiling import InformationCeiling, information_ceiling
from .analysis.identify import Fit, MonteCarloResult, fit_output_error, monte_carlo
from .analysis.offline import (
    OfflineDesign,
    interpolate_front,
    offline_front,
    offline_optimum,
    pareto_envelope,
    triangle_wave,
)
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
from .control.status import StepStatus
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
from .maths.excitation import aprbs, chirp, limit_violation, multisine, prbs, rate_limit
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
    "Fit",
    "GreyBoxModel",
    "HessianNotPositiveDefiniteError",
    "IllConditionedHessianWarning",
    "IllConditionedQpError",
    "InformationCeiling",
    "InformationWeight",
    "InputStep",
    "KalmanFilter",
    "Limits",
    "LinearGreyBoxModel",
    "ModelError",
    "ModelInfo",
    "MonteCarloResult",
    "MpcStep",
    "NotDppError",
    "OfflineDesign",
    "OperatingPoint",
    "Predictions",
    "QpData",
    "RMinFactor",
    "SignalError",
    "StateSpace",
    "StepStatus",
    "applied_current",
    "aprbs",
    "benchmark_reference",
    "check_derivatives",
    "chirp",
    "condense",
    "criterion_weight",
    "discretise",
    "fisher_information",
    "fit_output_error",
    "information_ceiling",
    "information_weight_for_rmse",
    "interpolate_front",
    "limit_violation",
    "monte_carlo",
    "multisine",
    "offline_front",
    "offline_optimum",
    "output_response",
    "output_sensitivities",
    "pareto_envelope",
    "polarization_curve",
    "prbs",
    "quadruple_tank",
    "random_steps",
    "rate_limit",
    "run_closed_loop",
    "staircase",
    "triangle_wave",
]
