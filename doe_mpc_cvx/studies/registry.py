"""Study kinds, chosen by a study file's top-level ``kind:`` key (default ``doe``).

Each kind says how to validate a parsed file, how to check it without running, and how to run it. Adding a kind
is one entry of :data:`STUDY_KINDS`; the command line dispatches through this table.

Only the kinds' schemas are imported here (no controller, solver, table or plotting module): the module that checks
and runs a kind is imported when a study of that kind is checked or run, so that ``doe-mpc validate`` refuses a
mistaken file before it loads cvxpy.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ConfigError
from .bench_config import with_bench
from .config import study_from_dict
from .multi_config import parse_multi_study
from .pareto_config import parse_pareto_study
from .studyfile import read_yaml
from .validation_config import validation_from_dict

if TYPE_CHECKING:
    import pandas as pd

    from .runner import RunOptions, StudyReport


def _doe_columns(table: pd.DataFrame) -> list[str]:
    from .experiment import MODEL_SUMMARY_COLUMNS, SUMMARY_COLUMNS  # lazy: builds controllers; `show` only

    first = [c for c in table.columns if c not in {*SUMMARY_COLUMNS, *MODEL_SUMMARY_COLUMNS}]  # the sweep keys
    return [*dict.fromkeys(["run_id", *first, *(c for c in DOE_SHOW_COLUMNS if c in table)])]


def _validation_columns(table: pd.DataFrame) -> list[str]:
    """The cathode's :data:`VALIDATION_SHOW_COLUMNS`, or the same kinds of columns of another model's table (named
    by its parameters and outputs)."""
    if all(c in table for c in VALIDATION_SHOW_COLUMNS):
        return list(VALIDATION_SHOW_COLUMNS)
    shown = re.compile(r"design|plant|(fisher_gain|std_error)_.+_pct|achieved_over_ceiling_.+|std_over_crb_.+|"
                       r"std_.+_vs_benchmark|tracking_rmse_.+|limit_violation")
    return [c for c in table if shown.fullmatch(c)]


def _fixed(columns: tuple[str, ...]) -> Callable[[pd.DataFrame], list[str]]:
    def chosen(table: pd.DataFrame) -> list[str]:
        return [c for c in columns if c in table]
    return chosen


DOE_SHOW_COLUMNS = ("param", "disturbance", "q_I", "r", "r_min", "fisher_gain_pct", "tracking_rmse_kpa",
                    "tracking_rmse", "max_slack_kpa", "max_slack", "solver_failures", "error", "warning")
MULTI_SHOW_COLUMNS = ("run", "criterion", "params", "q_I", "r", "logdet", "logdet_gain_vs_benchmark", "lambda_min",
                      "tracking_rmse", "outputs_within_limits", "solver_failures", "error")
VALIDATION_SHOW_COLUMNS = ("design", "plant", "fisher_gain_c_pct", "achieved_over_ceiling_c", "fisher_gain_V_pct",
                           "achieved_over_ceiling_V", "std_over_crb_c", "std_over_crb_V", "std_V_vs_polarization",
                           "tracking_rmse_kpa", "limit_violation_a")
PARETO_SHOW_COLUMNS = ("run_id", "method", "disturbance", "q_I", "r", "tracking_rmse_kpa", "tracking_rmse",
                       "fisher_gain_pct", "max_slack_kpa", "max_slack", "solver_failures", "start", "error")


@dataclass(frozen=True)
class StudyKind:
    """How one kind of study is validated (``parse``), checked without running (``check``), run (``run``) and
    shown (``show_columns``).

    ``parse(raw, path)`` returns a study object with a ``study`` attribute (its name, the results folder);
    ``check(study)`` builds what ``run`` would build without running it and returns one message per distinct
    problem (the command line puts the file's path in front where missing); ``run(study, options)`` writes the
    results, among them ``summary.csv``; ``show_columns(table)`` chooses the columns of that table that
    ``doe-mpc show`` prints, and ``marker`` is a column only this kind's summary has (how ``show`` tells a
    results folder's kind). ``check`` and ``run`` are the functions ``checker`` and ``runner`` of ``module``
    (imported on first use).
    """

    parse: Callable[[dict[str, Any], Path], Any]
    module: str
    checker: str
    runner: str
    show_columns: Callable[[pd.DataFrame], list[str]]
    marker: str

    def check(self, study: Any) -> list[str]:
        return getattr(importlib.import_module(self.module), self.checker)(study)

    def run(self, study: Any, options: RunOptions) -> StudyReport:
        return getattr(importlib.import_module(self.module), self.runner)(study, options)


_STUDIES = "doe_mpc_cvx.studies"
STUDY_KINDS: dict[str, StudyKind] = {
    "doe": StudyKind(with_bench(study_from_dict), f"{_STUDIES}.runner", "check_study", "run_study", _doe_columns,
                     "hessian_min_eig"),
    "multi": StudyKind(parse_multi_study, f"{_STUDIES}.multi", "check_multi_study", "run_multi_study",
                       _fixed(MULTI_SHOW_COLUMNS), "criterion"),
    "validation": StudyKind(validation_from_dict, f"{_STUDIES}.validation", "check_validation", "run_validation",
                            _validation_columns, "fits_failed"),
    "pareto": StudyKind(parse_pareto_study, f"{_STUDIES}.pareto", "check_pareto_study", "run_pareto_study",
                        _fixed(PARETO_SHOW_COLUMNS), "method"),
}


def show_table(table: pd.DataFrame, path: Path | str, kind: StudyKind | None = None) -> str:
    """The columns of a summary table that ``doe-mpc show`` prints, as text (numbers to four digits); ``kind``
    default: the kind whose summary ``table`` is (by its :attr:`StudyKind.marker` column)."""
    import pandas as pd  # lazy: half a second of import, only for `show`

    kind = kind or next((kind for kind in STUDY_KINDS.values() if kind.marker in table), None)
    if kind is None:
        raise ConfigError(f"{path}: not the summary table of a study kind ({', '.join(STUDY_KINDS)})")
    with pd.option_context("display.width", 200, "display.max_columns", None, "display.max_colwidth", 60):
        return table[kind.show_columns(table)].to_string(index=False, na_rep="", float_format=lambda v: f"{v:.4g}")


def load(path: str | Path) -> tuple[StudyKind, Any]:
    """Read a study file and validate it with the parser of its ``kind``."""
    path = Path(path)
    raw = read_yaml(path)
    name = raw.get("kind", "doe")
    kind = STUDY_KINDS.get(name) if isinstance(name, str) else None
    if kind is None:
        raise ConfigError(f"{path}: kind = {name!r}: unknown study kind; use one of {', '.join(STUDY_KINDS)}")
    return kind, kind.parse(raw, path)
