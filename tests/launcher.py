"""Programs in processes of their own, forked from one interpreter that has imported the heavy libraries once.

A test that needs a program in a fresh process (a documentation block, a ``python -m doe_mpc_cvx`` command, a
script) would pay the import of cvxpy, scipy, pandas, matplotlib, asyncua and the package, about 3 s of CPU, in each
one. The launcher (:data:`SERVER`, started once with ``sys.executable``) imports :data:`PRELOAD` and runs nothing
else; each program is a fork of it: its own process, with an empty ``__main__`` namespace, and nothing another
program did (each is a fork of the same untouched interpreter). It runs as Python would run it: ``__main__``,
``sys.argv``, ``sys.path[0]``, the exit status of ``SystemExit`` (1 and the traceback for another exception), the
atexit functions and non-daemon threads finished; stdin is ``/dev/null``, stdout and stderr go to files, and the
environment is the launcher's (single-threaded BLAS, matplotlib's Agg backend, a random hash seed, not the test
process's) plus what the test adds.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

#: Modules the launcher imports before it forks: the libraries and the package's command line and bench (imported,
#: nothing run: a program still imports what it uses, into its own namespace).
PRELOAD = ("numpy", "scipy.linalg", "scipy.optimize", "scipy.signal", "cvxpy", "daqp", "pandas", "matplotlib.pyplot",
           "yaml", "asyncua", "doe_mpc_cvx.cli", "doe_mpc_cvx.studies.bench")

#: The launcher: a JSON request per line on stdin (``cwd``, ``env``, ``stdout``, ``stderr``, and ``module`` or
#: ``script`` with ``args``) forks a program and answers ``{"pid": pid}``; when a program ends it answers
#: ``{"pid": pid, "exit": code}`` (a signal's ``-N`` as subprocess gives it). It ends when stdin closes and its
#: programs have ended. No thread: a fork holds no lock another thread took.
SERVER = r"""
import atexit, importlib, json, os, runpy, select, sys, threading, time, traceback
for name in json.loads(sys.argv[1]):
    importlib.import_module(name)


def answer(message):
    os.write(1, (json.dumps(message) + "\n").encode())


def program(request):
    os.chdir(request["cwd"])
    os.environ.update(request["env"])
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
    for fd, name, mode in ((0, os.devnull, os.O_RDONLY), (1, request["stdout"], flags), (2, request["stderr"], flags)):
        os.dup2(os.open(name, mode, 0o644), fd)
    code = 0
    try:
        if request.get("module"):
            sys.argv = ["-m", *request["args"]]
            runpy.run_module(request["module"], run_name="__main__", alter_sys=True)
        else:
            sys.argv, sys.path[0] = [request["script"], *request["args"]], os.path.dirname(request["script"])
            runpy.run_path(request["script"], run_name="__main__")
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


running, pending, closed = set(), b"", False
while not closed or running:
    if closed:
        time.sleep(0.02)
    elif select.select([0], [], [], 0.02)[0]:
        data = os.read(0, 1 << 16)
        closed, pending = not data, pending + data
        while b"\n" in pending:
            line, pending = pending.split(b"\n", 1)
            pid = os.fork()
            if pid == 0:
                program(json.loads(line))
            running.add(pid)
            answer({"pid": pid})
    while running and (ended := os.waitpid(-1, os.WNOHANG))[0]:
        running.discard(ended[0])
        answer({"pid": ended[0], "exit": os.waitstatus_to_exitcode(ended[1])})
"""


class Launcher:
    """The launcher process and the programs it forked: :meth:`start` one, :meth:`wait` for its exit code."""

    def __init__(self) -> None:
        env = os.environ | {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                            "MPLBACKEND": "Agg", "PYTHONHASHSEED": "random"}
        # a session of its own: a test's killpg of its own process group never reaches it
        self.proc = subprocess.Popen([sys.executable, "-c", SERVER, json.dumps(PRELOAD)], env=env,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True)
        self._pending, self.exits = b"", {}

    def _answer(self, timeout: float) -> dict | None:
        deadline = time.monotonic() + timeout
        while b"\n" not in self._pending:
            if not select.select([self.proc.stdout], [], [], max(0.0, deadline - time.monotonic()))[0]:
                return None
            data = os.read(self.proc.stdout.fileno(), 1 << 16)
            assert data, f"the launcher ended (exit {self.proc.wait()})"
            self._pending += data
        line, self._pending = self._pending.split(b"\n", 1)
        message = json.loads(line)
        if "exit" in message:
            self.exits[message["pid"]] = message["exit"]
        return message

    def start(self, folder: Path, args: list[str], module: str | None = None, script: Path | None = None,
              env: dict[str, str] | None = None, name: str = "program") -> Program:
        """Fork ``python -m module args`` or ``python script args`` with ``folder`` as working directory; its
        stdout and stderr are ``folder/<name>.stdout`` and ``.stderr``."""
        out, err = folder / f"{name}.stdout", folder / f"{name}.stderr"
        for path in (out, err):  # there before the program starts: a test may follow them at once
            path.write_text("")
        request = {"cwd": str(folder), "env": env or {}, "stdout": str(out), "stderr": str(err), "args": list(args),
                   "module": module, "script": str(Path(script).resolve()) if script else None}
        self.proc.stdin.write((json.dumps(request) + "\n").encode())
        self.proc.stdin.flush()
        while "exit" in (message := self._answer(60.0) or {"exit": "no answer within 60 s"}):
            assert "pid" in message, message["exit"]
        return Program(self, message["pid"], out, err)

    def wait(self, pid: int, timeout: float) -> int:
        """The exit code of program ``pid`` (killed, and the test failed, if it runs longer than ``timeout`` s)."""
        deadline = time.monotonic() + timeout
        while pid not in self.exits:
            if self._answer(max(0.0, deadline - time.monotonic())) is None and pid not in self.exits:
                os.kill(pid, signal.SIGKILL)
                raise AssertionError(f"program {pid} did not end within {timeout} s")
        return self.exits[pid]

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(60)


class Program:
    """One forked program: ``pid``, its output files, :meth:`kill`, :meth:`wait`."""

    def __init__(self, launcher: Launcher, pid: int, stdout: Path, stderr: Path) -> None:
        self.launcher, self.pid, self.stdout_path, self.stderr_path = launcher, pid, stdout, stderr

    def kill(self) -> None:
        if self.pid not in self.launcher.exits:
            with contextlib.suppress(ProcessLookupError):  # ended, its exit not read yet
                os.kill(self.pid, signal.SIGKILL)

    def wait(self, timeout: float = 120.0) -> int:
        return self.launcher.wait(self.pid, timeout)

    def output(self) -> tuple[str, str]:
        return self.stdout_path.read_text(), self.stderr_path.read_text()
