from dataclasses import dataclass

import numpy as np
import pytest
from conftest import augmented_trajectory, exact_cathode_pressure, exact_lti_outputs, random_input

import doe_mpc_cvx as dmc


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize(
    "params",
    [{}, {"V": 0.004, "c": 9e-7, "T": 330.0, "stoichiometry": 1.7, "u0": 120.0}, {"V": 0.03, "n_cells": 40}],
)
def test_sensitivities_match_central_differences_of_exact_simulation(seed, params):
    model = dmc.CathodeModel(**params)
    u = random_input(np.random.default_rng(seed), 400)
    y, psi = dmc.discretise(model).simulate(u)
    np.testing.assert_allclose(y[:, 0], exact_cathode_pressure(model, u), rtol=1e-12)
    for i, name in enumerate(model.param_names):
        h = model.parameter(name) * 1e-5
        y_plus = exact_cathode_pressure(model.with_parameters(**{name: model.parameter(name) + h}), u)
        y_minus = exact_cathode_pressure(model.with_parameters(**{name: model.parameter(name) - h}), u)
        fd = (y_plus - y_minus) / (2 * h)
        scale = np.max(np.abs(fd))
        assert np.max(np.abs(psi[:, i, 0] - fd)) / scale < 1e-6


def test_fisher_information_is_the_sum_of_squared_sensitivities(model, benchmark):
    h = model.V * 1e-5
    fd = (
        exact_cathode_pressure(model.with_parameters(V=model.V + h), benchmark)
        - exact_cathode_pressure(model.with_parameters(V=model.V - h), benchmark)
    ) / (2 * h)
    fi = dmc.fisher_information(model, benchmark, "V")
    assert fi == pytest.approx(np.sum(fd**2), rel=1e-6)
    assert dmc.fisher_information(model, benchmark, "V", sigma=10.0) == pytest.approx(fi / 100.0)
    assert dmc.fisher_information(model, benchmark, "V", relative=True) == pytest.approx(fi * model.V**2)


def test_fisher_matrix_is_symmetric_psd_and_holds_the_scalars(model, benchmark):
    fim = dmc.fisher_information(model, benchmark, ["c", "V"])
    assert fim.shape == (2, 2)
    np.testing.assert_allclose(fim, fim.T)
    assert np.all(np.linalg.eigvalsh(fim) >= -1e-9 * np.abs(fim).max())
    assert fim[1, 1] == pytest.approx(dmc.fisher_information(model, benchmark, "V"))
    assert fim[0, 0] == pytest.approx(dmc.fisher_information(model, benchmark, "c"))


def test_constant_input_carries_only_the_operating_point_information(model):
    # at the operating point psi_k = psi_0 for c and 0 for V (steady state)
    u = np.full(100, model.u0)
    psi0 = model.operating_point_sensitivity("c")[0]
    assert dmc.fisher_information(model, u, "c") == pytest.approx(100 * psi0**2)
    assert dmc.fisher_information(model, u, "V") == pytest.approx(0.0, abs=1e-20)


@dataclass(frozen=True)
class RandomMimo:
    """A random stable 3-state, 2-input, 2-output model with two parameters, for the matrix code paths."""

    a: float = 1.3
    b: float = 0.7
    seed: int = 7

    def _base(self):
        rng = np.random.default_rng(self.seed)
        return [rng.normal(size=s) for s in [(3, 3), (3, 3), (3, 2), (3, 2), (2, 3), (2, 3)]]

    def _ss(self, theta):
        a0, a1, b0, b1, c0, c1 = self._base()
        A = a0 - 4.0 * np.eye(3) + theta[0] * a1
        return dmc.StateSpace(A=A, B=b0 + theta[1] * b1, C=c0 + theta[0] * theta[1] * c1)

    @property
    def param_names(self):
        return ("a", "b")

    def parameter(self, name):
        return getattr(self, name)

    def state_space(self):
        return self._ss(np.array([self.a, self.b]))

    def state_space_derivative(self, name):
        _, a1, _, b1, _, c1 = self._base()
        if name == "a":
            return dmc.StateSpace(A=a1, B=np.zeros((3, 2)), C=self.b * c1)
        return dmc.StateSpace(A=np.zeros((3, 3)), B=b1, C=self.a * c1)

    def operating_point(self):
        return dmc.OperatingPoint(x0=np.zeros(3), u0=np.zeros(2), y0=np.zeros(2))

    def operating_point_sensitivity(self, name):
        return np.zeros(2)

    def with_parameters(self, **values):
        return RandomMimo(**{"a": self.a, "b": self.b, **values})


def test_matrix_code_paths_match_finite_differences_on_a_random_mimo_model():
    model = RandomMimo()
    u = np.random.default_rng(3).normal(size=(60, 2))
    _, psi = dmc.discretise(model, dt=0.05).simulate(u)
    theta = np.array([model.a, model.b])
    for i in range(2):
        h = np.zeros(2)
        h[i] = 1e-6
        plus, minus = (exact_lti_outputs(model._ss, theta + s * h, u, 0.05) for s in (1, -1))
        fd = (plus - minus) / 2e-6
        assert np.max(np.abs(psi[:, i] - fd)) / np.max(np.abs(fd)) < 1e-6


@pytest.mark.parametrize("param", ["c", "V"])
def test_condensed_predictions_equal_step_by_step_simulation(model, param):
    rng = np.random.default_rng(11)
    disc = dmc.discretise(model, param)
    aug = dmc.AugmentedModel.from_discrete(disc)
    horizon, start = 30, 40
    u = random_input(rng, start + horizon + 1)
    states, outputs = augmented_trajectory(disc, aug, u)
    pred = dmc.condense(aug, horizon)
    du = np.diff(np.concatenate([[u[start - 1]], u[start : start + horizon]]))
    y_pred = pred.F @ states[start] + pred.Phi @ du + pred.offset
    expected = outputs[start + 1 : start + 1 + horizon].ravel()
    np.testing.assert_allclose(y_pred, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())
    # and the augmented model itself reproduces the next state
    x_next = aug.A @ states[start] + aug.B @ du[:1]
    np.testing.assert_allclose(x_next, states[start + 1], rtol=1e-9, atol=1e-12 * np.abs(states).max())


def test_bad_inputs_are_refused_with_what_to_change(model):
    with pytest.raises(dmc.SignalError, match="not finite at sample 2"):
        dmc.fisher_information(model, [50.0, 51.0, float("nan")], "V")
    with pytest.raises(dmc.SignalError, match="unknown parameter"):
        dmc.fisher_information(model, [50.0], "T")
    with pytest.raises(dmc.SignalError, match="sigma"):
        dmc.fisher_information(model, [50.0], "V", sigma=0.0)
