"""Study kinds, chosen by a study file's top-level ``kind:`` key (default ``doe``).

Each kind says how to validate a parsed file, how to check it without running, and how to run it. Adding a kind
is one entry of :data:`STUDY_KINDS`; the command line dispatches through this table.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .config import study_from_dict
from .multi import check_multi_study, parse_multi_study, run_multi_study
from .pareto import check_pareto_study, parse_pareto_study, run_pareto_study
from .runner import RunOptions, StudyReport, check_study, run_study
from .studyfile import read_yaml
from .validation import check_validation, run_validation, validation_from_dict


@dataclass(frozen=True)
class StudyKind:
    """How one kind of study is validated (``parse``), checked without running (``check``) and run (``run``).

    ``parse(raw, path)`` returns a study object with a ``study`` attribute (its name, the results folder);
    ``check(study)`` builds what ``run`` would build without running it and returns one message per distinct
    problem (the command line puts the file's path in front where missing); ``run(study, options)`` writes the
    results.
    """

    parse: Callable[[dict[str, Any], Path], Any]
    check: Callable[[Any], list[str]]
    run: Callable[[Any, RunOptions], StudyReport]


STUDY_KINDS: dict[str, StudyKind] = {
    "doe": StudyKind(study_from_dict, check_study, run_study),
    "multi": StudyKind(parse_multi_study, check_multi_study, run_multi_study),
    "validation": StudyKind(validation_from_dict, check_validation, run_validation),
    "pareto": StudyKind(parse_pareto_study, check_pareto_study, run_pareto_study),
}


def load(path: str | Path) -> tuple[StudyKind, Any]:
    """Read a study file and validate it with the parser of its ``kind``."""
    path = Path(path)
    raw = read_yaml(path)
    name = raw.get("kind", "doe")
    kind = STUDY_KINDS.get(name) if isinstance(name, str) else None
    if kind is None:
        raise ConfigError(f"{path}: kind = {name!r}: unknown study kind; use one of {', '.join(STUDY_KINDS)}")
    return kind, kind.parse(raw, path)
