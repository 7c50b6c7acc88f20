"""Every model first-class: a heater (dt 5 s, two parameters, unmeasured element temperature) and the quadruple
tank through the sample time, the Fisher information, the result's names, units, frames and figures."""

import dataclasses

import numpy as np
import pytest
import scipy.linalg
from conftest import HEATER_DT, heater_model, heater_reference

import doe_mpc_cvx as dmc
from doe_mpc_cvx.analysis.identify import monte_carlo

# its module fixtures are built once: the whole file runs on one xdist worker (make test: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("user_model")


def exact_outputs(model, u, dt):
    """Absolute outputs by ``expm([[A, B], [0, 0]] dt)`` from the model's own steady state (not eq. 6)."""
    ss, op = model.state_space(), model.operating_point()
    n, m = ss.B.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = ss.A, ss.B
    e = scipy.linalg.expm(block * dt)
    x, out = np.zeros(n), []
    for uk in u:
        x = e[:n, :n] @ x + e[:n, n:] @ (np.atleast_1d(uk) - op.u0)
        out.append(op.y0 + ss.C @ x)
    return np.array(out)


@pytest.fixture(scope="module")
def heater_run(heater):
    ctrl = dmc.DoeMpc(heater, q_I=1.0, horizon=20, dt=HEATER_DT, convexify="fold")
    return dmc.run_closed_loop(heater, ctrl, reference=heater_reference(100))


def test_fisher_information_uses_the_given_or_the_models_sample_time_and_never_a_default(heater):
    u = np.clip(100.0 + np.cumsum(np.random.default_rng(3).uniform(-10, 10, 80)), 0.0, 400.0)
    with pytest.raises(dmc.SignalError, match="no sample time: pass dt="):
        dmc.fisher_information(heater, u, ["k", "h"])
    fim = dmc.fisher_information(heater, u, ["k", "h"], dt=HEATER_DT)
    # central differences of an independent exact simulation of the absolute outputs
    psi = []
    for name in ("k", "h"):
        step = 1e-5 * heater.parameter(name)
        plus = exact_outputs(heater.with_parameters(**{name: heater.parameter(name) + step}), u, HEATER_DT)
        minus = exact_outputs(heater.with_parameters(**{name: heater.parameter(name) - step}), u, HEATER_DT)
        psi.append((plus - minus)[:, 0] / (2 * step))
    psi = np.array(psi)
    np.testing.assert_allclose(fim, psi @ psi.T, rtol=1e-6)
    timed = dataclasses.replace(heater, info=dataclasses.replace(heater.info, sample_time_s=HEATER_DT))
    np.testing.assert_array_equal(dmc.fisher_information(timed, u, ["k", "h"]), fim)
    assert dmc.fisher_information(dmc.CathodeModel(), np.full(10, 60.0), "V") == pytest.approx(
        dmc.fisher_information(dmc.CathodeModel(), np.full(10, 60.0), "V", dt=0.1), rel=1e-15)


def test_a_controller_needs_a_sample_time(heater):
    with pytest.raises(dmc.SignalError, match="pass dt="):
        dmc.DoeMpc(heater, q_I=1.0, horizon=5, convexify="fold")
    assert dmc.DoeMpc(dmc.CathodeModel(), param="V", horizon=5, convexify="fold").dt == 0.1
    assert dmc.DoeMpc(dmc.quadruple_tank(), param="a1", horizon=5, convexify="fold").dt == 1.0


def test_the_result_holds_every_parameter_and_no_nan_convenience(heater_run):
    res = heater_run
    assert res.theta == (10.0, 5.0) and res.params == ("k", "h")
    assert res.fisher is None
    assert res.fim.shape == (2, 2) and np.all(np.isfinite(res.fim))
    single = dmc.run_closed_loop(heater_model(), dmc.DoeMpc(heater_model(), param="h", q_I=1.0, horizon=10,
                                                            dt=HEATER_DT,
      convexify="fold"), reference=heater_reference(20))
    assert single.theta == (5.0,) and single.fisher == pytest.approx(single.fim[0, 0])


def test_rmse_frames_and_figures_use_the_models_names_and_units(heater_run):
    res = heater_run
    with pytest.raises(dmc.SignalError, match="not kPa: use tracking_rmse"):
        _ = res.tracking_rmse_kpa
    np.testing.assert_allclose(res.tracking_rmse_display, res.tracking_rmse)  # output_scale 1: deg C as they are
    frame = res.to_frame()
    assert {"u", "u_cmd", "y", "y_ref", "psi_k_T_b", "psi_h_T_b", "slack_degc"} <= set(frame)
    np.testing.assert_array_equal(frame["y"], res.y)
    fig = res.plot()
    axes = fig.axes
    assert [ax.get_ylabel() for ax in axes] == ["T_b (degC)", "P (W)", "k·dT_b/dk (degC)", "h·dT_b/dh (degC)"]
    np.testing.assert_allclose(axes[0].lines[1].get_ydata(), res.y)  # 40 deg C drawn as 40, not 0.04
    np.testing.assert_allclose(axes[2].lines[0].get_ydata(), res.psi[:, 0, 0] * 10.0)
    assert axes[0].get_title() == f"design for k,h: RMSE {res.tracking_rmse[0]:.2f} degC"


def test_the_cathode_keeps_kpa_through_its_own_model_info(model):
    res = dmc.run_closed_loop(model, dmc.DoeMpc(model, param="V", q_I=1e4, horizon=10, convexify="fold"), n_steps=60)
    assert res.tracking_rmse_kpa == pytest.approx(float(np.sqrt(np.mean((res.y - res.y_ref) ** 2))) / 1000.0)
    axes = res.plot().axes
    assert [ax.get_ylabel() for ax in axes] == ["p_ca (kPa)", "I (A)", "V·dp_ca/dV (kPa)"]
    np.testing.assert_allclose(axes[0].lines[1].get_ydata(), res.y / 1000.0)
    assert axes[0].get_title().startswith("volume V: RMSE ") and axes[0].get_title().endswith(" kPa")
    assert {"u", "u_cmd", "y", "y_ref", "psi_V", "slack_kpa"} <= set(res.to_frame())


def test_several_inputs_outputs_and_parameters_plot_and_name_their_columns():
    tank = dmc.quadruple_tank()
    ctrl = dmc.DoeMpc(tank, param=("a1", "gamma1"), q_I=1.0, horizon=10, convexify="fold")
    res = dmc.run_closed_loop(tank, ctrl, reference=np.tile([13.0, 12.0], (25, 1)))
    frame = res.to_frame()
    assert {"u_v1", "u_cmd_v2", "y_h1", "y_ref_h2", "psi_a1_h1", "psi_gamma1_h2", "slack_cm"} <= set(frame)
    np.testing.assert_array_equal(frame["u_v2"], res.u[:, 1])
    labels = [ax.get_ylabel() for ax in res.plot().axes]
    assert labels == ["h1 (cm)", "h2 (cm)", "v1 (V)", "v2 (V)", "a1·dy/da1 (cm)", "gamma1·dy/dgamma1 (cm)"]
    assert res.theta == (tank.parameter("a1"), tank.parameter("gamma1"))


def test_limits_have_no_cathode_defaults():
    with pytest.raises(TypeError):
        dmc.Limits()  # the input limits are the bench's: they must be given
    inputs_only = dmc.Limits(u_min=0.0, u_max=400.0, du_dt_max=2.0)
    lo, hi = inputs_only.outputs(1)
    assert lo[0] == -np.inf and hi[0] == np.inf
    assert dmc.CathodeModel().default_limits() == dmc.CATHODE_LIMITS
    heater = heater_model()
    ctrl = dmc.DoeMpc(heater, q_I=1.0, horizon=10, dt=HEATER_DT, limits=inputs_only, convexify="fold")
    res = dmc.run_closed_loop(heater, ctrl, reference=heater_reference(30))
    assert res.solver_failures == 0 and np.nanmax(res.slack_kpa) == 0.0


def test_monte_carlo_takes_parameters_and_noise_from_the_model_and_the_call(heater_run, heater):
    res = monte_carlo(heater, heater_run.u, 4, sigma=0.2, seed=1, n_workers=1, dt=HEATER_DT)
    assert res.params == ("k", "h") and res.sigma == 0.2
    np.testing.assert_allclose(res.fim, dmc.fisher_information(heater, heater_run.u, ["k", "h"], sigma=0.2,
                                                               dt=HEATER_DT), rtol=1e-12)
    assert res.n_failed == 0 and np.all(np.abs(res.estimates / res.theta_true - 1.0) < 0.2)
    with pytest.raises(TypeError):
        monte_carlo(heater, heater_run.u, 4)  # the noise is the bench's: no default


@pytest.mark.parametrize("factory", ["heater", "quadruple_tank"])
def test_the_default_tangent_design_works_for_user_models_within_their_limits(heater, factory):
    """The default convexification on a model that is not the cathode: the heater (dt 5 s, two parameters,
    unmeasured state) and the nonlinear quadruple tank (re-linearised every step, so its Hessian varies). Every
    command keeps the model's own limits, and the design gains information over holding the reference (q_I = 0)."""
    if factory == "heater":
        model, reference = heater, heater_reference(60)
        kwargs = {"horizon": 20, "q_I": 1.0, "r": 0.0, "dt": HEATER_DT}
    else:
        model = dmc.quadruple_tank()
        reference = np.tile(model.operating_point().y0, (60, 1))
        kwargs = {"horizon": 10, "q_I": 1e3, "r": 0.1}
    lim = model.default_limits()
    u_min, u_max, du_dt_max = lim.inputs(np.size(model.operating_point().u0))
    fims = []
    for q_I in (0.0, kwargs["q_I"]):
        ctrl = dmc.DoeMpc(model, **{**kwargs, "q_I": q_I})
        assert ctrl.convexify == "tangent"
        res = dmc.run_closed_loop(model, ctrl, reference=reference)
        u = np.asarray(res.u_cmd).reshape(res.n_steps, -1)
        rate = np.abs(np.diff(np.vstack([np.atleast_1d(model.operating_point().u0), u]), axis=0))
        assert res.solver_failures == 0
        assert np.all(rate <= du_dt_max * res.dt + 1e-6) and np.all(u >= u_min - 1e-6) and np.all(u <= u_max + 1e-6)
        fims.append(np.linalg.slogdet(res.fim)[1])
    assert fims[1] > fims[0]


def test_a_reference_of_another_shape_than_the_outputs_is_refused_not_reshaped(heater):
    ctrl = dmc.DoeMpc(heater, q_I=1.0, horizon=5, dt=HEATER_DT, convexify="fold")
    ref = heater_reference(30)
    with pytest.raises(dmc.SignalError, match=r"reference has shape \(30, 2\); give \(N,\) or \(N, 1\)"):
        ctrl.start(np.column_stack([ref, ref]))
    column = dmc.run_closed_loop(heater, ctrl, reference=ref[:, None], n_steps=10)
    flat = dmc.run_closed_loop(heater, ctrl, reference=ref, n_steps=10)
    np.testing.assert_array_equal(column.u_cmd, flat.u_cmd)
    for n_steps in (0, -3, 2.5, True):
        with pytest.raises(dmc.SignalError, match=r"n_steps = .* must be an integer of at least 1"):
            ctrl.start(ref, n_steps=n_steps)
    tank = dmc.quadruple_tank()
    two = dmc.DoeMpc(tank, param="a1", q_I=1.0, horizon=5, convexify="fold")
    with pytest.raises(dmc.SignalError, match=r"reference has shape \(40,\); give \(N, 2\), one column per output"):
        two.start(np.full(40, 13.0))  # a flat array is not taken apart into the two levels


@pytest.mark.parametrize(("fields", "message"), [
    ({"output_names": ("y1", "y2")}, r"output_names = \('y1', 'y2'\) has 2 entries; the model has 1 output: give "
                                     r"one per output$"),
    ({"input_units": ("W", "W")}, r"input_units .* has 2 entries; the model has 1 input: give one per input or none"),
    ({"output_scale": (1.0, 2.0)}, r"output_scale .* has 2 entries; the model has 1 output"),
    ({"sample_time_s": -5.0}, r"sample_time_s = -5.0 must be a positive number of seconds"),
])
def test_model_info_that_does_not_fit_the_model_is_refused_when_the_model_is_built(fields, message):
    info = dataclasses.replace(heater_model().info, **fields)
    with pytest.raises(dmc.ModelError, match=message):
        dmc.GreyBoxModel.linear(lambda th: (np.array([[-th[0]]]), np.array([[1.0]]), np.array([[1.0]])), {"k": 1.0},
                                n_inputs=1, info=info)


def test_repeated_channel_names_are_refused_they_would_merge_table_columns():
    info = dmc.ModelInfo(input_names=("a", "a"), output_names=("y1", "y2"))
    with pytest.raises(dmc.ModelError, match=r"input_names = \('a', 'a'\) repeats a name"):
        dmc.GreyBoxModel.linear(lambda th: (-th[0] * np.eye(2), np.eye(2), np.eye(2)), {"k": 1.0}, n_inputs=2,
                                info=info)


def test_noise_on_a_nonlinear_model_runs_on_the_extended_kalman_filter():
    tank = dmc.quadruple_tank()
    ctrl = dmc.DoeMpc(tank, param="a1", q_I=1.0, horizon=5, convexify="fold")
    reference = np.tile(tank.operating_point().y0, (30, 1))
    exact = dmc.run_closed_loop(tank, ctrl, reference=reference)
    noisy = dmc.run_closed_loop(tank, ctrl, reference=reference, noise=0.01, seed=2)
    assert noisy.solver_failures == 0
    assert np.abs(noisy.y - exact.y).max() < 0.2  # cm: the filter's estimates keep the run close to the exact one


def test_output_response_is_every_output_of_the_model_as_simulated(model):
    tank = dmc.quadruple_tank()
    u = np.tile(tank.operating_point().u0 + np.array([0.3, -0.2]), (40, 1))
    y, _ = dmc.output_sensitivities(tank, u, dt=1.0)  # the nonlinear simulation, not a linearisation
    # the same RK4 steps, in real arithmetic instead of the complex steps' batch: equal to round-off
    np.testing.assert_allclose(dmc.output_response(tank, u, 1.0), y, rtol=1e-14, atol=0)
    current = dmc.polarization_curve(model)[:200]
    np.testing.assert_array_equal(dmc.output_response(model, current, 0.1),
                                  dmc.output_sensitivities(model, current, "c", 0.1)[0][:, 0])


def test_an_input_step_on_several_inputs_is_clipped_per_input():
    limits = dmc.Limits(u_min=(0.0, 1.0), u_max=(10.0, 2.0), du_dt_max=(1.0, 1.0))
    u_cmd = np.column_stack([np.full(6, 9.5), np.full(6, 1.5)])
    applied = dmc.applied_current(u_cmd, dmc.InputStep(t=0.2, amplitude=1.0), limits, 0.1)
    np.testing.assert_array_equal(applied, [[9.5, 1.5], [9.5, 1.5], [10.0, 2.0], [10.0, 2.0], [10.0, 2.0],
                                            [10.0, 2.0]])
    one = dmc.applied_current(np.full(4, 349.0), dmc.InputStep(t=0.1, amplitude=5.0), dmc.CATHODE_LIMITS, 0.1)
    np.testing.assert_array_equal(one, [349.0, 350.0, 350.0, 350.0])


def test_a_disturbance_is_described_in_the_inputs_unit(heater, model):
    ctrl = dmc.DoeMpc(heater, param="h", q_I=1.0, horizon=5, dt=HEATER_DT, convexify="fold")
    res = dmc.run_closed_loop(heater, ctrl, reference=heater_reference(10), disturbance=dmc.InputStep(20.0, 3.0))
    assert res.disturbance == "step 3 W at 20 s"
    cathode = dmc.run_closed_loop(model, dmc.DoeMpc(model, param="V", horizon=5, convexify="fold"), n_steps=5,
                                  disturbance=dmc.InputStep(0.2, -50.0))
    assert cathode.disturbance == "step -50 A at 0.2 s"
    assert dmc.InputStep(1.0, 2.0).describe() == "step 2 at 1 s"  # no unit given, none invented


def test_a_user_parameter_named_like_the_cathodes_keeps_its_own_title():
    info = dataclasses.replace(heater_model().info, limits=dmc.Limits(0.0, 400.0, 2.0))
    plant = dataclasses.replace(heater_model(), param_names=("c", "V"), info=info)
    res = dmc.run_closed_loop(plant, dmc.DoeMpc(plant, param="c", q_I=1.0, horizon=5, dt=HEATER_DT, convexify="fold"),
                              reference=heater_reference(10))
    assert res.plot().axes[0].get_title().startswith("design for c: RMSE ")


def test_the_slack_is_recorded_in_the_outputs_display_units_whatever_y_scale():
    """The same QP stated in y_scale 1 and 10 (q_R x 100, slack_penalty x 10): the same slack in deg C."""
    info = dataclasses.replace(heater_model().info, limits=dmc.Limits(0.0, 400.0, 2.0, y_max=35.0))
    plant = dataclasses.replace(heater_model(), info=info)  # starts at 40 deg C: 5 deg C above its y_max
    slacks = []
    for y_scale in (1.0, 10.0):
        factor = y_scale / 1.0
        ctrl = dmc.DoeMpc(plant, param="h", q_I=0.0, horizon=10, dt=HEATER_DT, convexify="fold", y_scale=y_scale,
                          q_R=factor**2, slack_penalty=1e4 * factor)
        res = dmc.run_closed_loop(plant, ctrl, reference=np.full(8, 40.0))
        slacks.append(res.slack_kpa)
        assert res.to_frame().columns.tolist().count("slack_degc") == 1
    assert slacks[0][0] > 4.0  # the first plans cannot get below 35 deg C within the horizon
    np.testing.assert_allclose(slacks[1], slacks[0], rtol=1e-6, atol=1e-8)


def test_a_model_without_limits_gets_no_output_limits_to_draw(heater):
    plant = dataclasses.replace(heater, info=dataclasses.replace(heater.info, limits=None))
    assert plant.default_limits().outputs(1) == (np.array([-np.inf]), np.array([np.inf]))
    res = dmc.run_closed_loop(plant, dmc.DoeMpc(plant, param="h", q_I=1.0, horizon=5, dt=HEATER_DT,
                                                convexify="fold"), reference=heater_reference(10))
    assert len(res.plot().axes[0].lines) == 2  # the reference and the output, no +-1e4 placeholder lines


def test_the_cathodes_benchmark_is_refused_for_another_model(heater):
    with pytest.raises(dmc.SignalError, match=r"polarization curve is the cathode's benchmark .* GreyBoxModel needs "
                                              r"its own excitation"):
        dmc.polarization_curve(heater)


def test_where_the_output_limits_bind_the_screened_steps_equal_those_of_the_whole_qp(monkeypatch):
    """The heater tracks 50 degC under a 48 degC output limit: the steps the screen lets go without the soft output
    limits (where no admissible plan reaches them) and those it keeps give the closed loop of a controller that
    solves the whole QP at every step, slack included."""
    heater, ref = heater_model(), heater_reference(120)
    limits = dmc.Limits(u_min=0.0, u_max=400.0, du_dt_max=2.0, y_min=20.0, y_max=48.0)
    screened = dmc.DoeMpc(heater, q_I=1.0, horizon=20, dt=HEATER_DT, limits=limits, convexify="fold")
    whole = dmc.DoeMpc(heater, q_I=1.0, horizon=20, dt=HEATER_DT, limits=limits, convexify="fold")
    monkeypatch.setattr(whole, "_outputs_free", lambda u_prev: False)
    decisions, screen = [], screened._outputs_free
    monkeypatch.setattr(screened, "_outputs_free", lambda u_prev: decisions.append(screen(u_prev)) or decisions[-1])
    a = dmc.run_closed_loop(heater, screened, reference=ref)
    b = dmc.run_closed_loop(heater, whole, reference=ref)
    assert 0.2 < np.mean(decisions) < 0.9 and np.nanmax(b.slack_kpa) > 0.5  # both kinds of step; the limit binds
    assert a.solver_failures == b.solver_failures == 0
    np.testing.assert_allclose(a.u_cmd, b.u_cmd, rtol=0, atol=1e-6)  # W
    np.testing.assert_allclose(a.slack_kpa, b.slack_kpa, rtol=0, atol=1e-6)
