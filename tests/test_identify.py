"""Output-error identification and its Monte Carlo driver, against exact simulation and finite differences."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import exact_cathode_pressure, random_input

import doe_mpc_cvx as dmc
from doe_mpc_cvx.analysis.identify import _OutputError, fit_output_error, monte_carlo
from doe_mpc_cvx.maths.responses import impulse_responses
from doe_mpc_cvx.studies.cache import EntryCache, MonteCarloCache

PLANT = dmc.CathodeModel(c=5.1e-7, V=0.012, T=350.0)


def test_convolution_form_equals_step_by_step_simulation() -> None:
    u = random_input(np.random.default_rng(3), 700)
    disc = dmc.discretise(PLANT, ["c", "V"])
    y, psi = disc.simulate(u)
    y2, psi2 = impulse_responses(disc, 800).respond(u)
    np.testing.assert_allclose(y2, y, rtol=1e-12)
    np.testing.assert_allclose(psi2, psi, rtol=1e-10, atol=1e-10 * np.abs(psi).max())
    np.testing.assert_allclose(y2[:, 0], exact_cathode_pressure(PLANT, u), rtol=1e-10)


def test_convolution_form_of_a_multi_input_multi_output_model() -> None:
    disc = dmc.discretise(dmc.quadruple_tank(), ["a1", "gamma2"], dt=1.0)
    u = disc.u0 + np.random.default_rng(5).uniform(-0.5, 0.5, (400, 2))
    y, psi = disc.simulate(u)
    y2, psi2 = impulse_responses(disc, 400).respond(u)
    np.testing.assert_allclose(y2, y, rtol=1e-12)
    np.testing.assert_allclose(psi2, psi, rtol=1e-10, atol=1e-10 * np.abs(psi).max())


def test_jacobian_is_the_derivative_of_the_residuals() -> None:
    u = random_input(np.random.default_rng(4), 300)
    y = exact_cathode_pressure(PLANT, u)
    scale = np.array([PLANT.c, PLANT.V]) * 1.1
    problem = _OutputError(PLANT, ("c", "V"), u[:, None], y[:, None], 100.0, 0.1, scale)
    z = np.array([0.97, 1.04])
    jac = problem.jacobian(z)
    for i in range(2):
        h = np.zeros(2)
        h[i] = 1e-6
        fd = (problem.residuals(z + h) - problem.residuals(z - h)) / 2e-6
        np.testing.assert_allclose(jac[:, i], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_noise_free_fit_recovers_the_truth_from_a_far_guess() -> None:
    u = random_input(np.random.default_rng(5), 400)
    y = exact_cathode_pressure(PLANT, u)
    fit = fit_output_error(PLANT, u, y, [PLANT.c * 0.7, PLANT.V * 1.3])
    assert fit.success
    np.testing.assert_allclose(fit.theta, [PLANT.c, PLANT.V], rtol=1e-8)


def test_fit_refuses_inconsistent_data() -> None:
    with pytest.raises(dmc.SignalError, match="one measurement per input"):
        fit_output_error(PLANT, np.ones(5), np.ones(4), [1e-7, 0.01])
    with pytest.raises(dmc.SignalError, match="positive value per parameter"):
        fit_output_error(PLANT, np.ones(5), np.ones(5), [1e-7])


def test_monte_carlo_spread_matches_the_cramer_rao_bound() -> None:
    """Near-linear regime: the empirical std of 80 realisations is the CRB within sampling error (~8 %)."""
    u = dmc.polarization_curve(PLANT)[:400]
    res = monte_carlo(PLANT, u, 80, sigma=100.0, seed=11, n_workers=1)
    assert res.n_failed == 0
    np.testing.assert_allclose(res.std_over_crb, 1.0, atol=0.25)
    assert np.all(np.abs(res.bias) < 3 * res.crb / np.sqrt(res.n_realisations) + 1e-3 * res.crb)
    np.testing.assert_allclose(res.fim, dmc.fisher_information(PLANT, u, ["c", "V"], sigma=100.0))


def test_monte_carlo_is_independent_of_chunking_workers_and_resumes_from_cache(tmp_path) -> None:
    u = dmc.polarization_curve(PLANT)[:200]
    cache = MonteCarloCache(EntryCache(tmp_path))
    a = monte_carlo(PLANT, u, 12, sigma=100.0, seed=3, chunk_size=5, n_workers=1, cache=cache)
    b = monte_carlo(PLANT, u, 12, sigma=100.0, seed=3, chunk_size=12, n_workers=2)
    np.testing.assert_array_equal(a.estimates, b.estimates)
    chunks = sorted(tmp_path.glob("*.json"), key=lambda p: json.loads(p.read_text())["key"])
    assert len(chunks) == 3
    chunks[1].unlink()
    first = json.loads(chunks[0].read_text())["key"]
    poisoned = np.ones((5, 4))  # a cached chunk is reused as is, not recomputed
    cache.entries.store(first, {}, {"values": poisoned})
    c = monte_carlo(PLANT, u, 12, sigma=100.0, seed=3, chunk_size=5, n_workers=1, cache=cache)
    np.testing.assert_array_equal(np.hstack([c.estimates[:5], c.std_errors[:5]]), poisoned)
    np.testing.assert_array_equal(c.estimates[5:], a.estimates[5:])
    np.testing.assert_array_equal(c.std_errors[5:], a.std_errors[5:])
    assert len(list(tmp_path.glob("*.json"))) == 3
