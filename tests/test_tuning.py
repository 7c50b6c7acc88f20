"""q_I from a tracking tolerance: the closed loop at the chosen q_I spends the tolerated RMSE within 10 %."""

import numpy as np
import pandas as pd
import pytest
from conftest import HEATER_DT, heater_reference

import doe_mpc_cvx as dmc
from doe_mpc_cvx.control.tuning import information_weight_for_rmse

SETTINGS = {"horizon": 20, "dt": HEATER_DT}


def test_the_chosen_q_i_uses_the_tolerance_and_is_cached(heater, tmp_path):
    ref = heater_reference(120)
    answer = information_weight_for_rmse(heater, 6.0, reference=ref, controller=SETTINGS, cache_dir=tmp_path)
    assert answer.within_tolerance and not answer.from_cache and answer.q_I > 0
    # an independent closed loop at the chosen q_I tracks with the reported RMSE, inside the 10 % band
    res = dmc.run_closed_loop(heater, dmc.DoeMpc(heater, q_I=answer.q_I, **SETTINGS, convexify="fold"), reference=ref)
    assert res.tracking_rmse[0] == pytest.approx(answer.rmse, rel=1e-12)
    assert 0.9 * 6.0 <= res.tracking_rmse[0] <= 6.0
    assert answer.runs[0][0] == 0.0 and answer.runs[0][1] < 6.0
    cached = information_weight_for_rmse(heater, 6.0, reference=ref, controller=SETTINGS, cache_dir=tmp_path)
    assert cached.from_cache and cached.q_I == answer.q_I and cached.runs == answer.runs
    other = information_weight_for_rmse(heater, 5.5, reference=ref, controller=SETTINGS, cache_dir=tmp_path)
    assert not other.from_cache and other.rmse <= 5.5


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
controller: {param: V, q_I: {max_rmse: 4.0}}
reference: {steps: [[0.0, 110000], [15.0, 125000]]}
outputs: {figures: [], timeseries: false}
"""


def test_a_study_file_may_give_q_i_as_a_tracking_tolerance(tmp_path):
    """``q_I: {max_rmse: 4}``: the summary reports the q_I chosen, whose run tracks within 10 % below 4 kPa, and
    an independent closed loop at that q_I reproduces the row; the rerun takes the point from the cache."""
    from doe_mpc_cvx.studies.config import load_study
    from doe_mpc_cvx.studies.experiment import Experiment
    from doe_mpc_cvx.studies.runner import RunOptions, run_study

    (tmp_path / "tolerance.yaml").write_text(TOLERANCE_STUDY)
    study = load_study(tmp_path / "tolerance.yaml")
    options = RunOptions(out_root=tmp_path / "results", jobs=1, progress=False)
    report = run_study(study, options)
    assert (report.computed, report.failed) == (1, 0)
    row = pd.read_csv(report.folder / "summary.csv").iloc[0]
    assert row["run_id"].startswith("V_qIrmse4_none_") and row["q_I"] > 0
    assert 0.9 * 4.0 <= row["tracking_rmse_kpa"] <= 4.0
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

    (tmp_path / "tolerance.yaml").write_text(TOLERANCE_STUDY.replace("{max_rmse: 4.0}", q_i))
    with pytest.raises(dmc.ConfigError) as info:
        load_study(tmp_path / "tolerance.yaml")
    message = str(info.value)
    assert "controller.q_I" in message and expected in message and "\n" not in message
