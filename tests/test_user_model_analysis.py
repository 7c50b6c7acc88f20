"""The analysis layer on models the user wrote: the offline optimum and front, the information ceiling, the
excitation signals and identification, with limits as the Limits docstring allows (per channel, no output
limits) and with names and units that are not the cathode's."""

import re

import matplotlib
import numpy as np
import pytest
from conftest import HEATER_DT, heater_model

import doe_mpc_cvx as dmc
from doe_mpc_cvx.analysis.offline import OfflineProblem
from doe_mpc_cvx.maths import excitation as ex

matplotlib.use("Agg")

HEATER = heater_model()
N = 60  # samples of 5 s
NO_OUTPUT_LIMITS = dmc.Limits(0.0, 400.0, 2.0)
PER_CHANNEL = dmc.Limits((0.0,), (400.0,), (2.0,))
REFERENCE = np.full(N, HEATER.operating_point().y0[0] + 5.0)


def steps(n: int = N) -> np.ndarray:
    """Admissible steps of the heater's power from its operating point (100 W), 2 W/s at most."""
    return ex.rate_limit(np.repeat([300.0, 20.0, 250.0], -(-n // 3))[:n], 100.0, NO_OUTPUT_LIMITS, HEATER_DT)


def test_offline_optimum_without_output_limits_equals_the_one_with_very_wide_limits() -> None:
    options = {"reference": REFERENCE, "dt": HEATER_DT, "starts": {"steps": steps()}}
    free = dmc.offline_optimum(HEATER, "h", 1.0, 1.0, 0.0, limits=NO_OUTPUT_LIMITS, **options)
    wide = dmc.offline_optimum(HEATER, "h", 1.0, 1.0, 0.0, limits=dmc.Limits(0.0, 400.0, 2.0, -1e4, 1e4), **options)
    assert np.isfinite(free.fisher)
    np.testing.assert_allclose(free.fisher, wide.fisher, rtol=1e-6)
    np.testing.assert_allclose(free.u, wide.u, atol=1e-4 * 400.0)
    # a one-sided limit binds and holds exactly; the other side is no constraint
    capped = dmc.Limits(0.0, 400.0, 2.0, y_max=float(free.y.max()) - 1.0)
    design = dmc.offline_optimum(HEATER, "h", 1.0, 1.0, 0.0, limits=capped, **options)
    assert design.y.max() <= capped.y_max
    assert design.fisher < free.fisher
    problem = OfflineProblem.build(HEATER, "h", reference=REFERENCE, limits=capped, dt=HEATER_DT)
    assert max(problem.violation(design.u_cmd).values()) == 0.0


def test_offline_front_of_a_user_model_needs_an_informative_benchmark_and_reports_its_units() -> None:
    options = {"reference": REFERENCE, "dt": HEATER_DT, "limits": NO_OUTPUT_LIMITS, "max_iter": 20}
    with pytest.raises(dmc.SignalError, match=r"give benchmark= .*only the cathode has a default"):
        dmc.offline_front(HEATER, "k", 1.0, [1.0], [0.0], **options)
    # the measured body temperature's steady state does not depend on k: a constant power tells nothing about it
    with pytest.raises(dmc.SignalError, match="the benchmark gives no information about k"):
        dmc.offline_front(HEATER, "k", 1.0, [1.0], [0.0], benchmark=np.full(N, 100.0), **options)
    front = dmc.offline_front(HEATER, "k", 1.0, [0.0, 1.0], [0.0], benchmark=steps(), **options)
    assert list(front.columns[:5]) == ["param", "q_I", "r", "tracking_rmse_degc", "fisher"]  # degC, not kPa
    design = dmc.offline_optimum(HEATER, "k", 1.0, 1.0, 0.0, starts={"steps": steps()}, **options)
    assert front.tracking_rmse_degc.iloc[1] == pytest.approx(float(design.tracking_rmse[0]), rel=1e-6)
    benchmark_fisher = dmc.fisher_information(HEATER, steps(), "k", dt=HEATER_DT)
    assert front.fisher_benchmark.iloc[0] == pytest.approx(benchmark_fisher, rel=1e-12)
    envelope = dmc.pareto_envelope(front.tracking_rmse_degc, front.fisher_gain_pct, column="tracking_rmse_degc")
    assert list(envelope.columns) == ["tracking_rmse_degc", "fisher_gain_pct"]
    gain = dmc.interpolate_front(envelope, envelope.tracking_rmse_degc.iloc[0], column="tracking_rmse_degc")
    assert gain[0] == envelope.fisher_gain_pct.iloc[0]


def test_ceiling_with_output_limits_of_limits_that_have_none_is_the_plain_ceiling() -> None:
    plain = dmc.information_ceiling(HEATER, "h", N, NO_OUTPUT_LIMITS, dt=HEATER_DT, n_random_starts=1)
    asked = dmc.information_ceiling(HEATER, "h", N, NO_OUTPUT_LIMITS, dt=HEATER_DT, n_random_starts=1,
                                    output_limits=True)
    assert (asked.ceiling, asked.best, asked.output_limits) == (plain.ceiling, plain.best, False)
    # one side given: a constraint of the window LPs, the other side none; the best design keeps the limit
    y_top = HEATER.operating_point().y0[0] + 10.0
    capped = dmc.information_ceiling(HEATER, "h", N, dmc.Limits(0.0, 400.0, 2.0, y_max=y_top), dt=HEATER_DT,
                                     n_random_starts=0, output_limits=True)
    assert capped.output_limits and capped.best <= capped.ceiling < plain.ceiling
    assert dmc.output_response(HEATER, capped.best_u, HEATER_DT).max() <= y_top + 1e-9


def test_per_channel_limits_of_one_value_give_the_same_ceiling_and_signals_as_numbers() -> None:
    scalar = dmc.information_ceiling(HEATER, "k", N, NO_OUTPUT_LIMITS, dt=HEATER_DT)
    per_channel = dmc.information_ceiling(HEATER, "k", N, PER_CHANNEL, dt=HEATER_DT)
    assert (per_channel.ceiling, per_channel.best) == (scalar.ceiling, scalar.best)
    np.testing.assert_array_equal(per_channel.best_u, scalar.best_u)
    for make in (lambda lim: ex.prbs(N, 100.0, lim, 50.0, 300.0, 20.0, 1, HEATER_DT),
                 lambda lim: ex.aprbs(N, 100.0, lim, 50.0, 300.0, 10.0, 40.0, 2, HEATER_DT),
                 lambda lim: ex.multisine(N, 100.0, lim, 50.0, 300.0, 0.002, 0.02, 4, HEATER_DT),
                 lambda lim: ex.chirp(N, 100.0, lim, 50.0, 300.0, 0.002, 0.02, HEATER_DT)):
        np.testing.assert_array_equal(make(PER_CHANNEL), make(NO_OUTPUT_LIMITS))
    assert ex.limit_violation(np.full(5, 450.0), 100.0, PER_CHANNEL, HEATER_DT) == 340.0  # the rate: 350 - 10
    with pytest.raises(dmc.SignalError, match=r"limits.u_min = \(0.0, 0.0\) holds several channels"):
        ex.prbs(N, 100.0, dmc.Limits((0.0, 0.0), (1.0, 1.0), 1.0), 0.2, 0.8, 10.0, 1, HEATER_DT)


def test_excitation_messages_name_the_input_not_a_current_in_amperes() -> None:
    for call in (lambda: ex.rate_limit(np.ones(3), 700.0, NO_OUTPUT_LIMITS, HEATER_DT),
                 lambda: ex.prbs(10, 100.0, NO_OUTPUT_LIMITS, 50.0, 900.0, 20.0, 1, HEATER_DT)):
        with pytest.raises(dmc.SignalError, match="input limits") as caught:
            call()
        assert not re.search(r"\bA\b|current", str(caught.value))


def two_by_two() -> dmc.GreyBoxModel:
    info = dmc.ModelInfo(("i1", "i2"), ("v1", "v2"), ("mA", "mA"), ("mV", "mV"), sample_time_s=0.5,
                         limits=dmc.Limits(-1.0, 1.0, 0.5))
    return dmc.GreyBoxModel.linear(lambda th: (np.array([[-th[0], 0.1], [0.05, -th[1]]]), np.eye(2), np.eye(2)),
                                   {"a": 0.5, "b": 0.8}, n_inputs=2, info=info)


def draining_tank() -> dmc.GreyBoxModel:
    """``A dh/dt = q - a sqrt(2 g h)``: a nonlinear tank (cm, cm^3/s) whose linearisation is not the model."""
    info = dmc.ModelInfo(("q",), ("h",), ("cm3/s",), ("cm",), limits=dmc.Limits(5.0, 40.0, 1.0), sample_time_s=1.0)
    return dmc.GreyBoxModel.nonlinear(lambda x, u, th: np.array([(u[0] - th[0] * np.sqrt(2 * 981.0 * x[0])) / 15.0]),
                                      lambda x, th: x, {"a": 0.2}, 20.0, [5.0], info=info)


def test_identification_of_a_nonlinear_model_fits_its_nonlinear_equations() -> None:
    model = draining_tank()
    u = np.concatenate([np.full(30, 35.0), np.full(30, 8.0)])
    y, _ = dmc.output_sensitivities(model, u)
    fit = dmc.fit_output_error(model, u, y[:, 0], [0.3])  # the linearisation's fit stopped at a = 0.183
    assert fit.success
    assert fit.theta[0] == pytest.approx(0.2, rel=1e-8)
    mc = dmc.monte_carlo(model, u, 2, 0.05, n_workers=1)
    assert mc.n_failed == 0
    assert np.all(np.abs(mc.estimates[:, 0] - 0.2) < 6 * mc.crb[0])


def test_monte_carlo_plot_of_one_parameter_is_a_histogram_with_the_crb_interval() -> None:
    mc = dmc.monte_carlo(HEATER, steps(), 8, 0.05, params=["h"], dt=HEATER_DT, n_workers=1)
    (ax,) = mc.plot("steps").axes
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("h error (%)", "realisations")
    assert sum(patch.get_height() for patch in ax.patches[:-1]) == mc.n_realisations  # every estimate counted
    band = ax.patches[-1]  # the shaded CRB interval
    half = 1.959963984540054 * 100.0 * mc.crb[0] / mc.theta_true[0]
    np.testing.assert_allclose([band.get_x(), band.get_x() + band.get_width()], [-half, half], rtol=1e-12)
