"""Shared fixtures and independent reference implementations used as test oracles."""

from __future__ import annotations

import gc
import signal

import numpy as np
import pytest
import scipy.linalg

import doe_mpc_cvx as dmc
from doe_mpc_cvx import workers
from doe_mpc_cvx.models import registry


def exact_cathode_pressure(model: dmc.CathodeModel, u: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """Closed-form step response of the affine cathode ODE, sample by sample, from its own steady state.

    Independent of the package's discretisation: ``m(t+dt) = m_eq(I) + (m - m_eq(I)) exp(-c g dt)``.
    """
    a = model.c * model.g
    m = model.operating_point().x0[0]
    out = np.empty(len(u))
    for k, current in enumerate(u):
        m_eq = (model.k * current + model.c * model.p_atm) / a
        m = m_eq + (m - m_eq) * np.exp(-a * dt)
        out[k] = model.g * m
    return out


def exact_lti_outputs(ss_fn, theta: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """Outputs of ``dx = A x + B u~, y~ = C x`` by ``expm([[A, B], [0, 0]] dt)``, a different route than eq. (6)."""
    ss = ss_fn(theta)
    n, m = ss.B.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = ss.A
    block[:n, n:] = ss.B
    e = scipy.linalg.expm(block * dt)
    x = np.zeros(n)
    y = []
    for uk in u:
        x = e[:n, :n] @ x + e[:n, n:] @ uk
        y.append(ss.C @ x)
    return np.array(y)


def random_input(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.clip(50.0 + np.cumsum(rng.uniform(-3.0, 3.0, n)), 0.0, 350.0)


def augmented_trajectory(disc, aug, u):
    """Step-by-step augmented states built from a simulation of eqs. (7a)-(7d)."""
    u_dev = u - disc.u0[0]
    x, xi = np.zeros(1), np.zeros((1, 1))
    x_prev, xi_prev = x.copy(), xi.copy()
    states, outputs = [], []
    for k in range(len(u)):
        psi_dev = disc.C_th[0] @ x + xi[0] @ disc.C.T
        states.append(aug.state(x - x_prev, xi - xi_prev, disc.C @ x, psi_dev))
        outputs.append(np.concatenate([disc.C @ x, psi_dev + disc.psi0[0]]))
        x_prev, xi_prev = x, xi
        xi = disc.Ad_th @ x + xi @ disc.Ad.T + disc.Bd_th @ np.atleast_1d(u_dev[k])
        x = disc.Ad @ x + disc.Bd @ np.atleast_1d(u_dev[k])
    return np.array(states), np.array(outputs)


def pytest_collection_finish(session):
    """Every test module is imported (cvxpy, SciPy, pandas and the package with them): their objects live as long as
    the process, so they are moved out of the collector's view (``gc.freeze``). A full collection then no longer
    walks those hundreds of thousands of objects each time, only what the tests create."""
    gc.collect()
    gc.freeze()


@pytest.fixture(scope="session", autouse=True)
def python_ctrl_c():
    """Ctrl-C raises ``KeyboardInterrupt`` in the test process, as in any Python program. An xdist worker starts
    with SIGINT ignored, and a process it starts inherits that across exec: the command line then keeps ignoring the
    interrupt a test sends it (``remembered_interrupts``), and the interrupt tests failed or passed by the order in
    which a worker ran them."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.fixture(scope="session")
def launcher():
    """Fresh-process programs forked from one preloaded interpreter (tests/launcher.py), one per xdist worker; the
    files that use it are in the xdist group ``launcher``, so that one worker runs them all and starts it once."""
    from launcher import Launcher

    forks = Launcher()
    yield forks
    forks.close()


@pytest.fixture(scope="session")
def model() -> dmc.CathodeModel:
    return dmc.CathodeModel()


@pytest.fixture(scope="session")
def benchmark(model: dmc.CathodeModel) -> np.ndarray:
    return dmc.polarization_curve(model)


def independent_predictions(model, param, u_hist, horizon, scale=1000.0):
    """Free responses and response matrices of pressure and relative sensitivity over the horizon.

    Built by brute force from the exact sensitivity simulation (eqs. 7a-7d) with unit input increments, so it
    shares no code with the condensed predictions of eq. (19). ``u_hist`` is the applied input so far.
    """
    disc = dmc.discretise(model, param)
    theta = model.parameter(param)
    u_prev = u_hist[-1]

    def future(du):
        u_future = u_prev + np.cumsum(du)
        y, psi = disc.simulate(np.concatenate([u_hist, u_future]))
        return y[len(u_hist) :, 0] / scale, psi[len(u_hist) :, 0, 0] * theta / scale

    y_free, psi_free = future(np.zeros(horizon))
    phi_y = np.empty((horizon, horizon))
    phi_psi = np.empty((horizon, horizon))
    for j in range(horizon):
        e = np.zeros(horizon)
        e[j] = 1.0
        y_j, psi_j = future(e)
        phi_y[:, j] = y_j - y_free
        phi_psi[:, j] = psi_j - psi_free
    return y_free, psi_free, phi_y, phi_psi


#: The test heater: heating element (state 1) and body (state 2, the measured output) in deg C, power in W.
HEATER = {"C_h": 500.0, "C_b": 4000.0, "T_amb": 20.0, "P0": 100.0}
HEATER_DT = 5.0  # s


def heater_model(k: float = 10.0, h: float = 5.0) -> dmc.GreyBoxModel:
    """A two-state heater that is not the cathode: ``C_h dT_h/dt = P - k (T_h - T_b)``,
    ``C_b dT_b/dt = k (T_h - T_b) - h (T_b - T_amb)``, output ``T_b`` only (``T_h`` is not measured).

    Unknown parameters: the element-body conductance ``k`` and the loss to ambient ``h`` (W/K). At ``P0 = 100 W``
    the body sits at 40 deg C; time constants of about 40 s and 900 s, sampled every 5 s.
    """
    c_h, c_b, t_amb, p0 = HEATER["C_h"], HEATER["C_b"], HEATER["T_amb"], HEATER["P0"]

    def matrices(th):
        k_, h_ = th
        a = np.array([[-k_ / c_h, k_ / c_h], [k_ / c_b, -(k_ + h_) / c_b]])
        return a, np.array([[1.0 / c_h], [0.0]]), np.array([[0.0, 1.0]])

    def operating_point(th):
        k_, h_ = th
        t_b = t_amb + p0 / h_
        return np.array([t_b + p0 / k_, t_b]), np.array([t_b])

    info = dmc.ModelInfo(input_names=("P",), output_names=("T_b",), input_units=("W",), output_units=("degC",),
                         output_scale=(1.0,),
                         limits=dmc.Limits(u_min=0.0, u_max=400.0, du_dt_max=2.0, y_min=20.0, y_max=80.0))
    return dmc.GreyBoxModel.linear(matrices, {"k": k, "h": h}, n_inputs=1, operating_point=operating_point, u0=p0,
                                   info=info)


@pytest.fixture(scope="session")
def heater() -> dmc.GreyBoxModel:
    return heater_model()


def heater_reference(n: int) -> np.ndarray:
    """Body temperature steps 40 -> 50 -> 45 deg C (absolute), one value per 5 s sample."""
    ref = np.full(n, 40.0)
    ref[n // 5 :] = 50.0
    ref[3 * n // 5 :] = 45.0
    return ref


#: A first-order heater registered as ``{kind}`` (format it): the models file of the user-model study tests.
HEATER_SOURCE = '''
import numpy as np

import doe_mpc_cvx as dmc


@dmc.register_model("{kind}")
def heater(tau=30.0, gain=0.5, ambient=20.0, u0=40.0):
    if tau <= 0:
        raise ValueError(f"tau = {{tau}} must be positive")

    def matrices(th):
        return np.array([[-1.0 / th[0]]]), np.array([[th[1] / th[0]]]), np.array([[1.0]])

    def operating_point(th):
        return np.array([th[1] * u0]), np.array([ambient + th[1] * u0])

    limits = dmc.Limits(u_min=0.0, u_max=100.0, du_dt_max=5.0, y_min=20.0, y_max=80.0)
    info = dmc.ModelInfo(input_names=("P",), output_names=("T",), input_units=("W",), output_units=("degC",),
                         limits=limits, sample_time_s=1.0)
    return dmc.GreyBoxModel.linear(matrices, {{"tau": tau, "gain": gain}}, 1, operating_point, u0=u0, info=info)
'''


@pytest.fixture
def isolated_registry():
    """Each test loads its own models file: the registry and the worker setups are restored afterwards."""
    saved = (dict(registry._FACTORIES), dict(registry._SOURCES), dict(registry._LOADED), list(workers._SETUP))
    yield
    for current, old in zip((registry._FACTORIES, registry._SOURCES, registry._LOADED, workers._SETUP), saved,
                            strict=True):
        current.clear()
        current.update(old) if isinstance(current, dict) else current.extend(old)
