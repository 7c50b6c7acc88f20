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


def test_a_missing_reading_is_refused_by_sample_and_a_guess_the_model_cannot_simulate_is_a_failed_fit() -> None:
    """A non-finite measurement is the user's to fix (named by its sample); a guess where the model's outputs are
    not finite is a failed fit, not MINPACK's "success" at the guess."""
    tank = dmc.quadruple_tank()
    u = np.tile(tank.operating_point().u0 + np.array([0.3, -0.2]), (40, 1))
    y = dmc.output_response(tank, u, 1.0)
    y[7, 1] = np.nan
    with pytest.raises(dmc.SignalError, match="y_meas is not finite at sample 7"):
        fit_output_error(tank, u, y, [0.071], params=["a1"], sigma=0.1)

    def f(x, u, th):
        return np.array([-x[0] + u[0]])

    def g(x, th):
        return np.array([x[0] * np.log(th[0] - 1.0)])  # defined for k > 1 only

    info = dmc.ModelInfo(input_names=("q",), output_names=("T",), input_units=("W",), output_units=("K",),
                         limits=dmc.Limits(u_min=0.0, u_max=2.0, du_dt_max=1.0), sample_time_s=0.5)
    heater = dmc.GreyBoxModel.nonlinear(f, g, theta={"k": 3.0}, u0=1.0, x0=[1.0], info=info)
    u = np.linspace(0.5, 1.5, 30)
    y = dmc.output_response(heater, u, 0.5)
    good = fit_output_error(heater, u, y, [2.5], sigma=0.01)
    assert good.success and abs(good.theta[0] - 3.0) < 1e-6
    with np.errstate(invalid="ignore"):
        refused = fit_output_error(heater, u, y, [0.5], sigma=0.01)
    assert not refused.success and np.isnan(refused.theta).all() and "initial guess" in refused.message
