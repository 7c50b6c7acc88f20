"""The schema of a Pareto study file (``kind: pareto``), checked before anything is built.

Imports no controller, solver or plotting module, so that ``doe-mpc validate`` refuses a mistaken file at once;
the study itself is :mod:`~doe_mpc_cvx.studies.pareto`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import ValidationError

from .bounds import integer, number
from .config import StudyName, one_line_error
from .schema import _Strict

if TYPE_CHECKING:
    from .pareto import ParetoPoint


#: Bump when a point's numbers would change for the same configuration (invalidates ``cache/``).
PARETO_CACHE_VERSION = 1
FRONT_COLUMNS = ("param", "method", "disturbance", "q_I", "r", "tracking_rmse_kpa", "fisher_gain_pct", "fisher",
                 "fisher_benchmark", "max_slack_kpa", "solver_failures", "start", "iterations", "error")
Weight = number(0.0, 1e9)
Penalty = number(0.0, 1e12, "per A^2")


class StepDisturbance(_Strict):
    """An input step of ``amplitude`` (A) from ``t`` (s) on."""

    t: number(0.0, 1e5, "s") = 70.0
    amplitude: number(-350.0, 350.0, "A") = -50.0


class FrontGrid(_Strict):
    """The weights of one parameter's fronts: ``q_I`` of the fold; ``q_I x r`` (r absolute) of the tangent methods
    and the offline optimum."""

    fold_q_I: tuple[Weight, ...] = ()
    tangent_q_I: tuple[Weight, ...] = ()
    tangent_r: tuple[Penalty, ...] = ()
    multistart_q_I: tuple[Weight, ...] = ()
    multistart_r: tuple[Penalty, ...] = ()
    offline_q_I: tuple[Weight, ...] = ()
    offline_r: tuple[Penalty, ...] = (0.0,)


class OfflineChoice(_Strict):
    """Settings of the offline optimum: triangle-wave starts (reversals), tolerance and iteration cap per start."""

    reversals: tuple[integer(1, 100, "reversals"), ...] = (3, 4)
    tol: number(1e-12, 1.0, low_open=True) = 1e-6
    max_iter: integer(1, 1000, "iterations") = 60


class ParetoConfig(_Strict):
    """A validated ``kind: pareto`` study on the default cathode and its limits."""

    kind: Literal["pareto"]
    study: StudyName
    description: str = ""
    q_R: number(0.0, 1e6, "per kPa^2", low_open=True) = 1.0
    horizon: integer(1, 500, "samples") = 50
    reversal_starts: integer(1, 50, "starts") = 5
    disturbances: tuple[Literal["none"] | StepDisturbance, ...] = ("none",)
    fronts: dict[Literal["c", "V"], FrontGrid]
    offline: OfflineChoice = OfflineChoice()

    @property
    def runs(self) -> list[ParetoPoint]:
        """Every point of the study (:func:`~doe_mpc_cvx.studies.pareto.study_points`)."""
        from .pareto import study_points  # lazy: the points module builds controllers; not needed to parse a file

        return study_points(self)


def parse_pareto_study(raw: dict[str, Any], path: Path) -> ParetoConfig:
    """Validate a parsed ``kind: pareto`` study; raise :class:`ConfigError` with one line naming what to change."""
    try:
        return ParetoConfig.model_validate(raw)
    except ValidationError as exc:
        raise one_line_error(path, "", exc, ParetoConfig) from None
