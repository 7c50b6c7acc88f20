"""The kernel clock of ``benchmarks/libraries.py`` (``make bench-libraries``): what it counts, and that it leaves the
libraries as they were."""

from __future__ import annotations

import importlib.util
import time
from pathlib import Path

import numpy as np
import scipy.fft
import scipy.linalg

SPEC = importlib.util.spec_from_file_location("libraries", Path(__file__).parents[1] / "benchmarks" / "libraries.py")
libraries = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(libraries)


def sleeper(seconds: float):
    def run() -> None:
        time.sleep(seconds)
    return run


def test_a_kernel_inside_another_kernel_counts_once_and_inside_a_fit_counts_as_kernel_time():
    clock = libraries.Clock()
    inner = clock.wrap("fft.rfft", sleeper(0.02))
    outer_kernel = clock.wrap("expm", lambda: (inner(), time.sleep(0.01)))
    fit = clock.wrap("fits (least_squares)", lambda: (inner(), outer_kernel()))
    fit()
    assert clock.calls == {"fft.rfft": 2, "expm": 1, "fits (least_squares)": 1}
    # the fit's own FFT (0.02 s) and its expm (0.03 s, of which its FFT): 0.05 s of kernels, not 0.07
    assert 0.05 <= clock.kernel_seconds < clock.seconds["fft.rfft"] + clock.seconds["expm"]
    assert clock.kernel_seconds <= clock.seconds["fits (least_squares)"]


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
