"""The online session: a bench loop driven by hand against run_closed_loop, the applied input, limits, errors."""

import numpy as np
import pytest
import scipy.linalg
from conftest import HEATER_DT, heater_model, heater_reference

import doe_mpc_cvx as dmc

N = 120


def heater_controller(model, q_I=1.0, **kwargs):
    return dmc.DoeMpc(model, q_I=q_I, horizon=20, dt=HEATER_DT, backend="daqp", **kwargs, convexify="fold")


class ExactHeater:
    """The heater's absolute states by ``expm([[A, B], [0, 0]] dt)`` from its steady state: an independent plant."""

    def __init__(self, model):
        ss, op = model.state_space(), model.operating_point()
        block = np.zeros((3, 3))
        block[:2, :2], block[:2, 2:] = ss.A, ss.B
        e = scipy.linalg.expm(block * HEATER_DT)
        self.ad, self.bd, self.c, self.op = e[:2, :2], e[:2, 2:], ss.C, op
        self.x = op.x0.copy()

    def apply(self, u):
        self.x = self.op.x0 + self.ad @ (self.x - self.op.x0) + self.bd @ (np.atleast_1d(u) - self.op.u0)

    @property
    def y(self):
        return self.op.y0 + self.c @ (self.x - self.op.x0)


def bench_loop(session, plant, n, clip_at=None):
    """A bench's loop: measure, ask for the command, apply it (optionally the bench clips it), wait, repeat."""
    applied = None
    for _ in range(n):
        u = session.step(plant.y, x_measured=plant.x, u_applied=applied)
        applied = u if clip_at is None else min(u, clip_at)
        plant.apply(applied)
    session.finish(plant.y, x_measured=plant.x, u_applied=applied)
    return session.result()


def test_a_hand_driven_session_gives_run_closed_loops_experiment(heater):
    ref = heater_reference(N)
    hand = bench_loop(heater_controller(heater).start(ref), ExactHeater(heater), N)
    sim = dmc.run_closed_loop(heater, heater_controller(heater), reference=ref)
    assert hand.n_steps == sim.n_steps == N
    # the independent plant's states agree with the package's exact ZOH to round-off, so the commands do too
    np.testing.assert_allclose(hand.u, sim.u, rtol=0, atol=1e-8)
    np.testing.assert_allclose(hand.y, sim.y, rtol=0, atol=1e-10)
    np.testing.assert_allclose(hand.fim, sim.fim, rtol=1e-8)
    assert hand.status == sim.status
    assert np.ptp(sim.u) > 50.0  # the design moves the heater, so the comparison is not trivial


def test_the_session_returns_floats_within_the_hard_limits_and_counts_the_information(heater):
    ctrl = heater_controller(heater, q_I=10.0)
    session = ctrl.start(heater_reference(N))
    plant = ExactHeater(heater)
    commands = []
    for k in range(N):
        u = session.step(plant.y, x_measured=plant.x)
        assert isinstance(u, float)
        commands.append(u)
        plant.apply(u)
        assert session.k == k + 1
    session.finish(plant.y, x_measured=plant.x)
    u = np.array(commands)
    lim = ctrl.limits
    assert u.min() >= lim.u_min - 1e-9 and u.max() <= lim.u_max + 1e-9
    rate = np.abs(np.diff(np.concatenate([[heater.operating_point().u0[0]], u])))
    assert rate.max() <= lim.du_dt_max * HEATER_DT + 1e-9
    assert np.mean(np.isclose(rate, lim.du_dt_max * HEATER_DT)) > 0.2  # the rate limit is active, and holds
    # the information counted online equals the exact FIM of the applied input (an independent recomputation)
    fim = dmc.fisher_information(heater, u, ["k", "h"], dt=HEATER_DT)
    np.testing.assert_allclose(session.information, fim, rtol=1e-9)
    np.testing.assert_allclose(session.result().fim, fim, rtol=1e-9)


def test_the_input_the_bench_applied_drives_the_sensitivities_and_the_record(heater):
    session = heater_controller(heater, q_I=10.0).start(heater_reference(N))
    res = bench_loop(session, ExactHeater(heater), N, clip_at=180.0)
    assert res.u.max() == pytest.approx(180.0) and res.u_cmd.max() > 180.0  # the bench did clip some commands
    # every command is planned from what the bench held, so the actuator never moves faster than the rate limit
    rate = res.limits.du_dt_max * res.dt
    assert np.all(np.abs(res.u_cmd[1:] - res.u[:-1]) <= rate + 1e-9)
    fim = dmc.fisher_information(heater, res.u, ["k", "h"], dt=HEATER_DT)
    np.testing.assert_allclose(session.information, fim, rtol=1e-9)
    np.testing.assert_allclose(res.fim, fim, rtol=1e-9)


def test_the_cathode_state_is_recovered_from_the_pressure_alone(model):
    ref = dmc.benchmark_reference(model, 0.1)[:200]
    ctrl = dmc.DoeMpc(model, param="V", q_I=2e4, horizon=20, backend="daqp", convexify="fold")
    session = ctrl.start(ref)
    plant = dmc.discretise(model, "V")
    x, op = np.zeros(1), model.operating_point()
    for _ in range(200):
        u = session.step(op.y0 + plant.C @ x)  # the pressure only
        x = plant.Ad @ x + plant.Bd @ (np.atleast_1d(u) - op.u0)
    session.finish(op.y0 + plant.C @ x)
    sim = dmc.run_closed_loop(model, dmc.DoeMpc(model, param="V", q_I=2e4, horizon=20, backend="daqp",
                                                convexify="fold"),
                              reference=ref)
    np.testing.assert_allclose(session.result().u, sim.u, rtol=0, atol=1e-6)


def test_a_model_whose_state_is_not_its_output_needs_the_state_or_a_filter(heater):
    session = heater_controller(heater).start(heater_reference(N), observer="output")
    with pytest.raises(dmc.ControllerError, match="pass x_measured"):
        session.step(40.0)
    session = heater_controller(heater).start(heater_reference(N))  # "auto": a Kalman filter
    assert isinstance(session.step(40.0), float) and isinstance(session.observer, dmc.KalmanFilter)
    with pytest.raises(dmc.ControllerError, match="observer = 'luenberger'"):
        heater_controller(heater).start(heater_reference(N), observer="luenberger")


def test_the_filter_run_tends_to_the_measured_state_run_as_the_noise_vanishes(heater):
    ref = heater_reference(N)
    measured = dmc.run_closed_loop(heater, heater_controller(heater, q_I=0.0), reference=ref)
    gaps = []
    for sigma in (1e-1, 1e-3, 1e-5):
        filtered = dmc.run_closed_loop(heater, heater_controller(heater, q_I=0.0), reference=ref, noise=sigma,
                                       seed=4)
        gaps.append(np.max(np.abs(filtered.u - measured.u)))
    # the commands differ by O(noise): 100x less noise, about 100x closer (measured 20, 3.2, 0.032 W)
    assert gaps[0] > 1.0 and gaps[1] < gaps[0] / 3 and gaps[2] < gaps[1] / 30 and gaps[2] < 0.1
    exact = dmc.run_closed_loop(heater, heater_controller(heater, q_I=0.0), reference=ref, noise=0.0)
    np.testing.assert_allclose(exact.u, measured.u, rtol=0, atol=1e-8)


def test_noisy_runs_report_the_plants_true_output_and_information(heater):
    plant = heater_model(h=5.5)
    ref = np.full(150, 40.0)
    ref[10:] = 46.0

    def run(**kwargs):
        return dmc.run_closed_loop(heater, heater_controller(heater, q_I=0.0), reference=ref, plant=plant, **kwargs)

    res = run(noise=0.3, seed=1)
    np.testing.assert_allclose(res.y, dmc.output_response(plant, res.u, HEATER_DT), rtol=1e-12)
    np.testing.assert_allclose(res.fim, dmc.fisher_information(plant, res.u, ["k", "h"], dt=HEATER_DT), rtol=1e-9)
    # offset-free despite the 10 % mismatch in the loss h: the integrated disturbance takes up the model error
    assert abs(np.mean(res.y[-20:] - 46.0)) < 0.15
    assert abs(np.mean(run().y[-20:] - 46.0)) < 1e-3  # the measured-state loop, for comparison
    np.testing.assert_array_equal(run(noise=0.3, seed=1).u, res.u)  # seeded
    assert np.max(np.abs(run(noise=0.3, seed=2).u - res.u)) > 1.0


def test_replacing_the_controller_by_an_identical_one_changes_nothing(heater):
    ref = heater_reference(N)
    plain = dmc.run_closed_loop(heater, heater_controller(heater), reference=ref)
    swapped = dmc.run_closed_loop(heater, heater_controller(heater), reference=ref,
                                  retune=lambda k, u, y: heater_controller(heater) if k == 50 else None)
    np.testing.assert_allclose(swapped.u, plain.u, rtol=0, atol=1e-8)
    np.testing.assert_allclose(swapped.fim, plain.fim, rtol=1e-9)


def test_a_retuned_controller_on_other_parameters_takes_over(heater):
    ref = heater_reference(N)
    seen = []

    def retune(k, u, y):
        seen.append((k, u.shape, y.shape))
        return heater_controller(heater_model(k=12.0)) if k == 40 else None

    plain = dmc.run_closed_loop(heater, heater_controller(heater), reference=ref)
    adapted = dmc.run_closed_loop(heater, heater_controller(heater), reference=ref, retune=retune)
    assert seen[0] == (0, (0,), (0,)) and seen[40] == (40, (40,), (40,))
    np.testing.assert_array_equal(adapted.u[:40], plain.u[:40])
    assert np.max(np.abs(adapted.u[40:] - plain.u[40:])) > 1e-3


def test_session_errors_name_the_problem_and_leave_the_session_usable(heater):
    ctrl = heater_controller(heater)
    session = ctrl.start(heater_reference(5))
    x0 = heater.operating_point().x0
    with pytest.raises(dmc.SignalError, match="no interval has been measured"):
        session.result()
    with pytest.raises(dmc.SignalError, match="one value per output"):
        session.step([40.0, 41.0], x_measured=x0)
    with pytest.raises(dmc.SignalError, match=r"measured output is \[nan\] at sample 0"):
        session.step(np.nan, x_measured=x0)
    assert session.k == 0
    first = session.step(40.0, x_measured=x0)
    fresh = heater_controller(heater).start(heater_reference(5)).step(40.0, x_measured=x0)
    assert first == fresh
    with pytest.raises(dmc.SignalError, match=r"applied input is \[inf\] at sample 0"):
        session.step(40.0, x_measured=x0, u_applied=np.inf)
    for _ in range(4):
        session.step(40.0, x_measured=x0)
    with pytest.raises(dmc.SignalError, match="n_steps = 5 commands"):
        session.step(40.0, x_measured=x0)
    assert session.result().n_steps == 4  # the last command's output is not measured yet
    session.finish(40.0, x_measured=x0)
    assert session.result().n_steps == 5
    with pytest.raises(dmc.SignalError, match="finished"):
        session.step(40.0, x_measured=x0)


def test_a_mimo_session_returns_arrays(model):
    tank = dmc.quadruple_tank()
    ctrl = dmc.DoeMpc(tank, param=("a1", "gamma1"), q_I=1.0, horizon=10, dt=1.0, backend="daqp", convexify="fold")
    ref = np.tile([13.0, 12.0], (30, 1))
    session = ctrl.start(ref)
    x = tank.operating_point().x0
    u = session.step(tank.output(x)[0], x_measured=x)
    assert isinstance(u, np.ndarray) and u.shape == (2,)
    lim = ctrl.limits
    assert np.all(np.abs(u - tank.operating_point().u0) <= lim.du_dt_max * 1.0 + 1e-9)
