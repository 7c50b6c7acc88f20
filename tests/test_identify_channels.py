"""Identification of models of several inputs and outputs, and the covariance each fit reports.

The references are independent of the fit: the truth the data were made from, the inverse Fisher information of
:func:`~doe_mpc_cvx.fisher_information` (step-by-step sensitivities, not the fit's impulse responses), and the
spread of the estimates over noise realisations.
"""

from __future__ import annotations

import numpy as np
import pytest

import doe_mpc_cvx as dmc
from doe_mpc_cvx.analysis.identify import fit_output_error, monte_carlo
from doe_mpc_cvx.studies.cache import EntryCache, MonteCarloCache

THETA = {"a": 0.5, "b": 0.8, "k": 1.5}
SIGMA = np.array([0.02, 0.05])  # one standard deviation per output (mV)
CORRELATED = np.array([[4e-4, 6e-4], [6e-4, 25e-4]])  # the same standard deviations, correlation 0.6


def two_by_two(theta: dict[str, float] = THETA) -> dmc.GreyBoxModel:
    """Two coupled first-order channels, two inputs and both states measured; ``k`` is the gain of input 1."""
    info = dmc.ModelInfo(("i1", "i2"), ("v1", "v2"), ("mA", "mA"), ("mV", "mV"), sample_time_s=0.5,
                         limits=dmc.Limits(-1.0, 1.0, 0.5))

    def matrices(th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array([[-th[0], 0.2], [0.1, -th[1]]]), np.array([[th[2], 0.0], [0.3, 1.0]]), np.eye(2)

    return dmc.GreyBoxModel.linear(matrices, theta, n_inputs=2, info=info)


def steps(rng: np.random.Generator, n_steps: int = 40, dwell: int = 10) -> np.ndarray:
    """Random input steps (N, 2) in [-1, 1]."""
    return rng.uniform(-1.0, 1.0, (n_steps, 2)).repeat(dwell, axis=0)


def noisy(model: dmc.GreyBoxModel, u: np.ndarray, std: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    y, _ = dmc.output_sensitivities(model, u)
    return y + std * rng.standard_normal(y.shape)


def inverse_fisher(model: dmc.GreyBoxModel, fit: dmc.Fit, u: np.ndarray, sigma: object) -> np.ndarray:
    """``FIM^-1`` at the estimate by :func:`dmc.fisher_information`."""
    at_estimate = model.with_parameters(**dict(zip(fit.params, fit.theta.tolist(), strict=True)))
    return np.linalg.inv(dmc.fisher_information(at_estimate, u, list(fit.params), sigma=sigma))


def assert_same_covariance(cov: np.ndarray, ref: np.ndarray, rtol: float = 1e-6) -> None:
    """Equal to ``rtol``: the variances relatively, the covariances relative to their standard deviations."""
    std = np.sqrt(np.diag(ref))
    np.testing.assert_allclose(np.diag(cov), np.diag(ref), rtol=rtol)
    np.testing.assert_allclose(cov / np.outer(std, std), ref / np.outer(std, std), rtol=0, atol=rtol)


def test_a_two_input_two_output_model_is_recovered_within_its_standard_errors() -> None:
    rng = np.random.default_rng(0)
    model, u = two_by_two(), steps(rng)
    truth = np.array(list(THETA.values()))
    exact = fit_output_error(model, u, dmc.output_sensitivities(model, u)[0], truth * [1.3, 0.7, 1.2])
    assert exact.success
    np.testing.assert_allclose(exact.theta, truth, rtol=1e-9)
    fit = fit_output_error(model, u, noisy(model, u, SIGMA, rng), truth * [1.3, 0.7, 1.2], sigma=SIGMA)
    assert fit.success
    assert np.all(np.abs(fit.theta - truth) < 3 * fit.std_errors)
    assert np.all(fit.std_errors < 0.01 * truth)  # informative data: the bound means something
    assert fit.residual_std == pytest.approx(1.0, abs=0.1)  # sigma is the true noise level
    frame = fit.to_frame()
    assert frame["param"].tolist() == list(THETA)
    np.testing.assert_array_equal(frame["std_error"], fit.std_errors)
    np.testing.assert_allclose(frame["std_error_rel_pct"], 100 * fit.std_errors / fit.theta)


@pytest.mark.parametrize("sigma", [SIGMA, CORRELATED], ids=["per-output", "covariance"])
def test_the_covariance_is_the_inverse_fisher_information_at_the_estimate(sigma) -> None:
    rng = np.random.default_rng(1)
    model, u = two_by_two(), steps(rng)
    y = noisy(model, u, SIGMA, rng)
    fit = fit_output_error(model, u, y, [0.6, 0.7, 1.2], sigma=sigma)
    assert fit.success
    assert_same_covariance(fit.covariance, inverse_fisher(model, fit, u, sigma))
    np.testing.assert_array_equal(fit.std_errors, np.sqrt(np.diag(fit.covariance)))


def test_monte_carlo_reported_standard_errors_match_the_spread_and_the_bound(tmp_path) -> None:
    """50 realisations of correlated noise: the spread is the CRB and the mean reported standard error within the
    sampling error of a standard deviation (~10 %); the reported errors are the CRB at nearby estimates. The
    standard errors are cached with the estimates."""
    model, u, cache = two_by_two(), steps(np.random.default_rng(2)), MonteCarloCache(EntryCache(tmp_path))
    res = monte_carlo(model, u, 50, sigma=CORRELATED, seed=5, n_workers=1, cache=cache)
    assert res.n_failed == 0
    again = monte_carlo(model, u, 50, sigma=CORRELATED, seed=5, n_workers=1, cache=cache)
    assert again.from_cache and not res.from_cache
    np.testing.assert_array_equal(again.std_errors, res.std_errors)
    np.testing.assert_allclose(res.std_error_mean / res.std, 1.0, atol=0.25)
    np.testing.assert_allclose(res.std / res.crb, 1.0, atol=0.25)
    np.testing.assert_allclose(res.std_error_mean, res.crb, rtol=0.02)
    np.testing.assert_allclose(res.fim, dmc.fisher_information(model, u, list(THETA), sigma=CORRELATED))
    frame = res.to_frame()
    np.testing.assert_array_equal(frame["std_error_mean"], res.std_error_mean)
    assert frame.columns.tolist().index("std_error_mean") == frame.columns.tolist().index("std") + 1


def test_a_nonlinear_model_of_two_outputs_is_fitted_by_its_own_equations() -> None:
    """The quadruple tank (two pumps, two measured levels, nonlinear): its four outlet areas from noisy levels."""
    rng = np.random.default_rng(3)
    plant = dmc.quadruple_tank()
    params = ("a1", "a2", "a3", "a4")
    truth = np.array([plant.parameter(p) for p in params])
    u = plant.operating_point().u0 + 0.5 * steps(rng, 30)
    y, _ = dmc.output_sensitivities(plant, u, params)
    guess = truth * [1.2, 0.85, 1.1, 0.9]
    exact = fit_output_error(plant, u, y, guess, params)
    assert exact.success
    np.testing.assert_allclose(exact.theta, truth, rtol=1e-7)
    fit = fit_output_error(plant, u, y + 0.05 * rng.standard_normal(y.shape), guess, params, sigma=0.05)
    assert fit.success
    assert np.all(np.abs(fit.theta - truth) < 3 * fit.std_errors)
    assert_same_covariance(fit.covariance, inverse_fisher(plant, fit, u, 0.05))


def test_an_unknown_noise_level_is_estimated_from_the_residuals() -> None:
    rng = np.random.default_rng(4)
    model, u = two_by_two(), steps(rng)
    y = noisy(model, u, np.full(2, 0.03), rng)
    fit = fit_output_error(model, u, y, [0.6, 0.7, 1.2], sigma=None)
    unit = fit_output_error(model, u, y, [0.6, 0.7, 1.2])
    np.testing.assert_array_equal(fit.theta, unit.theta)  # the estimate of sigma = 1
    assert fit.residual_std == pytest.approx(0.03, rel=0.06)  # 800 residuals: the sampling error is 2.5 %
    dof = y.size - len(THETA)
    assert fit.residual_std**2 == pytest.approx(np.sum((y - dmc.output_sensitivities(
        model.with_parameters(**dict(zip(fit.params, fit.theta.tolist(), strict=True))), u)[0]) ** 2) / dof,
        rel=1e-9)
    assert_same_covariance(fit.covariance, fit.residual_std**2 * inverse_fisher(model, fit, u, 1.0))
    with pytest.raises(dmc.SignalError, match="more measurements than parameters"):
        fit_output_error(model, u[:1], y[:1], [0.6, 0.7, 1.2], sigma=None)


def test_parameters_the_data_do_not_see_get_infinite_standard_errors() -> None:
    """``d`` enters no matrix and ``k1 k2`` is one gain: ``a`` keeps its bound in the model of ``a`` and the gain."""
    info = dmc.ModelInfo(("i",), ("v",), ("mA",), ("mV",), sample_time_s=0.5, limits=dmc.Limits(-1.0, 1.0, 0.5))

    def matrices(th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array([[-th[0]]]), np.array([[th[1] * th[2]]]), np.array([[1.0]])

    model = dmc.GreyBoxModel.linear(matrices, {"a": 0.5, "k1": 1.0, "k2": 2.0, "d": 3.0}, n_inputs=1, info=info)
    rng = np.random.default_rng(6)
    u = rng.uniform(-1.0, 1.0, 20).repeat(10)
    y = dmc.output_sensitivities(model, u)[0][:, 0] + 0.01 * rng.standard_normal(u.size)
    fit = fit_output_error(model, u, y, [0.5, 1.0, 2.0, 3.0], sigma=0.01)
    assert np.isinf(fit.std_errors[1:]).all() and np.isfinite(fit.std_errors[0])
    assert np.isinf(fit.covariance[1:]).all() and np.isinf(fit.covariance[:, 1:]).all()
    at_estimate = model.with_parameters(**dict(zip(fit.params, fit.theta.tolist(), strict=True)))
    bound = np.linalg.inv(dmc.fisher_information(at_estimate, u, ["a", "k1"], sigma=0.01))[0, 0]  # k2 known
    assert fit.covariance[0, 0] == pytest.approx(bound, rel=1e-6)


def test_inconsistent_data_and_noise_are_refused() -> None:
    rng = np.random.default_rng(7)
    model, u = two_by_two(), steps(rng, 4)
    y = noisy(model, u, SIGMA, rng)
    with pytest.raises(dmc.SignalError, match=r"one measurement per input, of shape \(40, 2\)"):
        fit_output_error(model, u, y[:, 0], [0.5, 0.8, 1.5])
    with pytest.raises(dmc.SignalError, match="input sequence has shape"):
        fit_output_error(model, u[:, 0], y, [0.5, 0.8, 1.5])
    with pytest.raises(dmc.SignalError, match="sigma has shape"):
        fit_output_error(model, u, y, [0.5, 0.8, 1.5], sigma=[0.1, 0.2, 0.3])
    with pytest.raises(dmc.SignalError, match="not positive definite"):
        monte_carlo(model, u, 2, sigma=[[1.0, 2.0], [2.0, 1.0]], n_workers=1)
