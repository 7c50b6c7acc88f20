"""Where study points run, for every study kind: in this process, on local cores (a process pool) or on a Dask
distributed cluster.

:func:`run_points` yields each point's outcome as it finishes, in any order (the caller caches and orders them),
with the study's progress bar (``tqdm`` on stderr, off with ``--quiet`` / ``RunOptions(progress=False)``).
:func:`open_executor` gives a kind that queues its own tasks (the validation study: closed loops, ceilings, Monte
Carlo chunks) a ``concurrent.futures`` executor on the same choice of resources. Points are independent and carry
their whole configuration, so a worker needs only the installed package and the model files loaded with
``--models`` (local workers load them when they start, a Dask task before it runs:
:func:`~doe_mpc_cvx.workers.worker_setup`); a point function must be a module-level function (workers and Dask
pickle it by name) and return what the caller stores: workers never write the study's files.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, as_completed
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, TypeVar

from ..errors import ExecutorError
from ..workers import pool_on_demand, raise_if_interrupted, run_prepared, worker_setup

if TYPE_CHECKING:
    from .runner import RunOptions

EXECUTORS = ("local", "dask")

P = TypeVar("P")
R = TypeVar("R")


def _check(executor: str, jobs: int) -> None:
    if executor not in EXECUTORS:
        raise ExecutorError(f"executor {executor!r} is unknown; use one of {', '.join(EXECUTORS)}")
    if jobs < 1:
        raise ExecutorError(f"--jobs {jobs}: give at least 1 worker process")


def run_points(run_point: Callable[[P], R], points: Sequence[P], options: RunOptions, desc: str) -> Iterator[R]:
    """Run every point on ``options``' resources (:func:`open_executor`; in this process when one job or one point
    is left) and yield each outcome as soon as it is done, in any order, with a progress bar named ``desc`` (one tick
    per point). ``run_point`` is a module-level function that turns an unexpected exception into a non-final
    outcome."""
    _check(options.executor, options.jobs)
    if not points:
        return
    with progress_bar(options, len(points), desc) as bar, \
            open_executor(options, min(options.jobs, len(points))) as executor:
        if executor is None:
            outcomes: Iterator[R] = map(run_point, points)
        else:  # a caller that stops early (Ctrl-C, an error) terminates the local workers instead of waiting
            outcomes = (f.result() for f in as_completed([executor.submit(run_point, p) for p in points]))
        for outcome in outcomes:
            raise_if_interrupted()
            yield outcome
            bar.update()


def progress_bar(options: RunOptions, total: int | None, desc: str) -> Any:
    """A progress bar of ``total`` ticks like :func:`run_points`' (for a kind that queues its own tasks; None:
    the kind adds to ``bar.total`` as it learns its task counts)."""
    from tqdm import tqdm  # lazy: not imported by a library user who never runs a study

    return tqdm(total=total, desc=desc, disable=not options.progress or total == 0)


@contextmanager
def open_executor(options: RunOptions, jobs: int | None = None) -> Iterator[Executor | None]:
    """A ``concurrent.futures`` executor on ``options``' resources: None (run in this process: ``local`` with one
    job), the local worker pool (``options.pool``, shared by a command's studies, or a new
    :func:`~doe_mpc_cvx.workers.pool_on_demand` of ``jobs`` processes, default ``options.jobs``) or a Dask
    cluster's (``dask``: its futures are ``concurrent.futures`` ones)."""
    jobs = options.jobs if jobs is None else jobs
    _check(options.executor, jobs)
    if options.executor == "dask":
        client = _dask_client(options.scheduler)
        try:
            yield _Prepared(client.get_executor(pure=False))
        finally:
            client.close()
    elif jobs == 1:
        yield None
    elif options.pool is not None:
        yield options.pool
    else:
        with pool_on_demand(jobs) as workers:
            yield workers


class _Prepared(Executor):
    """An executor whose every task first runs this process's worker setups (the ``--models`` files; a Dask
    worker was not started by this package, :func:`~doe_mpc_cvx.workers.run_prepared`)."""

    def __init__(self, inner: Executor) -> None:
        self._inner = inner
        self._setup = worker_setup()

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Any:
        return self._inner.submit(run_prepared, self._setup, fn, *args, **kwargs)


def _dask_client(scheduler: str | None) -> Any:
    if not scheduler:
        raise ExecutorError("--executor dask needs --scheduler ADDRESS, e.g. tcp://127.0.0.1:8786")
    try:
        from distributed import Client
    except ImportError:
        raise ExecutorError("--executor dask needs the optional extra: pip install 'doe_mpc_cvx[dask]'") from None
    try:
        return Client(scheduler, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise ExecutorError(f"cannot reach the Dask scheduler at {scheduler}: {exc}".splitlines()[0]) from None

