"""Local workers: forked from a preloaded forkserver on Linux (spawned elsewhere), with single-threaded BLAS."""

import os
import sys

import pytest

from doe_mpc_cvx import workers


def _worker_state() -> tuple[str, str | None, bool, bool]:
    """What a worker reports of itself: its start method, its BLAS thread variable, and whether cvxpy and the
    closed loop were loaded before this task (by the forkserver's preload: this function imports neither)."""
    import multiprocessing

    return (multiprocessing.get_start_method(allow_none=True) or "", os.environ.get("OPENBLAS_NUM_THREADS"),
            "cvxpy" in sys.modules, "doe_mpc_cvx.control.closed_loop" in sys.modules)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the forkserver is the Linux start method")
def test_linux_workers_come_from_a_preloaded_forkserver_with_single_threaded_blas():
    before = os.environ.get("OPENBLAS_NUM_THREADS")
    with workers.worker_pool(2) as pool:
        states = {pool.submit(_worker_state).result() for _ in range(4)}
    assert states == {("forkserver", "1", True, True)}
    assert os.environ.get("OPENBLAS_NUM_THREADS") == before  # the parent's environment is restored


def test_where_fork_is_unsafe_the_workers_are_spawned(monkeypatch):
    monkeypatch.setattr(sys, "platform", "darwin")
    assert workers.worker_context().get_start_method() == "spawn"
