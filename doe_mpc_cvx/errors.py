"""Typed exceptions of doe_mpc_cvx.

Every message says what is wrong and what to change, so that the command line can print it as one line
without a traceback.
"""

from __future__ import annotations


class DoeMpcError(Exception):
    """Base class of every error the package raises on purpose."""


class ModelError(DoeMpcError, ValueError):
    """A model parameter or operating point is not physical (for example a negative volume)."""


class ControllerError(DoeMpcError, ValueError):
    """The controller cannot be built as asked (weights, horizon, limits, penalty ``r``)."""


class HessianNotPositiveDefiniteError(ControllerError):
    """The folded QP Hessian ``Phi' Q Phi + r I`` (paper eq. 21) is not positive definite for the chosen ``r``."""

    def __init__(self, r: float, r_min: float) -> None:
        self.r = r
        self.r_min = r_min
        super().__init__(
            f"input-increment penalty r = {r:.6g} makes the QP Hessian indefinite: r must exceed "
            f"r_min = {r_min:.6g}; set r above it or use r: auto"
        )


class NotDppError(ControllerError):
    """The cvxpy problem is not DPP, so it would be recompiled at every step."""


class SignalError(DoeMpcError, ValueError):
    """An input, reference or disturbance signal is malformed (wrong length, NaN, outside its limits)."""


class ConfigError(DoeMpcError):
    """A study configuration is invalid; the message names the file, the key path, the value and what is allowed."""


class ExecutorError(DoeMpcError):
    """The executor of a study cannot run as asked (missing optional extra, unreachable Dask scheduler)."""


class OutputPathError(DoeMpcError):
    """A study's results cannot be written where asked: ``--out`` is a file or cannot be created, the study name
    is not a plain folder name, or a folder inside the study folder is a symbolic link."""


class CacheEntryError(DoeMpcError, ValueError):
    """A cache file is malformed, truncated, too large, not a regular file or inconsistent with its configuration.

    Raised while a cache entry is read; the caller discards the entry (with a :class:`CacheEntryWarning`) and
    computes it again, so a user never sees this exception.
    """


class CacheEntryWarning(UserWarning):
    """A cache entry was discarded (see :class:`CacheEntryError`) and is being computed again."""


class IllConditionedHessianWarning(UserWarning):
    """The QP Hessian's condition number exceeds :data:`~doe_mpc_cvx.control.controller.HESSIAN_COND_WARN`: moves may be
    inaccurate."""

    def __init__(self, cond: float, threshold: float, r: float, r_min: float) -> None:
        self.cond = cond
        super().__init__(
            f"QP Hessian condition number {cond:.3g} exceeds {threshold:.0e}, so its positive-definiteness margin and "
            f"the solver's moves may be inaccurate: raise r further above r_min = {r_min:.6g} (now r - r_min = "
            f"{r - r_min:.3g}; r: auto gives cond about 1e3-1e5) or rescale the outputs (y_scale) and weights so "
            "that the tracking and information terms are of order one"
        )


class IllConditionedQpError(ControllerError):
    """The QP's curvatures span more decades than double precision can solve
    (:data:`~doe_mpc_cvx.control.controller.QP_COND_MAX`)."""

    def __init__(self, condition: float, limit: float, q_I: float, r: float, rho: float, lam_max: float,
                 lam_min: float, info: float = 0.0) -> None:
        self.condition = condition
        slack = rho * 1e-6
        if info > max(lam_max, slack):  # the tangent's information term (a linear term of this curvature)
            advice = (f"lower q_I (now {q_I:.6g}): under convexify='tangent' the information term enters the QP's "
                      f"linear term with the curvature q_I |Phi_I|^2 = {info:.3g}, which must stay below "
                      f"{limit * min(lam_min, slack):.3g}")
        elif lam_min >= slack:  # the Hessian is large next to the slacks' curvature
            advice = (f"lower q_I (now {q_I:.6g}) or r (now {r:.6g}) so that the Hessian's largest eigenvalue stays "
                      f"below {limit * slack:.3g}, or raise slack_penalty")
        elif lam_max <= slack:  # the Hessian is tiny next to the slacks' curvature
            advice = (f"raise q_R or r (now {r:.6g}) so that the Hessian's smallest eigenvalue exceeds "
                      f"{slack / limit:.3g}, lower slack_penalty, or check y_scale (output units per QP unit) and dt")
        else:  # the Hessian alone spans the ratio
            advice = (f"raise r (now {r:.6g}) so that the Hessian's smallest eigenvalue exceeds {lam_max / limit:.3g}, "
                      f"or lower q_I (now {q_I:.6g})")
        super().__init__(
            f"the QP is numerically meaningless: its curvatures (Hessian {lam_min:.3g} to {lam_max:.3g}, output "
            f"slacks {rho:.3g} x 1e-6) span a ratio of {condition:.3g} > {limit:.0e}, where solvers return noise; "
            + advice
        )
