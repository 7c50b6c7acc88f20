"""Where study points run: in this process, on local cores (a process pool) or on a Dask distributed cluster.

Each executor yields outcomes as they finish, in any order; the caller caches and orders them. Points are
independent and carry their whole configuration, so a worker needs only the installed package.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, as_completed

from ..errors import ExecutorError
from ..workers import reuse_or_start
from .config import RunConfig
from .experiment import RunOutcome

EXECUTORS = ("local", "dask")


#: What runs one point (:func:`~doe_mpc_cvx.studies.runner.run_point`: a module-level function, so that worker
#: processes and Dask can pickle it by name).
PointRunner = Callable[[RunConfig], RunOutcome]


def compute(run_point: PointRunner, configs: Sequence[RunConfig], executor: str, jobs: int, scheduler: str | None,
            pool: Executor | None = None) -> Iterator[RunOutcome]:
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
    if executor not in EXECUTORS:
        raise ExecutorError(f"executor {executor!r} is unknown; use one of {', '.join(EXECUTORS)}")
    if jobs < 1:
        raise ExecutorError(f"--jobs {jobs}: give at least 1 worker process")
    if not configs:
        return
    if executor == "dask":
        yield from _dask(run_point, configs, scheduler)
    elif jobs == 1 or len(configs) == 1:
        for config in configs:
            yield run_point(config)
    else:
        yield from _process_pool(run_point, configs, jobs, pool)


def _process_pool(run_point: PointRunner, configs: Sequence[RunConfig], jobs: int, pool: Executor | None
                  ) -> Iterator[RunOutcome]:
    """Run points on worker processes (:func:`~doe_mpc_cvx.workers.worker_pool`: a caller that stops early,
    by Ctrl-C or an error, terminates them instead of waiting for the points still running)."""
    with reuse_or_start(pool, min(jobs, len(configs))) as workers:
        futures = [workers.submit(run_point, config) for config in configs]
        for future in as_completed(futures):
            yield future.result()


def _dask(run_point: PointRunner, configs: Sequence[RunConfig], scheduler: str | None) -> Iterator[RunOutcome]:
    if not scheduler:
        raise ExecutorError("--executor dask needs --scheduler ADDRESS, e.g. tcp://127.0.0.1:8786")
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise ExecutorError("--executor dask needs the optional extra: pip install 'doe_mpc_cvx[dask]'") from None
    try:
        client = Client(scheduler, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise ExecutorError(f"cannot reach the Dask scheduler at {scheduler}: {exc}".splitlines()[0]) from None
    try:
        futures = client.map(run_point, list(configs), pure=False)
        for future in dask_completed(futures):
            yield future.result()
    finally:
        client.close()
