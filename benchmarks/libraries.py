"""CPU time of a cold run inside the compiled solvers and numerical kernels, study by study.

This is the part of ``make experiments`` that no change to the package's own Python can remove while every number
stays the same: DAQP's work on the QPs of the closed loops, and the FFTs and matrix exponentials of the
identification fits. Each study file of ``experiments/`` runs in this process, one after the other
(``doe-mpc run <file> --force --jobs 1 --quiet`` into a scratch folder), with timing wrappers around

* DAQP: ``daqp.Model.setup``, ``update`` and ``solve`` (the fast path's only solver calls);
* ``scipy.fft.rfft`` and ``irfft`` (the responses of the fits and the ceilings) and ``scipy.linalg.expm`` (every
  discretisation);
* LAPACK through ``numpy.linalg``: ``eigh``, ``eigvalsh``, ``solve``, ``cholesky``;
* for reference, whole calls that also run Python: ``scipy.optimize.least_squares`` (a fit, its evaluations
  included) and ``cvxpy.Problem.solve`` (canonicalisation and Clarabel).

Every call is counted under its own name (an FFT inside a fit under ``fft.rfft`` and within the fit's time);
``kernels`` is the time in the first four groups, a kernel called inside another kernel counted once. Writes
``results/bench/libraries.csv`` (one row per study and a total) and prints it. One process does all the work, so
on ``c`` cores the kernels alone need at least ``kernels / c`` seconds of wall time.

    python benchmarks/libraries.py [--studies experiments/paper.yaml ...]
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pandas as pd

from doe_mpc_cvx.files import atomic_write
from doe_mpc_cvx.workers import SINGLE_THREAD_ENV

OUT = Path("results/bench")
#: Groups whose time counts as kernel time, by the prefix of a wrapper's name.
KERNELS = ("daqp.", "fft.", "expm", "lapack.")


class Clock:
    """Calls and seconds per wrapped function, and the seconds of kernel calls made outside any other kernel call."""

    def __init__(self, now: Callable[[], float] = time.perf_counter) -> None:
        self._now = now
        self.calls: collections.Counter[str] = collections.Counter()
        self.seconds: collections.Counter[str] = collections.Counter()
        self.kernel_seconds = 0.0
        self._kernel_depth = 0

    def wrap(self, name: str, function: Callable[..., Any]) -> Callable[..., Any]:
        kernel = name.startswith(KERNELS)

        def timed(*args: Any, **kwargs: Any) -> Any:
            outermost_kernel = kernel and self._kernel_depth == 0
            self._kernel_depth += kernel
            start = self._now()
            try:
                return function(*args, **kwargs)
            finally:
                elapsed = self._now() - start
                self._kernel_depth -= kernel
                self.calls[name] += 1
                self.seconds[name] += elapsed
                if outermost_kernel:
                    self.kernel_seconds += elapsed

        return timed


@contextmanager
def wrapped(clock: Clock) -> Iterator[None]:
    """The libraries' functions replaced by ``clock``'s wrappers for the duration of the block."""
    import cvxpy
    import daqp
    import numpy as np
    import scipy.fft
    import scipy.linalg
    import scipy.optimize

    base = daqp.Model
    model = type("Model", (base,), {name: clock.wrap(f"daqp.{name}", getattr(base, name))
                                    for name in ("setup", "update", "solve")})
    targets = [(daqp, "Model", model)]
    targets += [(scipy.fft, name, clock.wrap(f"fft.{name}", getattr(scipy.fft, name))) for name in ("rfft", "irfft")]
    targets += [(scipy.linalg, "expm", clock.wrap("expm", scipy.linalg.expm))]
    targets += [(np.linalg, name, clock.wrap(f"lapack.{name}", getattr(np.linalg, name)))
                for name in ("eigh", "eigvalsh", "solve", "cholesky")]
    targets += [(scipy.optimize, "least_squares", clock.wrap("fits (least_squares)", scipy.optimize.least_squares)),
                (cvxpy.Problem, "solve", clock.wrap("cvxpy Problem.solve", cvxpy.Problem.solve))]
    saved = [(owner, name, getattr(owner, name)) for owner, name, _ in targets]
    for owner, name, replacement in targets:
        setattr(owner, name, replacement)
    try:
        yield
    finally:
        for owner, name, original in saved:
            setattr(owner, name, original)


def measure(study: Path, out: Path) -> dict[str, float | str]:
    """One cold run of ``study`` in this process: its wall and CPU seconds and the wrapped functions' seconds."""
    from doe_mpc_cvx.cli import main

    clock = Clock()
    cpu, wall = time.process_time(), time.perf_counter()
    with wrapped(clock):
        status = main(["run", str(study), "--force", "--jobs", "1", "--quiet", "--out", str(out)])
    if status != 0:
        raise SystemExit(f"doe-mpc run {study} exited {status}")
    row: dict[str, float | str] = {"study": study.stem, "wall_s": time.perf_counter() - wall,
                                   "cpu_s": time.process_time() - cpu, "kernels_s": clock.kernel_seconds}
    for name in sorted(clock.seconds):
        row[f"{name} s"] = clock.seconds[name]
        row[f"{name} calls"] = clock.calls[name]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--studies", nargs="+", type=Path, default=sorted(Path("experiments").glob("*.yaml")))
    args = parser.parse_args()
    for key, value in SINGLE_THREAD_ENV.items():
        if os.environ.get(key) != value:
            raise SystemExit(f"run with {key}={value} (the setting of make experiments' workers): make "
                             "bench-libraries")
    with tempfile.TemporaryDirectory() as scratch:
        rows = [measure(study, Path(scratch)) for study in args.studies]
    table = pd.DataFrame(rows).fillna(0)
    total = table.drop(columns="study").sum()
    table = pd.concat([table, pd.DataFrame([{"study": "total", **total}])], ignore_index=True)
    counts = [column for column in table.columns if column.endswith(" calls")]
    table[counts] = table[counts].astype(int)  # written exactly, not to the seconds' 4 digits
    path = OUT / "libraries.csv"
    atomic_write(path, lambda tmp: table.to_csv(tmp, index=False, float_format="%.4g"))
    shown = ["study", "wall_s", "cpu_s", "kernels_s"] + [c for c in table.columns if c.endswith(" s")]
    print(table[shown].to_string(index=False, float_format=lambda v: f"{v:.1f}"))
    print(f"kernels alone on {os.cpu_count()} cores: at least {total['kernels_s'] / (os.cpu_count() or 1):.1f} s "
          f"of wall time (written to {path})", file=sys.stderr)


if __name__ == "__main__":
    main()
