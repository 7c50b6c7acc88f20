"""q_I from a tracking tolerance: the closed loop at the chosen q_I spends the tolerated RMSE within 10 %."""

import numpy as np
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
