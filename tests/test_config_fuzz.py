"""Config fuzzing: random mutations of the shipped study files end in a valid study or a one-line error.

Every mutation goes through the same loader the command line uses (``studies.load``); a sample of them is run end
to end through ``doe-mpc run`` on a short experiment. A Python exception other than the package's own
``DoeMpcError`` fails the test: that would be a traceback for a user's mistake.

The mutations are drawn by hypothesis, derandomized (the same examples at every run): 100 in ``make test``,
400 in ``make stress``.
"""

from __future__ import annotations

import copy
import functools
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from doe_mpc_cvx.cli import main
from doe_mpc_cvx.errors import DoeMpcError
from doe_mpc_cvx.studies.registry import load

SHIPPED = sorted(Path("experiments").glob("*.yaml"))
JUNK = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8), st.lists(st.integers(-3, 3), max_size=3), st.dictionaries(st.text(max_size=4), st.integers(),
                                                                                    max_size=2),
    st.sampled_from(["auto", "c", "V", "-1", "1e999", "nan", "CLARABEL", "daqp", "", "{", "null"]),
)


def _paths(tree: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path into a parsed YAML tree (mappings and lists)."""
    out = [prefix]
    if isinstance(tree, dict):
        for key, value in tree.items():
            out += _paths(value, (*prefix, key))
    elif isinstance(tree, list):
        for i, value in enumerate(tree):
            out += _paths(value, (*prefix, i))
    return out


def _mutate(tree: Any, path: tuple, action: str, junk: Any) -> Any:
    tree = copy.deepcopy(tree)
    if not path:
        return junk if action == "replace" else tree
    parent = tree
    for part in path[:-1]:
        parent = parent[part]
    leaf = path[-1]
    if action == "replace":
        parent[leaf] = junk
    elif action == "delete":
        del parent[leaf]
    elif action == "unknown_key" and isinstance(parent, dict):
        parent[f"{leaf}_typo"] = copy.deepcopy(parent[leaf])  # a shared object would be dumped as an alias
    elif action == "unknown_key":
        parent[leaf] = {"unexpected": junk}
    return tree


def _assert_user_error(exc: DoeMpcError, path: Path) -> None:
    text = str(exc)
    assert "\n" not in text, text
    assert str(path) in text, text


@functools.cache
def _parsed(source: Path) -> Any:
    """A shipped study file as parsed, read once (:func:`_mutate` changes a copy)."""
    return yaml.safe_load(source.read_text())


def check_mutation(tmp_path_factory, data) -> None:
    """One drawn mutation of a shipped study file loads or gives a one-line error naming the file."""
    source = data.draw(st.sampled_from(SHIPPED))
    tree = _parsed(source)
    path_in_tree = data.draw(st.sampled_from(_paths(tree)))
    action = data.draw(st.sampled_from(["replace", "delete", "unknown_key", "text"]))
    target = tmp_path_factory.mktemp("fuzz") / source.name
    if action == "text":  # damage the text itself: cut it, or drop one character
        text = source.read_text()
        cut = data.draw(st.integers(0, len(text) - 1))
        text = text[:cut] if data.draw(st.booleans()) else text[:cut] + text[cut + 1 :]
        target.write_text(text)
    else:
        target.write_text(yaml.safe_dump(_mutate(tree, path_in_tree, action, data.draw(JUNK))))
    try:
        load(target)
    except DoeMpcError as exc:
        _assert_user_error(exc, target)


FUZZ = {"deadline": None, "derandomize": True, "suppress_health_check": [HealthCheck.too_slow]}


@settings(max_examples=100, **FUZZ)
@given(data=st.data())
def test_mutated_study_files_load_or_give_one_line_errors(tmp_path_factory, data):
    check_mutation(tmp_path_factory, data)


@pytest.mark.stress
@settings(max_examples=400, **FUZZ)
@given(data=st.data())
def test_400_mutated_study_files_load_or_give_one_line_errors(tmp_path_factory, data):
    check_mutation(tmp_path_factory, data)


MUTATIONS_TO_RUN = [
    ("controller", "q_I", -1.0), ("controller", "horizon", 0), ("limits", "u_max", 40.0),
    ("benchmark", "high", 30.0), ("controller", "r", 1e-9), ("model", "V", 1e-7), ("plant", "c", 9e-7),
    ("disturbance", "amplitude", -500.0), ("controller", "sigma", 1e-6), ("limits", "y_max", 102000.0),
]


@pytest.mark.parametrize("section,key,value", MUTATIONS_TO_RUN)
def test_mutated_paper_study_runs_to_results_or_a_one_line_error(tmp_path, capsys, section, key, value):
    tree = yaml.safe_load(Path("experiments/paper.yaml").read_text())
    tree["n_steps"] = 40
    tree["controller"]["horizon"] = 10
    tree.pop("sweep", None)
    tree.setdefault(section, {})
    tree[section] = {**(tree[section] or {}), key: value}
    config = tmp_path / "paper.yaml"
    config.write_text(yaml.safe_dump(tree))
    code = main(["run", str(config), "--out", str(tmp_path / "out"), "--quiet", "--jobs", "1"])
    err = capsys.readouterr().err
    if code == 2:
        assert err.count("\n") == 1 and err.startswith("error: "), err
    else:  # 1: some points were refused, each distinct reason listed once
        assert code in (0, 1) and all(line.startswith("error: paper: ") for line in err.splitlines()), err
        assert (tmp_path / "out" / "paper" / "summary.csv").is_file()
