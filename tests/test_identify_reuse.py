"""What the identification computes once and reuses gives the numbers of the plain computation, exactly.

The fits of the Monte Carlo evaluate one input at many parameter values: the input's FFT is taken once per fit
(:class:`~doe_mpc_cvx.maths.responses.InputTransform`), a model's parameter derivatives once per model, and a
cathode is re-parametrised without rebuilding its grey-box model. Each is checked here against the computation
without it, bit for bit (the study tables are compared exactly).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.optimize
from conftest import random_input

import doe_mpc_cvx as dmc
from doe_mpc_cvx.analysis.identify import FIT_TOLERANCE, _OutputError, fit_output_error
from doe_mpc_cvx.errors import SignalError
from doe_mpc_cvx.maths.responses import impulse_responses, input_transform
from doe_mpc_cvx.models import OperatingPoint

PARAMS = ("c", "V")
MODEL = dmc.CathodeModel(c=5.1e-7, V=0.012)


def plain_response(model: dmc.CathodeModel, theta: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outputs and sensitivities at ``theta`` the plain way: a new model, its discretisation, the raw input."""
    fresh = dmc.CathodeModel(**(dataclasses.asdict(model) | dict(zip(PARAMS, theta.tolist(), strict=True))))
    return impulse_responses(dmc.discretise(fresh, PARAMS, 0.1), u.size).respond(u)


def test_a_fit_equals_the_fit_on_plain_responses() -> None:
    rng = np.random.default_rng(11)
    u = random_input(rng, 500)
    y_meas = plain_response(MODEL, np.array([MODEL.c, MODEL.V]), u)[0][:, 0] + 100.0 * rng.standard_normal(500)
    theta0 = np.array([MODEL.c, MODEL.V]) * np.array([1.2, 0.8])

    def residuals(z: np.ndarray) -> np.ndarray:
        return (plain_response(MODEL, z * theta0, u)[0][:, 0] - y_meas) / 100.0

    def jacobian(z: np.ndarray) -> np.ndarray:
        return plain_response(MODEL, z * theta0, u)[1][:, :, 0] * theta0 / 100.0

    ref = scipy.optimize.least_squares(residuals, np.ones(2), jac=jacobian, method="lm", x_scale="jac",
                                       xtol=FIT_TOLERANCE, ftol=FIT_TOLERANCE, gtol=FIT_TOLERANCE)
    fit = fit_output_error(MODEL, u, y_meas, theta0, PARAMS, 100.0, 0.1)
    assert ref.success and fit.success
    np.testing.assert_array_equal(fit.theta, ref.x * theta0)
    assert (fit.cost, fit.nfev) == (ref.cost, ref.nfev)


@pytest.mark.parametrize("n", [1, 2, 3, 5, 64, 65])
def test_responses_to_a_shared_transform_equal_those_to_the_input(n) -> None:
    # also short and odd lengths, where the in-place doubling of the Markov columns stops between powers of two
    u = random_input(np.random.default_rng(n), n)
    transform = input_transform(u, np.array([MODEL.u0]))
    for c, v in [(4e-7, 0.009), (5.5e-7, 0.013), (MODEL.c, MODEL.V)]:
        resp = impulse_responses(dmc.discretise(MODEL.with_parameters(c=c, V=v), PARAMS, 0.1), n)
        y, psi = resp.respond(u)
        y2, psi2 = resp.respond(transform)
        np.testing.assert_array_equal(y2, y)
        np.testing.assert_array_equal(psi2, psi)
        y_sim, psi_sim = dmc.discretise(MODEL.with_parameters(c=c, V=v), PARAMS, 0.1).simulate(u)
        np.testing.assert_allclose(y, y_sim, rtol=1e-12)
        np.testing.assert_allclose(psi, psi_sim, rtol=1e-10, atol=1e-10 * np.abs(psi_sim).max())


def test_a_transform_about_another_operating_input_is_refused() -> None:
    resp = impulse_responses(dmc.discretise(MODEL, PARAMS, 0.1), 10)
    with pytest.raises(SignalError, match="u0"):
        resp.respond(input_transform(np.full(10, 60.0), np.array([40.0])))


@dataclasses.dataclass(frozen=True)
class MovingInput:
    """A cathode whose operating current moves with ``c`` (a user model of the protocol where the parameters
    shift ``u0``: the fit must transform its input again)."""

    base: dmc.CathodeModel

    param_names = PARAMS

    def parameter(self, name: str) -> float:
        return self.base.parameter(name)

    def state_space(self) -> dmc.StateSpace:
        return self.base.state_space()

    def state_space_derivative(self, name: str) -> dmc.StateSpace:
        return self.base.state_space_derivative(name)

    def operating_point(self) -> OperatingPoint:
        return self.base.operating_point()

    def operating_point_sensitivity(self, name: str) -> np.ndarray:
        return self.base.operating_point_sensitivity(name)

    def with_parameters(self, **values: float) -> MovingInput:
        return MovingInput(self.base.with_parameters(**values, u0=50.0 + 1e8 * (values["c"] - 4.665e-7)))


def test_parameters_that_move_the_operating_input_get_their_own_transform() -> None:
    u = random_input(np.random.default_rng(2), 300)
    model = MovingInput(MODEL)
    y_meas = np.full(300, 1.1e5)
    scale = np.array([MODEL.c, MODEL.V])
    problem = _OutputError(model, PARAMS, u[:, None], y_meas[:, None], 100.0, 0.1, scale)
    for z in ([1.0, 1.0], [0.9, 1.1], [1.2, 0.95]):
        moved = model.with_parameters(**dict(zip(PARAMS, (np.array(z) * scale).tolist(), strict=True)))
        y, _ = impulse_responses(dmc.discretise(moved, PARAMS, 0.1), 300).respond(u)
        np.testing.assert_array_equal(problem.residuals(np.array(z)), (y[:, 0] - y_meas) / 100.0)


def test_a_reparametrised_cathode_equals_a_new_one() -> None:
    model = dmc.CathodeModel(T=350.0)
    assert model.greybox.param_names == PARAMS  # built: with_parameters re-parametrises it
    for values in ({"c": 4.2e-7, "V": 0.011}, {"V": 0.008}, {"T": 330.0}, {"c": 6e-7, "u0": 80.0}):
        copy, fresh = model.with_parameters(**values), dmc.CathodeModel(**(dataclasses.asdict(model) | values))
        assert ("greybox" in copy.__dict__) == (set(values) <= set(PARAMS))  # re-parametrised, or built anew
        a, b = dmc.discretise(copy, PARAMS, 0.1), dmc.discretise(fresh, PARAMS, 0.1)
        for f in dataclasses.fields(a):
            np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name), err_msg=f"{values} {f.name}")


def test_linear_derivatives_are_computed_once_per_model_and_read_only() -> None:
    calls = []

    def matrices(th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array([[-th[0]]]), np.array([[th[1]]]), np.array([[1.0]])

    def derivatives(th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        calls.append(th.copy())
        return (np.array([[[-1.0]], [[0.0]]]), np.array([[[0.0]], [[1.0]]]), np.zeros((2, 1, 1)),
                np.zeros((2, 1)))

    model = dmc.GreyBoxModel.linear(matrices, {"a": 2.0, "b": 3.0}, n_inputs=1, derivatives=derivatives)
    disc = dmc.discretise(model, ["a", "b"], dt=0.1)
    assert len(calls) == 1
    np.testing.assert_allclose(disc.Ad_th[0], -0.1 * np.exp(-0.2), rtol=1e-12)  # d exp(-a dt)/da
    with pytest.raises(ValueError, match="read-only"):
        model.state_space_derivative("a").A[0, 0] = 5.0
    other = model.with_parameters(a=1.0)
    other.state_space_derivative("b")
    assert len(calls) == 2 and calls[-1].tolist() == [1.0, 3.0]
