"""Classic excitations: every signal respects the bench limits (proved by the limiter, checked here)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import doe_mpc_cvx as dmc
from doe_mpc_cvx.maths import excitation as ex

LIMITS = dmc.CATHODE_LIMITS
N = 1560
DT = 0.1  # s, the cathode's sample time


def _signals(seed: int) -> dict[str, np.ndarray]:
    return {
        "polarization": dmc.polarization_curve(),
        "prbs": ex.prbs(N, 50.0, LIMITS, 100.0, 300.0, 4.0, seed, DT),
        "aprbs": ex.aprbs(N, 50.0, LIMITS, 0.0, 350.0, 1.0, 10.0, seed, DT),
        "multisine": ex.multisine(N, 50.0, LIMITS, 0.0, 350.0, 0.01, 0.3, 12, DT),
        "chirp": ex.chirp(N, 50.0, LIMITS, 0.0, 350.0, 0.005, 0.4, DT),
    }


@settings(max_examples=15, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1))
def test_every_signal_is_admissible_and_has_the_experiment_length(seed: int) -> None:
    for name, u in _signals(seed).items():
        assert u.shape == (N,), name
        assert ex.limit_violation(u, 50.0, LIMITS, DT) <= 1e-12, name


@settings(max_examples=50, deadline=None, derandomize=True)
@given(raw=arrays(float, st.integers(1, 200), elements=st.floats(-1e4, 1e4)),
       start=st.floats(0.0, 350.0), rate=st.floats(0.1, 100.0))
def test_rate_limiter_output_is_admissible_and_identity_on_admissible_input(raw, start, rate) -> None:
    lim = dataclasses.replace(dmc.CATHODE_LIMITS, du_dt_max=rate)
    u = ex.rate_limit(raw, start, lim, DT)
    assert ex.limit_violation(u, start, lim, DT) <= 1e-9 * max(1.0, rate)
    np.testing.assert_array_equal(ex.rate_limit(u, start, lim, DT), u)


def test_limit_violation_measures_amplitude_and_rate() -> None:
    assert ex.limit_violation(np.array([51.0, 52.0]), 50.0, LIMITS, DT) == 0.0
    assert ex.limit_violation(np.array([53.0]), 50.0, LIMITS, DT) == pytest.approx(2.0)
    assert ex.limit_violation(np.array([351.0]), 350.5, LIMITS, DT) == pytest.approx(1.0)


def test_prbs_is_binary_when_the_rate_allows_it_and_maximum_length() -> None:
    fast = dataclasses.replace(dmc.CATHODE_LIMITS, du_dt_max=1e6)
    u = ex.prbs(31 * 4, 100.0, fast, 100.0, 300.0, 0.4, seed=7, dt=DT)
    assert set(np.unique(u)) == {100.0, 300.0}
    bits = (u[::4] > 200).astype(int)  # 31 bits of a register of order 5: one full m-sequence period
    assert bits.sum() == 16  # an m-sequence of period 2^5 - 1 holds 2^4 ones


def test_schroeder_phases_closed_form_and_lower_crest_factor() -> None:
    np.testing.assert_allclose(ex.schroeder_phases(4), [0.0, -np.pi / 2, -3 * np.pi / 2, -3 * np.pi])
    t = np.arange(4000) * 0.1
    f = np.linspace(0.01, 0.3, 12)
    crest = []
    for phases in (np.zeros(12), ex.schroeder_phases(12)):
        w = np.cos(2 * np.pi * f[:, None] * t + phases[:, None]).sum(axis=0)
        crest.append(np.abs(w).max() / np.sqrt(np.mean(w**2)))
    assert crest[1] < 0.6 * crest[0]


def test_multisine_keeps_its_spectrum_within_the_rate_limit() -> None:
    u = ex.multisine(N, 200.0, LIMITS, 50.0, 350.0, 0.01, 0.1, 10, DT)
    late = u[400:]  # after the start-up ramp the limiter is inactive: the multisine itself respects the rate
    assert np.abs(np.diff(late)).max() <= 1.0 + 1e-12
    assert np.abs(np.diff(late)).max() > 0.99  # and uses it: the amplitude was scaled to the rate, not further


def test_generators_refuse_bad_settings() -> None:
    with pytest.raises(dmc.SignalError, match="low < high"):
        ex.prbs(10, 50.0, LIMITS, 300.0, 100.0, 1.0, 0, DT)
    with pytest.raises(dmc.SignalError, match="Nyquist"):
        ex.chirp(10, 50.0, LIMITS, 0.0, 350.0, 0.1, 6.0, DT)
    with pytest.raises(dmc.SignalError, match="outside the input limits"):
        ex.rate_limit(np.ones(3), 400.0, LIMITS, DT)
