"""The kernel clock of ``benchmarks/libraries.py`` (``make bench-libraries``): what it counts, and that it leaves the
libraries as they were."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import scipy.fft
import scipy.linalg

SPEC = importlib.util.spec_from_file_location("libraries", Path(__file__).parents[1] / "benchmarks" / "libraries.py")
libraries = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(libraries)


class FakeClock:
    """A ``perf_counter`` that moves only when a fake kernel says it took time (no sleeping, no real clock)."""

    def __init__(self) -> None:
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now

    def taking(self, seconds: float, then=lambda: None):
        def run() -> None:
            then()
            self.now += seconds
        return run


def test_a_kernel_inside_another_kernel_counts_once_and_inside_a_fit_counts_as_kernel_time():
    fake = FakeClock()
    clock = libraries.Clock(now=fake.perf_counter)
    inner = clock.wrap("fft.rfft", fake.taking(2.0))
    outer_kernel = clock.wrap("expm", fake.taking(1.0, then=inner))
    fit = clock.wrap("fits (least_squares)", fake.taking(4.0, then=lambda: (inner(), outer_kernel())))
    fit()
    assert clock.calls == {"fft.rfft": 2, "expm": 1, "fits (least_squares)": 1}
    # the fit's own FFT (2 s) and its expm (3 s, 2 of them in the expm's FFT): 5 s of kernels, not 7
    assert clock.seconds == {"fft.rfft": 4.0, "expm": 3.0, "fits (least_squares)": 9.0}
    assert clock.kernel_seconds == 5.0


def test_wrapped_counts_the_calls_and_restores_every_function():
    import daqp

    originals = (daqp.Model, scipy.fft.rfft, scipy.linalg.expm, np.linalg.eigh)
    clock = libraries.Clock()
    with libraries.wrapped(clock):
        scipy.fft.rfft(np.ones(8))
        np.linalg.eigh(np.eye(3))
        model = daqp.Model()
        assert model.setup(np.eye(2), np.ones(2), np.zeros((0, 2)), np.ones(2), -np.ones(2))[0] >= 0
        _, _, exitflag, _ = model.solve()
    assert exitflag == 1
    assert {name: clock.calls[name] for name in ("fft.rfft", "lapack.eigh", "daqp.setup", "daqp.solve")} == {
        "fft.rfft": 1, "lapack.eigh": 1, "daqp.setup": 1, "daqp.solve": 1}
    assert (daqp.Model, scipy.fft.rfft, scipy.linalg.expm, np.linalg.eigh) == originals
