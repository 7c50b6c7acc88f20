"""The state estimators: the linear Kalman filter's feedthrough, the innovation gate and its reset, the extended
Kalman filter against the linear one and on a nonlinear heater.

Oracles: the linear filter on the exact discretisation of the same model (for the extended filter), a plain Kalman
filter written here on an independent discretisation (``expm([[A, B], [0, 0]] dt)``) that skips the readings it is
told to (for the gate), and the true simulated state.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import scipy.linalg

import doe_mpc_cvx as dmc
from doe_mpc_cvx.control.estimator import (
    RESET_AFTER,
    ExtendedKalmanFilter,
    KalmanFilter,
    OutputDisturbanceFilter,
    filter_for,
    gate_threshold,
)
from doe_mpc_cvx.errors import ControllerError

# a two-state linear plant, input into the unmeasured state 0, output state 1 (C is not invertible)
A = np.array([[-0.5, 0.25], [0.25, -0.3]])
B = np.array([[1.0], [0.0]])
C = np.array([[0.0, 1.0]])
U0 = 2.0
X0 = -np.linalg.solve(A, B[:, 0] * U0)  # the steady state of U0 of dx/dt = A x + B u (absolute)
DT = 0.2
SIGMA = 0.05  # output noise standard deviation
Q_X = 1e-3 * np.eye(2)  # state noise, so that the readings do correct the state


def linear_model(d: np.ndarray | None = None) -> dmc.GreyBoxModel:
    """The plant as a linear deviation model around (X0, U0, C X0 + D U0) (optionally with a feedthrough D)."""
    y0 = C @ X0 + (0.0 if d is None else d @ [U0])

    def matrices(th):
        return (th[0] * A, B, C) if d is None else (th[0] * A, B, C, d)

    return dmc.GreyBoxModel.linear(matrices, {"a": 1.0}, n_inputs=1, operating_point=lambda th: (X0, y0), u0=U0)


def nonlinear_form(d: np.ndarray | None = None) -> dmc.GreyBoxModel:
    """The same plant written as ``GreyBoxModel.nonlinear``: ``f = A x + B u``, ``g = C x (+ D u)`` (absolute)."""
    def f(x, u, th):
        return th[0] * (A @ x) + B @ u

    def g(x, th):
        return C @ x

    def g_u(x, u, th):
        return C @ x + d @ u

    return dmc.GreyBoxModel.nonlinear(f, g if d is None else g_u, {"a": 1.0}, u0=U0, x0=X0, substeps=20,
                                      vectorized=True)  # f and g broadcast over columns: one call per stage


def exact_zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Ad, Bd)`` from ``expm([[A, B], [0, 0]] dt)`` (not the package's block exponential of eq. 6)."""
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = a, b
    e = scipy.linalg.expm(block * dt)
    return e[:n, :n], e[:n, n:]


def experiment(n_samples: int, seed: int, d: np.ndarray | None = None, noise: float = SIGMA
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inputs ``u_0 .. u_(N-2)``, true absolute states ``x_0 .. x_(N-1)`` and measured outputs ``y_0 .. y_(N-1)``
    of the plant from its steady state; ``y_k`` sees ``u_(k-1)`` (``U0`` at ``k = 0``)."""
    rng = np.random.default_rng(seed)
    ad, bd = exact_zoh(A, B, DT)
    u = rng.uniform(0.0, 4.0, (n_samples - 1, 1))
    x = np.empty((n_samples, 2))
    x[0] = X0
    for k in range(1, n_samples):
        x[k] = X0 + ad @ (x[k - 1] - X0) + bd @ (u[k - 1] - U0)
    held = np.vstack([[U0], u])
    y = x @ C.T + (0.0 if d is None else held @ d.T) + noise * rng.standard_normal((n_samples, 1))
    return u, x, y


def run(filt: OutputDisturbanceFilter, u: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
    """The filter over a record: ``update(None, y_0)``, then ``update(u_(k-1), y_k)``; estimates per sample."""
    out: dict[str, list] = {"x": [], "y": [], "d": [], "nis": [], "rejected": [], "resets": []}
    for k in range(y.shape[0]):
        x_hat, y_hat = filt.update(None if k == 0 else u[k - 1], y[k])
        for key, value in (("x", x_hat), ("y", y_hat), ("d", filt.disturbance), ("nis", filt.last_nis),
                           ("rejected", filt.rejected), ("resets", filt.resets)):
            out[key].append(value)
    return {key: np.array(value) for key, value in out.items()}


def reference_filter(u: np.ndarray, y: np.ndarray, r: float, q_d: float, q_x: np.ndarray,
                     skip: set[int] = frozenset()) -> np.ndarray:
    """A plain Kalman filter of ``[x~, d]`` (standard covariance update ``(I - K H) P``) on :func:`exact_zoh`,
    that only predicts over the samples in ``skip``; absolute state estimates per sample."""
    ad, bd = exact_zoh(A, B, DT)
    y0 = C @ X0
    f = scipy.linalg.block_diag(ad, 1.0)
    h = np.hstack([C, [[1.0]]])
    q = scipy.linalg.block_diag(q_x, q_d)
    z, p = np.zeros(3), scipy.linalg.block_diag(q_x, r + q_d)
    estimates = []
    for k in range(y.shape[0]):
        if k > 0:
            z = f @ z + np.concatenate([bd @ (u[k - 1] - U0), [0.0]])
            p = f @ p @ f.T + q
        if k not in skip:
            gain = p @ h.T / (h @ p @ h.T + r)
            z = z + gain @ (y[k] - y0 - h @ z)
            p = (np.eye(3) - gain @ h) @ p
        estimates.append(X0 + z[:2])
    return np.array(estimates)


def linear_filter(d: np.ndarray | None = None, **kwargs) -> KalmanFilter:
    model = linear_model(d)
    return KalmanFilter.for_model(dmc.discretise(model, dt=DT), X0, SIGMA, state_noise=Q_X, **kwargs)


def extended_filter(d: np.ndarray | None = None, **kwargs) -> ExtendedKalmanFilter:
    return ExtendedKalmanFilter.for_model(nonlinear_form(d), DT, SIGMA, state_noise=Q_X, **kwargs)


FILTERS = {"kalman": linear_filter, "extended": extended_filter}


def test_the_extended_filter_on_a_linear_model_gives_the_linear_filters_estimates():
    u, _, y = experiment(150, seed=1)
    y[40] += 1e3  # one glitch and a real offset from sample 90: the gate and the reset take the same path
    y[90:] += 30 * SIGMA
    linear, extended = run(linear_filter(), u, y), run(extended_filter(), u, y)
    assert linear["rejected"][-1] == RESET_AFTER + 1 and linear["resets"][-1] == 1
    for key in ("rejected", "resets"):
        np.testing.assert_array_equal(extended[key], linear[key])
    for key in ("x", "y", "d"):
        np.testing.assert_allclose(extended[key], linear[key], rtol=0, atol=1e-8)
    np.testing.assert_allclose(extended["nis"], linear["nis"], rtol=1e-6)


@pytest.mark.parametrize("kind", FILTERS)
def test_the_feedthrough_is_in_the_filtered_output_and_the_state_is_exact_on_noise_free_data(kind):
    d = np.array([[0.5]])
    u, x, y = experiment(80, seed=2, d=d, noise=0.0)
    est = run(FILTERS[kind](d), u, y)
    np.testing.assert_allclose(est["x"], x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(est["y"], y, rtol=0, atol=1e-9)
    np.testing.assert_allclose(est["d"], 0.0, atol=1e-9)
    assert est["rejected"][-1] == 0
    if kind == "kalman":  # the same data without the D term in the filter: the state estimate goes wrong
        filt = linear_filter(d)
        filt = KalmanFilter.for_model(dataclasses.replace(filt.disc, D=np.zeros((1, 1))), X0, SIGMA, state_noise=Q_X)
        assert np.abs(run(filt, u, y)["x"] - x).max() > 1e-2


@pytest.mark.parametrize("glitch", [3.4e38, 1e9])
@pytest.mark.parametrize("kind", FILTERS)
def test_one_absurd_reading_is_rejected_and_the_filter_only_predicts_over_it(kind, glitch):
    u, _, y = experiment(120, seed=3)
    k_glitch = 50
    clean = run(FILTERS[kind](), u, y)
    y_glitch = y.copy()
    y_glitch[k_glitch] = glitch
    est = run(FILTERS[kind](), u, y_glitch)
    assert clean["rejected"][-1] == 0
    assert est["rejected"][k_glitch - 1] == 0 and est["rejected"][k_glitch] == 1 and est["rejected"][-1] == 1
    assert est["nis"][k_glitch] > gate_threshold(1) and est["resets"][-1] == 0
    np.testing.assert_array_equal(est["x"][:k_glitch], clean["x"][:k_glitch])
    skipped = reference_filter(u, y, SIGMA**2, 0.01 * (SIGMA**2 + 1e-12), Q_X, skip={k_glitch})
    np.testing.assert_allclose(est["x"][k_glitch:], skipped[k_glitch:], rtol=0, atol=1e-9)
    assert np.abs(est["x"][k_glitch + 1] - clean["x"][k_glitch + 1]).max() < 3 * SIGMA


def test_the_reference_filter_is_the_package_filter_on_clean_data():
    """The oracle of the gate test, checked once where both use every reading."""
    u, _, y = experiment(120, seed=3)
    q_d = 0.01 * (SIGMA**2 + 1e-12)
    np.testing.assert_allclose(run(linear_filter(), u, y)["x"], reference_filter(u, y, SIGMA**2, q_d, Q_X),
                               rtol=0, atol=1e-10)


@pytest.mark.parametrize("kind", FILTERS)
def test_a_real_step_of_the_output_offset_is_taken_after_a_run_of_rejections(kind):
    u, x, y = experiment(140, seed=4)
    k_step, offset = 60, 40 * SIGMA
    y[k_step:] += offset
    filt = FILTERS[kind]()
    est = run(filt, u, y)
    last = k_step + RESET_AFTER - 1  # the reading that re-initialises the disturbance
    assert est["rejected"][k_step - 1] == 0
    np.testing.assert_array_equal(est["rejected"][k_step:last + 1], np.arange(1, RESET_AFTER + 1))
    assert est["resets"][last - 1] == 0 and est["resets"][last] == 1
    np.testing.assert_allclose(est["y"][last], y[last], rtol=0, atol=1e-12)  # d = y - model output
    assert est["rejected"][-1] == RESET_AFTER and est["resets"][-1] == 1  # no lock-out, no further rejection
    assert np.abs(est["d"][k_step + 10 :] - offset).max() < 3 * SIGMA
    y_true = x @ C.T + offset * (np.arange(len(y)) >= k_step)[:, None]
    assert np.abs(est["y"][k_step + 10 :] - y_true[k_step + 10 :]).max() < 3 * SIGMA
    assert filt.last_rejected is False


# --- a nonlinear heater: heating element (measured) and body (not), radiation from the element -------------
HEATER = {"k1": 2.0, "k2": 1.0, "C1": 20.0, "C2": 200.0, "Ta": 20.0}  # W/K, W/K, J/K, J/K, degC
RADIATION = 5e-9  # W/K^4: emissivity 0.9 times 0.1 m^2 times Stefan-Boltzmann


def heater_f(x, u, th):
    k1, k2, c1, c2, ta = th
    radiation = RADIATION * ((x[0] + 273.15) ** 4 - (ta + 273.15) ** 4)
    return np.array([(-(x[0] - x[1]) * k1 - (x[0] - ta) * k2 - radiation + u[0]) / c1, (x[0] - x[1]) * k1 / c2])


def heater_g(x, th):
    return x[:1]


def test_the_extended_filter_tracks_the_unmeasured_state_of_a_nonlinear_heater():
    model = dmc.GreyBoxModel.nonlinear(heater_f, heater_g, HEATER, u0=40.0, x0=[50.0, 50.0], vectorized=True)
    dt, n, noise, w = 5.0, 240, 0.1, np.array([0.02, 0.2])  # s, samples, K, process noise per sample (K)
    rng = np.random.default_rng(5)
    u = np.repeat(rng.choice([0.0, 100.0], n // 20), 20)[:, None]  # 0 or 100 W (W) held for 100 s
    x = np.empty((n + 1, 2))  # the true plant: the model driven by unmeasured heat flows (process noise)
    x[0] = model.operating_point().x0
    for k in range(n):
        x[k + 1] = model.transition(x[k], u[k], dt)[0] + w * rng.standard_normal(2)
    y = x[:, :1] + noise * rng.standard_normal((n + 1, 1))
    assert np.ptp(x[:, 0]) > 40  # K: radiation makes the element's losses far from linear over the run

    filt = filter_for(model, noise, dt=dt, state_noise=np.diag(w**2))
    assert isinstance(filt, ExtendedKalmanFilter)
    est = run(filt, u, y)
    open_loop = np.empty_like(x)  # the model alone, driven by the same input from the same start
    open_loop[0] = x[0]
    for k in range(n):
        open_loop[k + 1] = model.transition(open_loop[k], u[k], dt)[0]
    linearised = run(KalmanFilter.for_model(dmc.discretise(model, dt=dt), x[0], noise, state_noise=np.diag(w**2)),
                     u, y)  # the linear filter on the model linearised at its steady state

    def rms(estimate: np.ndarray) -> float:  # of the body temperature, after the first quarter
        return float(np.sqrt(np.mean((estimate[n // 4 :, 1] - x[n // 4 :, 1]) ** 2)))

    assert rms(est["x"]) < 0.4 and rms(est["x"]) < 0.5 * rms(open_loop), (rms(est["x"]), rms(open_loop))
    assert rms(est["x"]) < 0.7 * rms(linearised["x"]), (rms(est["x"]), rms(linearised["x"]))
    assert np.sqrt(np.mean((est["y"] - x[:, :1]) ** 2)) < noise  # the filtered output is closer than a reading
    assert est["rejected"][-1] == 0


def test_filter_for_picks_the_filter_and_the_extended_filter_refuses_a_linear_model():
    assert isinstance(filter_for(linear_model(), SIGMA, dt=DT), KalmanFilter)
    assert isinstance(filter_for(nonlinear_form(), SIGMA, dt=DT), ExtendedKalmanFilter)
    with pytest.raises(ControllerError, match="linear"):
        ExtendedKalmanFilter.for_model(linear_model(), DT, SIGMA)
    with pytest.raises(ControllerError, match="measurement_noise"):
        filter_for(linear_model(), dt=DT)


@pytest.mark.parametrize("kind", FILTERS)
def test_a_shallow_copy_of_a_filter_runs_on_without_changing_the_original(kind):
    """A session filters each reading on a shallow copy of its filter (the session's next state, the previous one
    kept until the step ends): an update must replace, not write into, the arrays it changes."""
    u, _, y = experiment(12, seed=6)
    y[8] = 1e9
    filt = FILTERS[kind]()
    run(filt, u[:5], y[:6])
    work = copy.copy(filt)
    first = [work.update(u[k - 1], y[k]) for k in range(6, 12)]
    again = [filt.update(u[k - 1], y[k]) for k in range(6, 12)]
    assert work.rejected == filt.rejected >= 1
    for (x1, y1), (x2, y2) in zip(first, again, strict=True):
        np.testing.assert_array_equal(x1, x2)
        np.testing.assert_array_equal(y1, y2)


def test_noise_free_outputs_switch_the_gate_off():
    filt = KalmanFilter.for_model(dmc.discretise(linear_model(), dt=DT), X0, 0.0)
    assert filt.gate == np.inf
    filt.update(None, C @ X0 + 1e6)
    assert filt.rejected == 0 and not filt.last_rejected
