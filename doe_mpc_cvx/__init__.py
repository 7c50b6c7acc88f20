"""doe_mpc_cvx: an optimal-design-of-experiments MPC as one convex QP per step, built on cvxpy.

Implements Du, Kofler, Ritzberger, Jakubek, Hametner, *Optimal Design of Experiments Model Predictive Controller*
(IFAC 2023); the method and the errata of its printed equations are in docs/method.md.

Every public name is importable from here (``from doe_mpc_cvx import DoeMpc``); its module is imported on first use
(PEP 562 ``__getattr__``), so ``import doe_mpc_cvx`` loads neither cvxpy nor scipy's optimisers until a name that
needs them is used.
"""

from __future__ import annotations

import importlib
from typing import Any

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
from .version import __version__ as __version__

#: The module of each public name that is imported on first use.
_LAZY: dict[str, tuple[str, ...]] = {
    ".analysis.ceiling": ("InformationCeiling", "information_ceiling"),
    ".analysis.identify": ("Fit", "MonteCarloResult", "fit_output_error", "monte_carlo"),
    ".analysis.offline": ("OfflineDesign", "interpolate_front", "offline_front", "offline_optimum", "pareto_envelope",
                          "triangle_wave"),
    ".control.closed_loop": ("ClosedLoopResult", "InputStep", "applied_current", "benchmark_reference",
                             "output_response", "run_closed_loop"),
    ".control.controller": ("CRITERIA", "DoeMpc", "MpcStep", "QpData", "RMinFactor", "criterion_weight"),
    ".control.estimator": ("ExtendedKalmanFilter", "KalmanFilter", "filter_for"),
    ".control.session": ("ExperimentSession",),
    ".control.settings": ("ControllerSettings",),
    ".control.status": ("StepStatus",),
    ".control.tuning": ("InformationWeight", "information_weight_for_rmse", "information_weights_for_rmse"),
    ".maths.excitation": ("aprbs", "chirp", "limit_violation", "multisine", "prbs", "rate_limit"),
    ".maths.sensitivity": ("AugmentedModel", "DiscreteSensitivityModel", "Predictions", "condense", "discretise",
                           "fisher_information", "output_sensitivities"),
    ".maths.signals": ("polarization_curve", "random_steps", "staircase"),
    ".models": ("CATHODE_LIMITS", "CathodeModel", "Limits", "LinearGreyBoxModel", "OperatingPoint", "StateSpace"),
    ".models.greybox": ("DerivativeCheck", "GreyBoxModel", "ModelInfo", "check_derivatives"),
    ".models.quadtank": ("quadruple_tank",),
    ".models.registry": ("register_model",),
    ".studies.bench": ("SimulatedBench",),
}
_MODULE_OF = {name: module for module, names in _LAZY.items() for name in names}


def __getattr__(name: str) -> Any:
    """A public name's value, its module imported on first use (then kept as a module attribute)."""
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_MODULE_OF})


__all__ = [
    "CATHODE_LIMITS",
    "CRITERIA",
    "AugmentedModel",
    "CathodeModel",
    "ClosedLoopResult",
    "ConfigError",
    "ControllerError",
    "ControllerSettings",
    "DerivativeCheck",
    "DiscreteSensitivityModel",
    "DoeMpc",
    "DoeMpcError",
    "ExecutorError",
    "ExperimentSession",
    "ExtendedKalmanFilter",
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
    "SimulatedBench",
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
    "filter_for",
    "fisher_information",
    "fit_output_error",
    "information_ceiling",
    "information_weight_for_rmse",
    "information_weights_for_rmse",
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
    "register_model",
    "run_closed_loop",
    "staircase",
    "triangle_wave",
]
