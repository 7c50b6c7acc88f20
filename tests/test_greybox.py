"""The general grey-box API: complex-step derivatives against finite differences, noise covariance in the FIM."""

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import exact_lti_outputs

import doe_mpc_cvx as dmc

README = Path(__file__).resolve().parents[1] / "README.md"


def test_cathode_is_a_greybox_instance_whose_analytic_derivatives_match_the_complex_step(model):
    assert isinstance(model.greybox, dmc.GreyBoxModel)
    assert dmc.check_derivatives(model).ok(1e-6)
    automatic = dataclasses.replace(model.greybox, derivatives=None)  # derivatives by the complex step instead
    for name in model.param_names:
        d_auto, d_given = automatic.state_space_derivative(name), model.state_space_derivative(name)
        for attr in ("A", "B", "C"):
            np.testing.assert_allclose(getattr(d_auto, attr), getattr(d_given, attr), rtol=1e-13, atol=0)
        np.testing.assert_allclose(automatic.operating_point_sensitivity(name),
                                   model.operating_point_sensitivity(name), rtol=1e-13)


def random_mimo(seed: int) -> tuple[dmc.GreyBoxModel, callable]:
    """A random stable 3-state, 2-input, 2-output linear model, entries polynomial and rational in 2 parameters."""
    rng = np.random.default_rng(seed)
    a0, a1, b0, b1, c0, c1 = (rng.normal(size=s) for s in [(3, 3), (3, 3), (3, 2), (3, 2), (2, 3), (2, 3)])

    def matrices(th):
        return a0 - 4.0 * np.eye(3) + th[0] * a1, b0 + th[1] ** 2 * b1, c0 + th[0] / th[1] * c1

    model = dmc.GreyBoxModel.linear(matrices, {"a": 1.3, "b": 0.7}, n_inputs=2)
    return model, lambda th: dmc.StateSpace(*(np.asarray(m) for m in matrices(th)))


@pytest.mark.parametrize("seed", [0, 1])
def test_random_mimo_sensitivities_match_finite_differences_of_an_independent_simulation(seed):
    model, ss_fn = random_mimo(seed)
    assert np.all(np.linalg.eigvals(model.state_space().A).real < 0)
    assert dmc.check_derivatives(model).ok(1e-6)
    u = np.random.default_rng(seed + 10).normal(size=(80, 2))
    _, psi = dmc.output_sensitivities(model, u, dt=0.05)
    theta = model.theta
    for i in range(2):
        h = np.zeros(2)
        h[i] = 1e-6 * theta[i]
        fd = (exact_lti_outputs(ss_fn, theta + h, u, 0.05) - exact_lti_outputs(ss_fn, theta - h, u, 0.05)) / (2 * h[i])
        assert np.max(np.abs(psi[:, i] - fd)) / np.max(np.abs(fd)) < 1e-6


@pytest.fixture(scope="module")
def tank():
    return dmc.quadruple_tank()


def test_quadruple_tank_matches_johansson_and_its_derivatives_match_finite_differences(tank):
    op = tank.operating_point()
    np.testing.assert_allclose(op.y0, [12.4, 12.7], atol=0.2)  # Johansson 2000, operating point P-
    time_constants = np.sort(-1.0 / np.linalg.eigvals(tank.state_space().A).real)
    np.testing.assert_allclose(time_constants, [23.0, 30.0, 62.0, 90.0], rtol=0.02)
    assert dmc.check_derivatives(tank).ok(1e-6)


def test_nonlinear_sensitivities_match_finite_differences_of_the_nonlinear_simulation(tank):
    u = dmc.random_steps(120, [2.0, 2.0], [4.0, 4.0], 10.0, 30.0, [0.1, 0.1], [3.0, 3.0], seed=1, dt=1.0)
    y, psi = dmc.output_sensitivities(tank, u, dt=1.0)
    for i, name in enumerate(tank.param_names):
        h = 1e-6 * tank.parameter(name)
        plus, minus = (dmc.output_sensitivities(tank.with_parameters(**{name: tank.parameter(name) + s * h}), u,
                                                dt=1.0)[0] for s in (1, -1))
        fd = (plus - minus) / (2 * h)
        assert np.max(np.abs(psi[:, i] - fd)) / np.max(np.abs(fd)) < 1e-6, name
    # the outputs move away from the steady state and stay physical
    assert np.ptp(y, axis=0).min() > 0.5 and np.all(y > 0)


def test_fisher_matrix_with_a_noise_covariance_is_the_whitened_sum_of_outer_products(tank):
    u = dmc.random_steps(60, [2.0, 2.0], [4.0, 4.0], 5.0, 20.0, [0.1, 0.1], [3.0, 3.0], seed=2, dt=1.0)
    _, psi = dmc.output_sensitivities(tank, u, dt=1.0)
    cov = np.array([[0.04, 0.01], [0.01, 0.09]])
    expected = sum(p @ np.linalg.inv(cov) @ p.T for p in psi)  # psi_k is (P, p): sum Psi_k' Sigma^-1 Psi_k
    fim = dmc.fisher_information(tank, u, list(tank.param_names), sigma=cov, dt=1.0)
    np.testing.assert_allclose(fim, expected, rtol=1e-10)
    per_output = dmc.fisher_information(tank, u, ["a1", "gamma1"], sigma=[0.2, 0.3], dt=1.0)
    idx = [0, 4]
    np.testing.assert_allclose(per_output, sum(p[idx] @ np.diag([1 / 0.04, 1 / 0.09]) @ p[idx].T for p in psi),
                               rtol=1e-10)
    with pytest.raises(dmc.SignalError, match="positive definite"):
        dmc.fisher_information(tank, u, "a1", sigma=np.array([[1.0, 2.0], [2.0, 1.0]]), dt=1.0)


def test_user_errors_are_refused_with_what_to_change():
    with pytest.raises(dmc.ModelError, match="expected"):
        dmc.GreyBoxModel.nonlinear(lambda x, u, th: x[:1], lambda x, th: x, {"a": 1.0}, u0=1.0, x0=[1.0, 1.0])
    with pytest.raises(dmc.ModelError, match="no steady state"):
        dmc.GreyBoxModel.nonlinear(lambda x, u, th: x * 0 + th[0], lambda x, th: x, {"a": 1.0}, u0=1.0, x0=[1.0])
    with pytest.raises(dmc.ModelError, match="unknown parameter"):
        dmc.quadruple_tank().with_parameters(a9=1.0)


def test_readme_user_model_runs_as_printed_and_beats_a_constant_input(capsys):
    text = README.read_text()
    block = re.search(r"## Your own model.*?```python\n(.*?)```", text, re.S).group(1)
    assert len(block.strip().splitlines()) < 30
    namespace: dict = {}
    exec(compile(block, "README-your-own-model", "exec"), namespace)
    res, model = namespace["res"], namespace["model"]
    assert res.solver_failures == 0
    assert "derivative check" in capsys.readouterr().out
    lo, hi = model.default_limits().outputs(2)
    assert np.all(res.y >= lo - 1e-6) and np.all(res.y <= hi + 1e-6)
    constant = np.full((res.n_steps, 1), model.operating_point().u0[0])
    fim_constant = dmc.fisher_information(model, constant, ["a1", "a2"], dt=1.0)
    assert np.linalg.slogdet(res.fim)[1] > np.linalg.slogdet(fim_constant)[1] + 0.5
