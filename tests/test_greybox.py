"""The general grey-box API: complex-step derivatives against finite differences, noise covariance in the FIM."""

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import exact_lti_outputs

import doe_mpc_cvx as dmc

# its module fixtures are built once: the whole file runs on one xdist worker (make test: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("greybox")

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


def random_nonlinear(seed: int, vectorized: bool) -> dmc.GreyBoxModel:
    """A random stable 3-state, 2-input, 2-output nonlinear model in 3 parameters, written to broadcast over a batch
    of points (matrix products act on the rows, parameters multiply whole rows)."""
    rng = np.random.default_rng(seed)
    a0, a1 = -2.0 * np.eye(3) + 0.3 * rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    b0, c0 = rng.normal(size=(3, 2)), rng.normal(size=(2, 3))

    def f(x, u, th):
        return a0 @ x - th[0] * x**3 + th[1] * (a1 @ np.sin(x)) + (b0 @ u) * np.exp(-th[2] * x[0])

    def g(x, th):
        return c0 @ x + th[0] * x[:2] ** 2

    return dmc.GreyBoxModel.nonlinear(f, g, {"k": 0.5, "s": 0.8, "e": 0.3}, u0=[0.4, -0.2], x0=[0.0, 0.0, 0.0],
                                      vectorized=vectorized)


def _assert_close(actual, expected, rtol):
    """Equal to ``rtol`` relative to the largest entry of ``expected`` (entries can be exactly zero)."""
    scale = max(np.abs(expected).max(initial=0.0), 1e-300)
    assert np.abs(np.asarray(actual) - expected).max(initial=0.0) <= rtol * scale


@pytest.mark.parametrize("which", ["quadtank", "random"])
def test_batched_derivatives_equal_the_point_by_point_ones(which):
    fast = dmc.quadruple_tank() if which == "quadtank" else random_nonlinear(3, vectorized=True)
    slow = dataclasses.replace(fast, vectorized=False)
    assert fast.vectorized and not slow.vectorized
    rng = np.random.default_rng(7)
    n, m, n_p = fast.operating_point().x0.size, fast.u0.size, len(fast.param_names)
    u = fast.u0 * (1.0 + 0.3 * np.sin(np.arange(100)[:, None] / np.array([7.0, 11.0])))
    for batched, looped in zip(fast.simulate(u, 1.0), slow.simulate(u, 1.0), strict=True):  # y, psi, states
        _assert_close(batched, looped, 1e-12)
    _assert_close(fast.steady_state_sensitivity(), slow.steady_state_sensitivity(), 1e-12)
    x = fast.operating_point().x0 * (1.0 + 0.05 * rng.normal(size=n))
    u_k = fast.u0 * (1.0 + 0.1 * rng.normal(size=m))
    xi = rng.normal(size=(n_p, n))
    (ss_b, d_b), (ss_l, d_l) = fast.linearise(x, u_k, xi), slow.linearise(x, u_k, xi)
    for attr in ("A", "B", "C"):
        _assert_close(getattr(ss_b, attr), getattr(ss_l, attr), 1e-12)  # complex steps: exact either way
        # central differences of complex steps: the rounding of the batch is divided by the difference step
        _assert_close(getattr(d_b, attr), getattr(d_l, attr), 1e-8)
    (x_b, xi_b), (x_l, xi_l) = fast.rk4_step(x, u_k, 1.0, xi), slow.rk4_step(x, u_k, 1.0, xi)
    _assert_close(x_b, x_l, 1e-14)
    _assert_close(xi_b, xi_l, 1e-13)


def test_a_vectorized_rk4_step_calls_f_once_per_stage_for_the_state_and_all_its_sensitivities():
    for vectorized, calls_per_stage in ((True, 1), (False, 4)):  # 3 parameters: the state and 3 complex steps
        model = random_nonlinear(3, vectorized)
        x0, xi0 = model.operating_point().x0, model.steady_state_sensitivity()
        calls: list[tuple[int, ...]] = []
        counting = dataclasses.replace(model, f=lambda x, u, th, f=model.f, log=calls: log.append(np.shape(x)) or
                                       f(x, u, th))
        counting.rk4_step(x0, model.u0, 1.0, xi0)
        assert len(calls) == 4 * model.substeps * calls_per_stage
        assert set(calls) == ({(3, 4)} if vectorized else {(3,)})


def test_batched_sensitivities_of_a_random_model_match_finite_differences_of_its_simulation():
    model = random_nonlinear(3, vectorized=True)
    u = model.u0 + 0.3 * np.sign(np.sin(np.arange(60)[:, None] / np.array([5.0, 8.0])))
    y, psi, _ = model.simulate(u, 0.5)
    assert np.ptp(y, axis=0).min() > 0.05
    for i, name in enumerate(model.param_names):
        h = 1e-6 * model.parameter(name)
        plus, minus = (model.with_parameters(**{name: model.parameter(name) + s * h}).simulate(u, 0.5)[0]
                       for s in (1, -1))
        fd = (plus - minus) / (2 * h)
        assert np.max(np.abs(psi[:, i] - fd)) / np.max(np.abs(fd)) < 1e-6, name
    assert dmc.check_derivatives(model).ok(1e-6)


@pytest.mark.parametrize("f, g, problem", [
    (lambda x, u, th: np.array([u[0] - th[0] * x[0], 1.0]) - x, lambda x, th: x,
     "f(x (n, 3), u (m, 3), theta (P, 3)) raised ValueError"),  # a constant row: a ragged array for a batch
    (lambda x, u, th: u[0] - th[0] * x + 0.1 * np.mean(x), lambda x, th: x, "differ"),  # mixes the columns
    (lambda x, u, th: u[0] - th[0] * x, lambda x, th: np.ravel(x)[:2], "g(x (n, 3), theta (P, 3)) returned shape (2,)"),
])
def test_vectorized_functions_that_do_not_broadcast_are_refused_with_what_to_change(f, g, problem):
    args = ({"a": 1.0}, 1.0, [1.0, 1.0])
    dmc.GreyBoxModel.nonlinear(f, g, *args)  # fine point by point
    with pytest.raises(dmc.ModelError, match="the functions do not broadcast") as err:
        dmc.GreyBoxModel.nonlinear(f, g, *args, vectorized=True)
    assert problem in str(err.value) and "drop vectorized=True" in str(err.value)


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
