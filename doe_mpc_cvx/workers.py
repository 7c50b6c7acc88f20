"""Local worker processes: single-threaded BLAS, Ctrl-C left to the parent, terminated when the parent stops early.

Every process pool of the package (study points, Monte Carlo chunks, several-parameter designs) is built from
these pieces; the command line starts one and shares it between all the studies it runs. The models and QPs are
small, so BLAS threads only compete for the same cores; and a worker that receives a terminal's Ctrl-C itself dies
mid-queue, while a parent that waits for busy workers after an interrupt hangs.

On Linux the workers are forked from a ``forkserver`` that has imported :data:`WORKER_PRELOAD` once (cvxpy, DAQP,
scipy, pandas, matplotlib and the controller: seconds of imports that each spawned worker would repeat); elsewhere
(macOS, whose system libraries are not safe to fork, and Windows, which has no fork) they are spawned.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.context
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from contextlib import ExitStack, contextmanager
from typing import Any

#: Environment of worker processes: one BLAS/OpenMP thread each (set before their numpy is imported).
SINGLE_THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: What the forkserver imports before it forks the workers (the modules every study's tasks use).
WORKER_PRELOAD = ("numpy", "scipy.linalg", "scipy.optimize", "scipy.signal", "cvxpy", "daqp", "pandas",
                  "matplotlib.figure", "matplotlib.backends.backend_agg", "doe_mpc_cvx.control.closed_loop",
                  "doe_mpc_cvx.control.tuning", "doe_mpc_cvx.analysis.identify", "doe_mpc_cvx.plots")


_INTERRUPTED = threading.Event()


def _remember_interrupt(signum: int, frame: object) -> None:
    _INTERRUPTED.set()
    raise KeyboardInterrupt


@contextmanager
def remembered_interrupts() -> Iterator[None]:
    """While the body runs, Ctrl-C raises ``KeyboardInterrupt`` as usual and is also remembered.

    Python drops an exception raised inside a finalizer (``__del__``, a weakref callback): a Ctrl-C that lands
    while the parent collects such an object (a closed zip file of a cache entry, say) is lost, and the command
    would run to its end and exit 0. Remembered, it is raised again at the next point (:func:`raise_if_interrupted`)
    and, at the latest, when the body ends. Only in the main thread and where Ctrl-C has Python's default handler
    (a command started with SIGINT ignored, e.g. in the background of a script, keeps ignoring it).
    """
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return
    _INTERRUPTED.clear()
    previous, unraisable = signal.signal(signal.SIGINT, _remember_interrupt), sys.unraisablehook

    def quiet(report: Any) -> None:  # a dropped Ctrl-C is remembered, not printed as a traceback
        if not isinstance(report.exc_value, KeyboardInterrupt):
            unraisable(report)

    sys.unraisablehook = quiet
    try:
        yield
        raise_if_interrupted()
    finally:
        signal.signal(signal.SIGINT, previous)
        sys.unraisablehook = unraisable


def raise_if_interrupted() -> None:
    """Raise ``KeyboardInterrupt`` if a Ctrl-C was remembered (:func:`remembered_interrupts`) and dropped."""
    if _INTERRUPTED.is_set():
        raise KeyboardInterrupt


#: What every worker process runs before its first task: ``(function, args)`` pairs in order (the model files of
#: ``--models``, :func:`~doe_mpc_cvx.models.registry.load_models`); module-level functions, pickled by name.
_SETUP: list[tuple[Callable[..., Any], tuple[Any, ...]]] = []


def add_worker_setup(fn: Callable[..., Any], *args: Any) -> None:
    """Have every worker process started from now on (local pools and, per task, Dask workers) call
    ``fn(*args)`` before its first task; ``fn`` must be idempotent (a Dask worker may call it once per task)."""
    if (fn, args) not in _SETUP:
        _SETUP.append((fn, args))


def worker_setup() -> tuple[tuple[Callable[..., Any], tuple[Any, ...]], ...]:
    """The setups a worker runs (:func:`add_worker_setup`), for an executor that carries them to its tasks."""
    return tuple(_SETUP)


def run_prepared(setup: tuple[tuple[Callable[..., Any], tuple[Any, ...]], ...], fn: Callable[..., Any],
                 *args: Any, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)`` after the parent's setups (:func:`add_worker_setup`; a Dask task: its worker was not
    started by this package), recorded here so that this process passes them on to pools it starts itself."""
    for setup_fn, setup_args in setup:
        add_worker_setup(setup_fn, *setup_args)
        setup_fn(*setup_args)
    return fn(*args, **kwargs)


def prepare_worker(setup: tuple[tuple[Callable[..., Any], tuple[Any, ...]], ...] = ()) -> None:
    """Worker initializer: Ctrl-C ignored (it is for the parent, which stops the pool), then the setups."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    run_prepared(setup, lambda: None)


def worker_context() -> multiprocessing.context.BaseContext:
    """How workers start: forked from the preloaded ``forkserver`` on Linux, spawned elsewhere."""
    if sys.platform.startswith("linux"):
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(list(WORKER_PRELOAD))  # read when the server starts, once per process
        return context
    return multiprocessing.get_context("spawn")


@contextmanager
def worker_pool(n_workers: int | None = None) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``n_workers`` (default: the local core count) started (:func:`worker_context`) with
    :data:`SINGLE_THREAD_ENV`.

    The variables are set only while the pool starts its workers and restored afterwards (the forkserver, started
    by the first pool, keeps them for every worker it forks). The workers ignore SIGINT and run the setups
    (:func:`add_worker_setup`: the ``--models`` files) before their first task; if the body raises (including
    ``KeyboardInterrupt``) they are terminated instead of awaited.
    """
    workers = n_workers or os.cpu_count() or 1
    saved = {key: os.environ.get(key) for key in SINGLE_THREAD_ENV}
    os.environ.update(SINGLE_THREAD_ENV)
    try:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=worker_context(),
                                   initializer=prepare_worker, initargs=(worker_setup(),))
        list(pool.map(int, range(workers)))  # start every worker now, under the single-thread environment
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    try:
        yield pool
    except BaseException:  # the parent stops early (Ctrl-C, an error): the workers stop now, dropping their tasks
        # ProcessPoolExecutor has no public terminate before Python 3.14 (terminate_workers)
        for process in list((getattr(pool, "_processes", None) or {}).values()):
            process.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


class _OnDemand(Executor):
    """An executor whose :func:`worker_pool` starts at the first task (see :func:`pool_on_demand`)."""

    def __init__(self, start: Callable[[], Executor]) -> None:
        self._start = start
        self._pool: Executor | None = None

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        if self._pool is None:
            self._pool = self._start()
        return self._pool.submit(fn, *args, **kwargs)


@contextmanager
def pool_on_demand(n_workers: int | None = None) -> Iterator[Executor]:
    """A :func:`worker_pool` shared by a command's studies that starts only when a task is submitted: a rerun
    whose points are all cached starts no worker (each one imports the package). Stopped as
    :func:`worker_pool` stops: awaited, or terminated if the body raises."""
    with ExitStack() as stack:
        yield _OnDemand(lambda: stack.enter_context(worker_pool(n_workers)))
