"""examples/realtime.py for a few seconds: a plant process at wall-clock 10 Hz and the session against a deadline.

No timing is asserted (the machine is shared): the run must complete, its record must agree with what the plant
process applied, whatever the deadline misses were, and the commands must hold the limits.
"""

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import doe_mpc_cvx as dmc

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from realtime import PlantLostError, run_realtime


def test_a_few_seconds_against_a_real_time_plant_process(tmp_path):
    report = run_realtime(seconds=3.0, param="V", deadline_s=0.02, noise_pa=100.0, seed=2)
    res = report.result
    assert res.n_steps == 30 and report.step_times_s.shape == (30,)
    # the session booked exactly what the plant held, misses included
    np.testing.assert_array_equal(res.u, report.plant_applied)
    assert report.deadline_misses == int(np.sum(res.u != res.u_cmd))
    lim = res.limits
    u = np.concatenate([[50.0], res.u_cmd])
    assert np.all(np.abs(np.diff(u)) <= lim.du_dt_max * res.dt + 1e-9) and u.min() >= 0.0 and u.max() <= 350.0
    # so does what the plant held: a late command is discarded, never applied an interval late
    held = np.concatenate([[50.0], report.plant_applied])
    assert np.all(np.abs(np.diff(held)) <= lim.du_dt_max * res.dt + 1e-9)
    assert np.isfinite(report.fisher_gain_pct) and "deadline misses" in report.summary()
    schedule = res.schedule(tmp_path / "schedule.csv")
    loaded = pd.read_csv(tmp_path / "schedule.csv")
    assert list(loaded) == ["t_s", "I_A"] and len(loaded) == 31
    np.testing.assert_allclose(loaded["t_s"], np.arange(31) * 0.1, atol=1e-12)
    np.testing.assert_allclose(loaded["I_A"][:30], res.u_cmd, rtol=1e-9)
    np.testing.assert_array_equal(schedule["I_A"][:30], res.u_cmd)


def test_late_commands_are_discarded_and_the_held_current_only_moves_on_time():
    """With a zero deadline (almost) every command is late: the plant holds the last command that came in time, so
    the current it held changes at most once per punctual command, and never faster than the rate limit. How many
    are late depends on the scheduler (on a loaded machine the plant process may be preempted between its reading
    and its poll, and a command then arrives in time): at least one must be, for the late path to be exercised."""
    report = run_realtime(seconds=1.0, param="V", deadline_s=0.0, seed=1)
    assert report.deadline_misses >= 1
    np.testing.assert_array_equal(report.result.u, report.plant_applied)
    held = np.concatenate([[50.0], report.plant_applied])
    assert np.count_nonzero(np.diff(held)) <= 10 - report.deadline_misses
    assert np.all(np.abs(np.diff(held)) <= report.result.limits.du_dt_max * 0.1 + 1e-9)


def test_a_plant_process_that_dies_mid_run_stops_the_experiment_with_its_record_kept():
    report = run_realtime(seconds=3.0, param="V", seed=3, plant_dies_after=10)
    assert report.stopped.startswith("the plant process ended before sample 10; stopped at sample 10")
    assert report.result.n_steps == 9  # the intervals measured before the crash
    u = np.concatenate([[50.0], report.result.u_cmd])
    assert np.all(np.abs(np.diff(u)) <= report.result.limits.du_dt_max * 0.1 + 1e-9)


def test_a_plant_process_that_dies_at_once_is_one_error():
    with pytest.raises(PlantLostError, match="ended before sample 0"):
        run_realtime(seconds=1.0, param="V", plant_dies_after=0)


def test_a_schedule_names_every_input_with_its_unit():
    tank = dmc.quadruple_tank()
    res = dmc.run_closed_loop(tank, dmc.DoeMpc(tank, param="a1", q_I=1.0, horizon=5, convexify="fold"),
                              reference=np.tile([12.5, 12.5], (6, 1)))
    schedule = res.schedule()
    assert list(schedule) == ["t_s", "v1_V", "v2_V"]
    np.testing.assert_array_equal(schedule[["v1_V", "v2_V"]].to_numpy()[:6], res.u_cmd)
