"""The status of one controller step: a kind from a fixed set, plus a free-text detail.

A step's status is written as text (``str(status)``: ``kind`` or ``kind: detail``) in the closed-loop result, its
timeseries CSV and the study cache; :meth:`StepStatus.parse` reads it back. A step counts as solved when its kind is
``optimal`` or ``optimal_inaccurate``; every other kind is a counted failure after which the fallback move was
applied.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

__all__ = ["SOLVED_KINDS", "STATUS_KINDS", "StatusKind", "StepStatus"]

#: What ended a step: the solver statuses cvxpy reports (and DAQP's exit flags mapped onto them), ``invalid_data``
#: (a Parameter value made the QP data infinite or NaN) and ``limit_violation`` (the solver's plan broke a hard
#: limit, :mod:`~doe_mpc_cvx.control.safety`).
StatusKind = Literal["optimal", "optimal_inaccurate", "infeasible", "infeasible_inaccurate", "unbounded",
                     "unbounded_inaccurate", "user_limit", "solver_error", "invalid_data", "limit_violation"]
STATUS_KINDS: tuple[str, ...] = get_args(StatusKind)
#: The kinds of a solved step (its plan is applied).
SOLVED_KINDS: tuple[str, ...] = ("optimal", "optimal_inaccurate")


@dataclass(frozen=True)
class StepStatus:
    """A step's status: ``kind`` (:data:`StatusKind`) and ``detail`` (why, in words; may be empty)."""

    kind: StatusKind
    detail: str = ""

    @property
    def ok(self) -> bool:
        """The step was solved (its plan is applied)."""
        return self.kind in SOLVED_KINDS

    def __str__(self) -> str:
        return f"{self.kind}: {self.detail}" if self.detail else self.kind

    @classmethod
    def parse(cls, text: str) -> StepStatus:
        """The status a text (``str(status)``) stands for; a text of no known kind is a ``solver_error`` whose
        detail is the text."""
        kind, _, detail = text.partition(": ")
        if kind in STATUS_KINDS:
            return cls(kind, detail)  # type: ignore[arg-type]
        return cls("solver_error", text)
