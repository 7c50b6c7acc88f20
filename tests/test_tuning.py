"""q_I from a tracking tolerance: the closed loop at the chosen q_I spends the tolerated RMSE within 10 %."""

from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from conftest import HEATER_DT, heater_reference

import doe_mpc_cvx as dmc
from doe_mpc_cvx.control import tuning
from doe_mpc_cvx.control.tuning import information_weight_for_rmse

SETTINGS = {"horizon": 20, "dt": HEATER_DT}


def decades(answer: dmc.InformationWeight) -> float:
    """How far the model's scale (the search's start) lies from the answer, in decades."""
    return abs(float(np.log10(answer.q_I / answer.start)))


def test_the_chosen_q_i_uses_the_tolerance(heater):
    ref = heater_reference(120)
    answer = information_weight_for_rmse(heater, 6.0, reference=ref, controller=SETTINGS)
    assert answer.within_tolerance and answer.q_I > 0 and decades(answer) < 2
    # an independent closed loop at the chosen q_I tracks with the reported RMSE, inside the 10 % band
    res = dmc.run_closed_loop(heater, dmc.DoeMpc(heater, q_I=answer.q_I, **SETTINGS), reference=ref)
    assert res.tracking_rmse[0] == answer.rmse and 0.9 * 6.0 <= answer.rmse <= 6.0
    np.testing.assert_array_equal(answer.result.u, res.u)
    assert answer.runs[0][0] == 0.0 and answer.runs[0][1] < 6.0


def test_the_search_runs_the_experiment_and_starts_from_the_models_scale(model):
    """The cathode's V design over its first 300 benchmark samples: every run is that experiment, the chosen q_I's
    run (rerun independently) has the reported RMSE exactly, inside the band, and the start lies within two
    decades of the answer."""
    settings = {"param": "V", "r": 0.3, "horizon": 20}
    answer = information_weight_for_rmse(model, 2.0, n_steps=300, controller=settings)
    res = dmc.run_closed_loop(model, dmc.DoeMpc(model, q_I=answer.q_I, **settings), n_steps=300)
    assert answer.result.n_steps == res.n_steps == 300
    assert res.tracking_rmse_display[0] == answer.rmse and answer.within_tolerance and 1.8 <= answer.rmse <= 2.0
    np.testing.assert_array_equal(answer.result.u, res.u)
    assert answer.q_I == max(q for q, rmse in answer.runs if rmse <= 2.0) and decades(answer) < 2


def battery_cell() -> dmc.GreyBoxModel:
    """A battery cell's equivalent circuit: open-circuit voltage 3.7 V less two RC branches (R1 C1: 1 s, R2 C2:
    40 s), discharged at 5 A at the operating point; current in A, terminal voltage in V, sampled every second."""

    def matrices(th):
        r1, c1, r2, c2 = th
        a = np.array([[-1.0 / (r1 * c1), 0.0], [0.0, -1.0 / (r2 * c2)]])
        return a, np.array([[1.0 / c1], [1.0 / c2]]), np.array([[-1.0, -1.0]])

    def operating_point(th):
        x0 = 5.0 * np.array([th[0], th[2]])
        return x0, np.array([3.7 - x0.sum()])

    info = dmc.ModelInfo(input_names=("I",), output_names=("U",), input_units=("A",), output_units=("V",),
                         output_scale=(1.0,), sample_time_s=1.0,
                         limits=dmc.Limits(u_min=-20.0, u_max=20.0, du_dt_max=10.0, y_min=3.0, y_max=4.2))
    return dmc.GreyBoxModel.linear(matrices, {"R1": 0.01, "C1": 100.0, "R2": 0.02, "C2": 2000.0}, n_inputs=1,
                                   operating_point=operating_point, u0=5.0, info=info)


@pytest.mark.parametrize("settings", [{"param": ["C1", "C2"]}, {"criterion": "D"}], ids=["capacitances", "D"])
def test_the_start_is_within_two_decades_on_another_model(settings):
    """A battery cell (1 mV noise, voltage steps of 5 mV every 100 s), its capacitances or all four parameters
    D-optimally: the model's scale is within two decades of the q_I whose run spends 30 mV, and that run is in the
    band. (The pure tracking run's small steps carry little information: its information alone, ``q_R e^2 / s^2``,
    is 2.5 and 2.3 decades off; for D, the curvature at the prior's ``W`` alone 4.4 decades.)"""
    cell = battery_cell()
    ref = cell.operating_point().y0[0] + 0.005 * ((np.arange(300) // 100) % 2)
    answer = information_weight_for_rmse(cell, 0.03, reference=ref, controller={**settings, "horizon": 30,
                                                                                "sigma": 1e-3})
    assert answer.within_tolerance and 0.027 <= answer.rmse <= 0.03 and decades(answer) < 2


def fake_closed_loop(monkeypatch, curve, refused_above=np.inf, **search):
    """The search on a fake closed loop whose RMSE at q_I is ``curve(q_I)``, from the start 1; a controller above
    ``refused_above`` is refused."""
    def controller(model, q_I, **kwargs):
        if q_I > refused_above:
            raise dmc.ControllerError("the QP is numerically meaningless")
        return SimpleNamespace(q_I=q_I)

    monkeypatch.setattr(tuning, "DoeMpc", controller)
    monkeypatch.setattr(tuning, "run_closed_loop", lambda model, ctrl, *args, **kwargs: SimpleNamespace(
        q_I=ctrl.q_I, tracking_rmse_display=np.array([curve(ctrl.q_I)])))
    monkeypatch.setattr(tuning, "_start", lambda *args: 1.0)
    return information_weight_for_rmse(None, 1.0, **search)


@pytest.mark.parametrize("bound", ["q_max", "refused"])
def test_a_loose_target_ends_at_the_largest_admissible_weight(monkeypatch, bound):
    """Every weight tracks within half the target: the search ends at the bound (q_max) or just below the weights
    whose controller is refused (it counts them as too large), with ``loose`` set; it never goes beyond either."""
    answer = fake_closed_loop(monkeypatch, lambda q: 0.5, **({"q_max": 1e9} if bound == "q_max" else {}),
                              refused_above=np.inf if bound == "q_max" else 3e4)
    assert answer.loose and not answer.within_tolerance and answer.rmse == 0.5
    if bound == "q_max":
        assert answer.q_I == 1e9 and max(q for q, _ in answer.runs) == 1e9 and len(answer.runs) == 11
    else:
        assert 3e4 / (1 + 1e-3) < answer.q_I <= 3e4 and all(np.isinf(r) for q, r in answer.runs if q > 3e4)


def test_a_non_monotone_rmse_gives_the_largest_weight_tried_within_the_tolerance(monkeypatch):
    """The RMSE falls from 0.85 to 0.6 as q_I rises past 30, is in the band on [60, 80) and fails above: the
    answer is the largest weight tried within max_rmse, in the band, with its own run."""

    def curve(q):
        return next((value for upper, value in ((1e-9, 0.1), (30, 0.85), (60, 0.6), (80, 0.95)) if q < upper), 3.0)

    answer = fake_closed_loop(monkeypatch, curve)
    passed = [q for q, rmse in answer.runs if rmse <= 1.0]
    assert [rmse for _, rmse in answer.runs] == [0.1, 0.85, 0.85, 3.0, 0.85, 0.85, 0.6, 0.95]
    assert answer.q_I == max(passed) and 60 <= answer.q_I < 80 and answer.within_tolerance
    assert answer.rmse == 0.95 and answer.result.q_I == answer.q_I


def test_an_rmse_that_jumps_across_the_band_spends_the_budget_on_the_jump(monkeypatch):
    """No q_I is in the band when the RMSE jumps from 0.5 to 3 at q_I = 50: the search ends, not within the
    tolerance, at the largest weight below the jump once its bracket is narrower than the resolution, before the
    budget of runs."""
    answer = fake_closed_loop(monkeypatch, lambda q: 0.5 if q < 50 else 3.0)
    assert not answer.within_tolerance and answer.rmse == 0.5 and len(answer.runs) < 25
    assert answer.q_I < 50 <= answer.q_I * (1 + tuning.RESOLUTION)


def test_targets_of_one_front_share_their_runs(monkeypatch):
    """A smooth RMSE curve rmse = 0.01 q^0.7: each of five targets is answered within its band by the same
    search as one target alone, the later ones from the runs of the earlier (fewer runs than five searches), and a
    target below the q_I = 0 RMSE by the q_I = 0 run itself."""
    fake_closed_loop(monkeypatch, lambda q: 0.01 * q**0.7 + 0.05)
    targets = [0.04, 0.5, 1.0, 2.0, 4.0]
    answers = tuning.information_weights_for_rmse(None, targets)
    assert answers[0].q_I == 0.0 and answers[0].rmse == 0.05 > answers[0].max_rmse
    alone = [information_weight_for_rmse(None, e) for e in targets[1:]]
    for answer, single in zip(answers[1:], alone, strict=True):
        assert answer.within_tolerance and 0.9 * answer.max_rmse <= answer.rmse <= answer.max_rmse
        assert single.within_tolerance
    assert len(answers[-1].runs) < sum(len(single.runs) for single in alone)


def test_a_tolerance_below_the_pure_tracking_error_is_refused(heater):
    with pytest.raises(dmc.ControllerError, match="even q_I = 0 tracks with RMSE"):
        information_weight_for_rmse(heater, 1.0, reference=heater_reference(60), controller=SETTINGS)
    with pytest.raises(dmc.ControllerError, match="max_rmse"):
        information_weight_for_rmse(heater, -1.0, reference=heater_reference(60), controller=SETTINGS)
    assert np.isfinite(information_weight_for_rmse(heater, 6.0, reference=heater_reference(60), max_runs=3,
                                                   controller=SETTINGS).q_I)


TOLERANCE_STUDY = """
study: tolerance
n_steps: 300
controller: {param: V, q_I: {max_rmse: 5.0}}
reference: {steps: [[0.0, 110000], [15.0, 125000]]}
outputs: {figures: [], timeseries: false}
"""


def test_a_study_file_may_give_q_i_as_a_tracking_tolerance(tmp_path):
    """``q_I: {max_rmse: 5}``: the summary reports the q_I chosen, whose run tracks within 10 % below 5 kPa, and
    an independent closed loop at that q_I reproduces the row; the rerun takes the point from the cache. (At 4 kPa
    the band lies where the RMSE jumps from 3.6 to 4.5 kPa, at q_I = 667.8, in a window 3e-5 wide: 20 runs.)"""
    from doe_mpc_cvx.studies.config import load_study
    from doe_mpc_cvx.studies.experiment import Experiment
    from doe_mpc_cvx.studies.runner import RunOptions, run_study

    (tmp_path / "tolerance.yaml").write_text(TOLERANCE_STUDY)
    study = load_study(tmp_path / "tolerance.yaml")
    options = RunOptions(out_root=tmp_path / "results", jobs=1, progress=False)
    report = run_study(study, options)
    assert (report.computed, report.failed) == (1, 0)
    row = pd.read_csv(report.folder / "summary.csv").iloc[0]
    assert row["run_id"].startswith("V_qIrmse5_none_") and row["q_I"] > 0
    assert 0.9 * 5.0 <= row["tracking_rmse_kpa"] <= 5.0
    exp = Experiment.from_config(study.runs[0])
    res = dmc.run_closed_loop(exp.model, exp.controller(q_I=row["q_I"]), reference=exp.reference,
                              n_steps=exp.benchmark_u.size)
    assert res.tracking_rmse_kpa == pytest.approx(row["tracking_rmse_kpa"], rel=1e-6)
    again = run_study(study, options)
    assert (again.computed, again.cached) == (0, 1)
    assert pd.read_csv(again.folder / "summary.csv").iloc[0]["q_I"] == row["q_I"]


@pytest.mark.parametrize(("q_i", "expected"), [
    ("{max_rmse: -4.0}", "q_I.max_rmse: must be a finite number in [1e-06, 1000] kPa"),
    ("{max_rmse: 4.0, band: 1}", "q_I.band: Extra inputs are not permitted"),
    ("{tolerance: 0.1}", "q_I.max_rmse: Field required"),
    ("'5'", "per kPa^2, not text: write the number without quotes, or {max_rmse: e}"),
])
def test_a_wrong_tracking_tolerance_is_one_line_naming_the_key(tmp_path, q_i, expected):
    from doe_mpc_cvx.studies.config import load_study

    (tmp_path / "tolerance.yaml").write_text(TOLERANCE_STUDY.replace("{max_rmse: 5.0}", q_i))
    with pytest.raises(dmc.ConfigError) as info:
        load_study(tmp_path / "tolerance.yaml")
    message = str(info.value)
    assert "controller.q_I" in message and expected in message and "\n" not in message
