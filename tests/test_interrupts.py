"""Ctrl-C is never lost: an interrupt that Python drops (raised inside a finalizer) still ends the command with 130.

Python raises the ``KeyboardInterrupt`` of a Ctrl-C at the next bytecode of the main thread; when that bytecode is a
finalizer's (``__del__``, run whenever an object is collected), the exception is printed as "Exception ignored" and
dropped, and the command would run on to exit 0. The command line remembers the interrupt
(:func:`doe_mpc_cvx.workers.remembered_interrupts`).
"""

import textwrap

import pytest

pytestmark = pytest.mark.xdist_group("launcher")  # one launcher per worker (conftest; make test: --dist loadgroup)

DROPPED_INTERRUPT = """
import os, signal, sys
from doe_mpc_cvx import cli

class DropsInterrupt:  # its finalizer receives the Ctrl-C: Python drops the KeyboardInterrupt raised there
    def __del__(self):
        os.kill(os.getpid(), signal.SIGINT)

load = cli.load
def load_after_a_dropped_interrupt(path):
    DropsInterrupt()
    print("ran on after the interrupt", flush=True)
    return load(path)

cli.load = load_after_a_dropped_interrupt
sys.exit(cli.main(["validate", sys.argv[1]]))
"""


def test_an_interrupt_dropped_in_a_finalizer_still_exits_130_with_one_line(tmp_path, launcher):
    """In a process of its own (forked by the launcher, conftest): the interrupt is the whole process's."""
    study = tmp_path / "ok.yaml"
    study.write_text("study: ok\nn_steps: 20\ncontroller: {param: V, q_I: 1.0e+3, horizon: 10}\n")
    script = tmp_path / "dropped.py"
    script.write_text(textwrap.dedent(DROPPED_INTERRUPT))
    program = launcher.start(tmp_path, [str(study)], script=script)
    code, (out, err) = program.wait(300), program.output()
    assert "ran on after the interrupt" in out  # the interrupt was dropped where it landed ...
    assert code == 130  # ... and remembered: the command reports it
    assert err == "interrupted: finished points are cached; run the same command again to continue\n"


def test_without_an_interrupt_the_command_is_unchanged(tmp_path, capsys):
    """The same command, with no interrupt, in this process (the exit status is ``main``'s return value)."""
    from doe_mpc_cvx import cli

    study = tmp_path / "ok.yaml"
    study.write_text("study: ok\nn_steps: 20\ncontroller: {param: V, q_I: 1.0e+3, horizon: 10}\n")
    code = cli.main(["validate", str(study)])
    out, err = capsys.readouterr()
    assert code == 0 and "ok, study 'ok'" in out and err == ""
