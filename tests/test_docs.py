"""Every code block of README.md and docs/*.md runs as printed.

* A fenced ```python block is a complete program: it runs as ``__main__`` in a process of its own, with a
  temporary folder as working directory, single-threaded BLAS and the Agg backend of matplotlib, under a timeout,
  and must exit 0. The process is forked from one interpreter per xdist worker (:func:`launcher`, started with
  ``sys.executable``) that has imported the libraries of :data:`PRELOAD` and run no block: a block starts from an
  empty namespace and sees nothing another block did (each is a fork of the same untouched interpreter), only its
  libraries' import is not paid once per block.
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

import json
import os
import re
import select
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)\s*$")
pytestmark = pytest.mark.xdist_group("docs")  # the python blocks share one launcher (make test: --dist loadgroup)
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


#: Libraries the launcher imports before it forks a block (what a block imports, bar the package, which is light).
PRELOAD = ("numpy", "scipy.linalg", "scipy.optimize", "scipy.signal", "cvxpy", "daqp", "pandas", "matplotlib.pyplot")
#: The launcher: for each JSON line ``[script, folder]`` on stdin it forks a child that runs the script as a program
#: would (``__main__``, ``sys.argv``, ``sys.path[0]``, stdout and stderr to files in ``folder``, the exit status of
#: ``SystemExit`` or 1 and the traceback for an exception, the atexit functions and the non-daemon threads finished),
#: waits for it and prints its exit code as one JSON line.
_LAUNCHER = """
import atexit, importlib, json, os, runpy, sys, threading, traceback
for name in json.loads(sys.argv[1]):
    importlib.import_module(name)
for line in sys.stdin:
    script, folder = json.loads(line)
    pid = os.fork()
    if pid == 0:
        os.chdir(folder)
        for fd, name, mode in ((0, os.devnull, os.O_RDONLY), (1, "stdout.txt", os.O_WRONLY | os.O_CREAT),
                               (2, "stderr.txt", os.O_WRONLY | os.O_CREAT)):
            os.dup2(os.open(name, mode), fd)
        sys.stdin = open(0, closefd=False)
        sys.argv, sys.path[0], code = [script], os.path.dirname(script), 0
        try:
            runpy.run_path(script, run_name="__main__")
        except SystemExit as stop:
            code = stop.code if isinstance(stop.code, int) else 0 if stop.code is None else 1
            if not isinstance(stop.code, int | None):
                print(stop.code, file=sys.stderr)
        except BaseException:
            traceback.print_exc()
            code = 1
        threading._shutdown()
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    print(json.dumps(os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])), flush=True)
"""


@pytest.fixture(scope="module")
def launcher():
    """The launcher process of :data:`_LAUNCHER` (in a session of its own, so that a timeout ends it and its child)."""
    env = os.environ | {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                        "MPLBACKEND": "Agg"}
    proc = subprocess.Popen([sys.executable, "-c", _LAUNCHER, json.dumps(PRELOAD)], env=env, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, start_new_session=True)
    yield proc
    proc.stdin.close()
    proc.wait(TIMEOUT_S)


def _run(launcher: subprocess.Popen[str], script: Path) -> tuple[int, str, str]:
    """Exit code, stdout and stderr of ``script`` run by the launcher, its working directory the script's folder."""
    launcher.stdin.write(json.dumps([str(script), str(script.parent)]) + "\n")
    launcher.stdin.flush()
    if not select.select([launcher.stdout], [], [], TIMEOUT_S)[0]:
        os.killpg(launcher.pid, signal.SIGKILL)
        pytest.fail(f"{script.name} did not end within {TIMEOUT_S} s")
    line = launcher.stdout.readline()
    assert line, "the launcher ended"
    return (json.loads(line), *((script.parent / f"{name}.txt").read_text() for name in ("stdout", "stderr")))


@pytest.mark.parametrize(("language", "code", "models"), BLOCKS)
def test_block_runs_as_printed(language: str, code: str, models: str, tmp_path: Path, request: pytest.FixtureRequest,
                               monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    if language == "python":
        script = tmp_path / "block.py"
        script.write_text(code, encoding="utf-8")
        code, out, err = _run(request.getfixturevalue("launcher"), script)
        assert code == 0, f"exit {code}\n--- stdout\n{out}\n--- stderr\n{err}"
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
