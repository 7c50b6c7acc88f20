"""Every code block of README.md and docs/*.md runs as printed.

* A fenced ```python block is a complete program: it runs as ``__main__`` in a process of its own, with a
  temporary folder as working directory, single-threaded BLAS and the Agg backend of matplotlib, under a timeout,
  and must exit 0. The process is forked from an interpreter (``sys.executable``) that has imported the libraries
  and the package and run nothing else (tests/launcher.py): a block starts from an empty namespace and sees nothing
  another block did, only the imports are not paid once per block.
* A fenced ```yaml block that is a whole study file, i.e. a mapping with a top-level ``study:`` key (every study
  kind needs one; a fragment such as a single section or the keys of one run has none), is written to the temporary
  folder and checked with ``doe-mpc validate <file>`` in this process, with the temporary folder as working
  directory (``doe_mpc_cvx.cli.main``, the function ``python -m doe_mpc_cvx`` exits with; a ``--models`` file's
  registrations are undone afterwards), which must return 0 (it builds every point's controller). Other yaml
  blocks are fragments and are not run.
* Shell blocks (```sh) and unlabelled blocks are not run.

One test per block, its id ``<file>:<line of the opening fence>``.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)\s*$")
pytestmark = pytest.mark.xdist_group("launcher")  # one launcher per worker (conftest; make test: --dist loadgroup)
TIMEOUT_S = 120  # generous for a loaded 2-core machine; each block takes a few seconds when quiet
#: At least this many blocks of each language are collected, so that the test cannot pass by collecting nothing
#: (a renamed file, a changed fence). Raise it when blocks are added.
MIN_BLOCKS = {"python": 6, "yaml": 1}


def code_blocks(path: Path) -> list[tuple[str, int, str]]:
    """``(language, line of the opening fence, code)`` of every fenced block of a Markdown file."""
    blocks, language, start, lines = [], None, 0, []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        match = FENCE.match(line)
        if language is None and match is not None:
            language, start, lines = match.group(1), number, []
        elif language is not None and line.strip() == "```":
            blocks.append((language, start, "\n".join(lines) + "\n"))
            language = None
        elif language is not None:
            lines.append(line)
    assert language is None, f"{path.name}: the block opened at line {start} is never closed"
    return blocks


def is_study_file(code: str) -> bool:
    """A yaml block is a whole study file when it parses to a mapping with a top-level ``study`` key."""
    try:
        data = yaml.safe_load(code)
    except yaml.YAMLError:
        return False
    return isinstance(data, dict) and "study" in data


def collect() -> list[pytest.param]:
    """Every python block and whole study file; a study file that names ``--models`` gets the python block before
    it as that models file."""
    params = []
    for path in DOCS:
        previous = ""
        for language, line, code in code_blocks(path):
            if language == "python" or (language == "yaml" and is_study_file(code)):
                models = previous if language == "yaml" and "--models" in code else ""
                params.append(pytest.param(language, code, models, id=f"{path.relative_to(ROOT)}:{line}"))
            if language == "python":
                previous = code
    return params


BLOCKS = collect()


def test_blocks_are_collected() -> None:
    for language, minimum in MIN_BLOCKS.items():
        found = [p for p in BLOCKS if p.values[0] == language]
        assert len(found) >= minimum, f"only {len(found)} {language} blocks found in {[p.name for p in DOCS]}"


@pytest.mark.parametrize(("language", "code", "models"), BLOCKS)
def test_block_runs_as_printed(language: str, code: str, models: str, tmp_path: Path, request: pytest.FixtureRequest,
                               monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    if language == "python":
        script = tmp_path / "block.py"
        script.write_text(code, encoding="utf-8")
        program = request.getfixturevalue("launcher").start(tmp_path, [], script=script)
        status, (out, err) = program.wait(TIMEOUT_S), program.output()
        assert status == 0, f"exit {status}\n--- stdout\n{out}\n--- stderr\n{err}"
        return
    from doe_mpc_cvx.cli import main

    study = tmp_path / "study.yaml"
    study.write_text(code, encoding="utf-8")
    extra = []
    if models:
        request.getfixturevalue("isolated_registry")  # conftest: the models file's kinds are unregistered after
        (tmp_path / "my_models.py").write_text(models, encoding="utf-8")
        extra = ["--models", str(tmp_path / "my_models.py")]
    monkeypatch.chdir(tmp_path)
    exit_code = main(["validate", str(study), *extra])
    out, err = capsys.readouterr()
    assert exit_code == 0, f"exit {exit_code}\n--- stdout\n{out}\n--- stderr\n{err}"
