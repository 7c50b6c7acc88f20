"""Where study points run, for every study kind: in this process, on local cores (a process pool) or on a Dask
distributed cluster.

:func:`compute` yields each point's outcome as it finishes, in any order; the caller caches and orders them.
:func:`run_points` is :func:`compute` with the study's progress bar (``tqdm`` on stderr, off with ``--quiet`` /
``RunOptions(progress=False)``). :func:`open_executor` gives a kind that queues its own tasks (the validation
study: closed loops, ceilings, Monte Carlo chunks) a ``concurrent.futures`` executor on the same choice of
resources. Points are independent and carry their whole configuration, so a worker needs only the installed
package and the model files loaded with ``--models`` (local workers load them when they start, a Dask task before
it runs: :func:`~doe_mpc_cvx.workers.worker_setup`); a point function must be a module-level function (workers and
Dask pickle it by name) and return what the caller stores: workers never write the study's files.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, as_completed
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, TypeVar

from ..errors import ExecutorError
from ..workers import raise_if_interrupted, reuse_or_start, run_prepared, worker_setup

if TYPE_CHECKING:
    from .runner import RunOptions

EXECUTORS = ("local", "dask")

P = TypeVar("P")
R = TypeVar("R")

#: What runs one point (e.g. :func:`~doe_mpc_cvx.studies.runner.run_point`: a module-level function, so that
#: worker processes and Dask can pickle it by name).
PointRunner = Callable[[Any], Any]


def _check(executor: str, jobs: int) -> None:
    if executor not in EXECUTORS:
        raise ExecutorError(f"executor {executor!r} is unknown; use one of {', '.join(EXECUTORS)}")
    if jobs < 1:
        raise ExecutorError(f"--jobs {jobs}: give at least 1 worker process")


def compute(run_point: Callable[[P], R], configs: Sequence[P], executor: str, jobs: int, scheduler: str | None,
            pool: Executor | None = None) -> Iterator[R]:
    """Run every point and yield its outcome as soon as it is done.

    Parameters
    ----------
    run_point
        Runs one point and turns an unexpected exception into a non-final outcome.
    configs
        The points to compute.
    executor
        ``local`` (``jobs`` processes; ``jobs = 1`` runs in this process) or ``dask``.
    jobs
        Number of local worker processes (ignored by ``dask``, whose cluster decides).
    scheduler
        Address of the Dask scheduler, e.g. ``tcp://10.0.0.5:8786`` (``dask`` only).
    pool
        Local worker pool to use (``local``, ``jobs > 1``); default: a new one for these points.
    """
    _check(executor, jobs)
    if not configs:
        return
    if executor == "dask":
        yield from _dask(run_point, configs, scheduler)
    elif jobs == 1 or len(configs) == 1:
        for config in configs:
            yield run_point(config)
    else:
        yield from _process_pool(run_point, configs, jobs, pool)


def run_points(run_point: Callable[[P], R], points: Sequence[P], options: RunOptions, desc: str) -> Iterator[R]:
    """:func:`compute` on ``options``' executor with a progress bar named ``desc`` (one tick per point)."""
    from tqdm import tqdm  # lazy: not imported by a library user who never runs a study

    with tqdm(total=len(points), desc=desc, disable=not options.progress or not points) as bar:
        for outcome in compute(run_point, points, options.executor, options.jobs, options.scheduler, options.pool):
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
    job), the local worker pool (``options.pool`` or a new one of ``jobs`` processes, default ``options.jobs``) or
    a Dask cluster's (``dask``: its futures are ``concurrent.futures`` ones)."""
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
    else:
        with reuse_or_start(options.pool, jobs) as workers:
            yield workers


class _Prepared(Executor):
    """An executor whose every task first runs this process's worker setups (the ``--models`` files; a Dask
    worker was not started by this package, :func:`~doe_mpc_cvx.workers.run_prepared`)."""

    def __init__(self, inner: Executor) -> None:
        self._inner = inner
        self._setup = worker_setup()

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Any:
        return self._inner.submit(run_prepared, self._setup, fn, *args, **kwargs)


def _process_pool(run_point: PointRunner, configs: Sequence[Any], jobs: int, pool: Executor | None
                  ) -> Iterator[Any]:
    """Run points on worker processes (:func:`~doe_mpc_cvx.workers.worker_pool`: a caller that stops early,
    by Ctrl-C or an error, terminates them instead of waiting for the points still running)."""
    with reuse_or_start(pool, min(jobs, len(configs))) as workers:
        futures = [workers.submit(run_point, config) for config in configs]
        for future in as_completed(futures):
            yield future.result()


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


def _dask(run_point: PointRunner, configs: Sequence[Any], scheduler: str | None) -> Iterator[Any]:
    client = _dask_client(scheduler)
    from distributed import as_completed as dask_completed

    try:
        futures = client.map(functools.partial(run_prepared, worker_setup(), run_point), list(configs), pure=False)
        for future in dask_completed(futures):
            yield future.result()
    finally:
        client.close()
