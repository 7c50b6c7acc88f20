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
    # the independent plant's states agree with the package's exact ZOH to round-off, so the commands do to the
    # solver's accuracy on this ill-conditioned QP (a slow heater, r just above r_min: moves to about 3e-8 W)
    np.testing.assert_allclose(hand.u, sim.u, rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(hand.y, sim.y, rtol=1e-10, atol=1e-10)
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


def record(result):
    """A result's arrays and statuses, for bitwise comparison of two experiments."""
    return (result.u_cmd.tobytes(), result.u.tobytes(), result.y.tobytes(), result.fim.tobytes(), result.status)


def test_an_applied_input_outside_the_amplitude_limits_is_refused_and_books_nothing(heater):
    session = heater_controller(heater).start(heater_reference(10))
    x0 = heater.operating_point().x0
    session.step(40.0, x_measured=x0)
    for bad in (400.5, -1.0, 1e30):  # u_max 400, u_min 0: no command could keep both amplitude and rate limits
        with pytest.raises(dmc.SignalError, match=r"u_applied at sample 0 = \[.*\] is outside the input limits: "
                                                  r"input 1 must be within \[0, 400\]"):
            session.step(40.0, x_measured=x0, u_applied=bad)
        assert session.k == 1 and session.information.sum() == 0.0  # no interval was booked
    assert abs(session.step(40.0, x_measured=x0, u_applied=400.0) - 400.0) <= 2.0 * HEATER_DT + 1e-9


def test_an_operating_input_outside_the_limits_is_refused_when_the_session_starts(heater):
    ctrl = heater_controller(heater, limits=dmc.Limits(u_min=150.0, u_max=400.0, du_dt_max=2.0))  # u0 = 100 W
    with pytest.raises(dmc.SignalError, match=r"operating input u0 = \[100.0\] is outside the input limits"):
        ctrl.start(heater_reference(10))


@pytest.mark.parametrize("fault", [KeyboardInterrupt, RuntimeError])
def test_a_step_interrupted_anywhere_books_nothing_and_can_be_called_again(heater, monkeypatch, fault):
    """An interrupt in the solve or an error in the retune hook at step 30: the retried step continues the
    experiment exactly as if nothing had happened."""
    ref = heater_reference(60)
    plain = bench_loop(heater_controller(heater).start(ref, retune=lambda k, u, y: None), ExactHeater(heater), 60)
    calls = []

    def retune(k, u, y):
        calls.append(k)
        if fault is RuntimeError and calls.count(30) == 1 and k == 30:
            raise RuntimeError("the hook failed once")
        return None

    original = dmc.DoeMpc.solve

    def solve(self, *args, **kwargs):
        if fault is KeyboardInterrupt and len(calls) == 31 and not getattr(solve, "fired", False):
            solve.fired = True
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(dmc.DoeMpc, "solve", solve)
    session, plant, applied = heater_controller(heater).start(ref, retune=retune), ExactHeater(heater), None
    while session.k < 60:
        try:
            u = session.step(plant.y, x_measured=plant.x, u_applied=applied)
        except fault:
            assert session.k == 30 and len(session.result().u) == 29  # nothing of step 30 was kept
            continue
        applied = u
        plant.apply(u)
    session.finish(plant.y, x_measured=plant.x, u_applied=applied)
    assert record(session.result()) == record(plain)


def test_a_retune_must_return_a_controller_of_the_same_experiment(heater):
    ref = heater_reference(20)
    for returned, what in ((dmc.DoeMpc(heater, q_I=1.0, horizon=20, dt=2.0 * HEATER_DT, convexify="fold"), "dt"),
                           (heater_controller(heater, limits=dmc.Limits(0.0, 300.0, 2.0)), "limits"),
                           (heater_controller(heater, param="k"), "parameters"),
                           ("a controller", None)):
        session = heater_controller(heater).start(ref, retune=lambda k, u, y, new=returned: new if k == 3 else None)
        x0 = heater.operating_point().x0
        for _ in range(3):
            session.step(40.0, x_measured=x0)
        message = f"same {what}" if what else "retune returned 'a controller': give a DoeMpc"
        with pytest.raises(dmc.SignalError, match=message):
            session.step(40.0, x_measured=x0)
        assert session.k == 3 and session.controller.dt == HEATER_DT and session.controller.params == ("k", "h")
    with pytest.raises(dmc.ControllerError, match="retune = 5 must be a function"):
        heater_controller(heater).start(ref, retune=5)


def test_the_retune_hook_sees_the_applied_inputs_and_outputs_so_far_read_only(heater):
    seen = {}

    def retune(k, u, y):
        if k == 25:
            seen["u"], seen["y"] = u.copy(), y.copy()
            with pytest.raises(ValueError, match="read-only"):
                u[0] = 0.0
        return None

    res = dmc.run_closed_loop(heater, heater_controller(heater), reference=heater_reference(40), retune=retune)
    np.testing.assert_array_equal(seen["u"], res.u[:25])
    np.testing.assert_array_equal(seen["y"], res.y[:25])


@pytest.mark.parametrize("value", ["40.0", True, 40.0 + 1j, {}, [40.0, "x"]])
def test_a_measurement_that_is_not_real_numbers_is_refused(heater, value):
    session = heater_controller(heater).start(heater_reference(5))
    with pytest.raises(dmc.SignalError, match=r"y_measured = .* is not real numbers"):
        session.step(value, x_measured=heater.operating_point().x0)
    assert session.k == 0


def test_an_optimal_status_without_a_finite_solution_is_a_counted_failure(model, monkeypatch):
    from doe_mpc_cvx.control.fastqp import FastQp

    original, steps, step = FastQp.solve_mapped, [], dmc.DoeMpc.solve
    monkeypatch.setattr(dmc.DoeMpc, "solve", lambda self, *args, **kwargs: steps.append(1) or step(self, *args,
                                                                                                  **kwargs))

    def solve(self, step_map, x):
        solution = original(self, step_map, x)
        if len(steps) == 5:  # every solve of step 5: DAQP's exit flag 1 (optimal) with a NaN solution
            return solution._replace(ok=False, z=solution.z * np.nan)
        return solution

    monkeypatch.setattr(FastQp, "solve_mapped", solve)
    res = dmc.run_closed_loop(model, dmc.DoeMpc(model, param="V", q_I=2.5e4, convexify="fold"), n_steps=10)
    assert res.status[4] == "solver_error: the solver reported optimal without a finite solution"
    assert res.solver_failures == 1 and np.isnan(res.slack_kpa[4])


def test_a_failed_solve_without_the_output_limits_is_solved_again_with_them(model, monkeypatch):
    """Where the soft output limits cannot bind, a step solves the QP without them (the same optimum); if that
    solve fails, the QP with them solves the step: the failure costs nothing."""
    from doe_mpc_cvx.control.fastqp import FastQp

    ctrl = dmc.DoeMpc(model, param="V", q_I=2.5e4, convexify="fold")
    free, original, calls = ctrl._starts_of(True)[0].fast, FastQp.solve_mapped, []

    def solve(self, step_map, x):
        solution = original(self, step_map, x)
        if self is free:
            calls.append(1)
            if len(calls) == 5:
                return solution._replace(ok=False, z=solution.z * np.nan)
        return solution

    monkeypatch.setattr(FastQp, "solve_mapped", solve)
    res = dmc.run_closed_loop(model, ctrl, n_steps=10)
    assert res.solver_failures == 0 and len(calls) == 10
    whole = dmc.DoeMpc(model, param="V", q_I=2.5e4, convexify="fold")
    monkeypatch.setattr(whole, "_outputs_free", lambda u_prev: False)
    np.testing.assert_allclose(res.u_cmd, dmc.run_closed_loop(model, whole, n_steps=10).u_cmd, rtol=0, atol=1e-9)


def test_one_absurd_measurement_costs_one_step_not_the_experiment(model):
    """A sensor's error code (the largest float32) once: at most one step fails (that reading's, or the next one,
    whose state increment still holds it), within the limits; every later step is solved again (the failed solve's
    DAQP model is replaced)."""
    ctrl = dmc.DoeMpc(model, param="V", q_I=2.5e4, convexify="fold")
    disc = ctrl.disc
    session, x = ctrl.start(dmc.benchmark_reference(model, 0.1), n_steps=120), np.zeros(1)
    for k in range(120):
        y = float(np.finfo(np.float32).max) if k == 50 else float(disc.y0[0] + disc.C[0] @ x)
        x = disc.Ad @ x + disc.Bd @ (np.atleast_1d(session.step(y)) - disc.u0)
    session.finish(float(disc.y0[0] + disc.C[0] @ x))
    status = session.result().status
    failed = [k for k, s in enumerate(status) if not dmc.StepStatus.parse(s).ok]
    assert len(failed) <= 1 and set(failed) <= {50, 51}


def test_a_bench_that_reuses_its_buffers_for_every_reading_gets_the_same_record(heater):
    """The session keeps copies of what it is given: one array refilled at every sample is not aliased."""
    ref = heater_reference(30)
    fresh = bench_loop(heater_controller(heater).start(ref), ExactHeater(heater), 30)
    session, plant = heater_controller(heater).start(ref), ExactHeater(heater)
    y_buf, x_buf, u_buf = np.empty(1), np.empty(2), np.empty(1)
    applied = None
    for _ in range(30):
        y_buf[:], x_buf[:] = plant.y, plant.x
        u = session.step(y_buf, x_measured=x_buf, u_applied=applied)
        u_buf[:] = u
        applied = u_buf
        plant.apply(u)
    y_buf[:], x_buf[:] = plant.y, plant.x
    session.finish(y_buf, x_measured=x_buf, u_applied=applied)
    assert record(session.result()) == record(fresh)


def test_a_started_session_builds_the_solvers_before_its_first_step(model):
    """A bench's first command is on time: ``ctrl.start`` builds the fast path of both problems (with and without
    the soft output limits), not a step; a controller alone builds none, a simulation only the one its steps use."""
    ctrl = dmc.DoeMpc(model, param="V", q_I=2.5e4, convexify="fold")
    dmc.run_closed_loop(model, ctrl, n_steps=5)
    assert set(ctrl._daqp) == {True}  # the cathode's output limits never bind
    ctrl = dmc.DoeMpc(model, param="V", q_I=2.5e4, convexify="fold")
    assert ctrl._daqp == {}
    session = ctrl.start(n_steps=5)
    built = dict(ctrl._daqp)
    assert set(built) == {False, True}
    session.step(float(ctrl.disc.y0[0]))
    assert all(ctrl._daqp[free] is backends for free, backends in built.items())
