"""What ``validate`` accepts, ``run`` runs (exit 0): the q_I search stays within the schema's bound, a loose
tracking target runs at the largest admissible weight and says so, an unreachable one is refused by ``validate``;
every reference form has the same bounds; a plant resting outside the output limits is refused; a reference
beyond them runs with a warning."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
import yaml

from doe_mpc_cvx.cli import main

SHORT = """
study: accepted
n_steps: 120
controller: {param: V, horizon: 5}
outputs: {figures: [], timeseries: false}
"""


def _study(tmp_path: Path, extra: str) -> Path:
    path = tmp_path / "accepted.yaml"
    path.write_text(SHORT + extra)
    return path


def _run(config: Path, out: Path) -> int:
    return main(["run", str(config), "--out", str(out), "--jobs", "1", "--quiet"])


@pytest.mark.parametrize("param, target", [("V", 1000), ("c", 50)])
def test_a_loose_tracking_target_runs_at_the_largest_admissible_q_i_and_says_so(tmp_path, capsys, param, target):
    """The issue's files: the search went past 1e9 and the point failed as "numerically meaningless"."""
    config = _study(tmp_path, f"runs: [{{controller: {{param: {param}, q_I: {{max_rmse: {target}}}}}}}]\n")
    assert main(["validate", str(config)]) == 0
    assert _run(config, tmp_path) == 0
    err = capsys.readouterr().err
    row = pd.read_csv(tmp_path / "accepted" / "summary.csv", keep_default_na=False).iloc[0]
    assert row["error"] == "" and row["q_I"] == 1e9 and row["tracking_rmse_kpa"] < 0.9 * target
    assert row["warning"].startswith(f"q_I: {{max_rmse: {target}}} is loose: the largest admissible q_I, 1e+09,")
    assert err == f"warning: accepted: 1 point: {row['warning']}\n"
    assert f"- {row['run_id']}: {row['warning']}" in (tmp_path / "accepted" / "summary.md").read_text()


def test_an_unreachable_tracking_target_is_refused_by_validate_naming_the_reachable_range(tmp_path, capsys):
    config = _study(tmp_path, "runs: [{controller: {q_I: {max_rmse: 0.5}}}]\nreference: {steps: [[0, 150000]]}\n")
    assert main(["validate", str(config)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {config}: point V_qIrmse0.5_none_")
    assert ("max_rmse = 0.5 kPa is unreachable: even q_I = 0 tracks with RMSE 32.81 kPa, so the reachable targets "
            "are max_rmse >= 32.81 kPa") in err


@pytest.mark.parametrize("rows", ["0,1\n", "0,1e-300\n5,110000\n", "0,2e7\n"])
def test_a_csv_reference_has_the_bounds_of_a_steps_reference(tmp_path, capsys, rows):
    (tmp_path / "profile.csv").write_text("t_s,y_Pa\n" + rows)
    config = _study(tmp_path, "reference: {path: profile.csv}\n")
    assert main(["validate", str(config)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "y_Pa an absolute pressure in [1e3, 1e7] Pa" in err
    steps = _study(tmp_path, "reference: {steps: [[0, 999.0]]}\n")
    assert main(["validate", str(steps)]) == 2
    assert "reference.steps.0.1 = 999.0: must be a finite number in [1000, 1e+07] Pa" in capsys.readouterr().err


@pytest.mark.parametrize("section, key", [("plant: {V: 99, c: 1.0e-12}", "plant = {'c': 1e-12, 'V': 99.0}"),
                                          ("model: {c: 1.0e-12}", "model"),
                                          ("model: {p_atm: 50000.0}", "model")])
def test_a_plant_resting_outside_the_output_limits_is_refused_in_one_line(tmp_path, capsys, section, key):
    """``plant: {V: 99, c: 1e-12}`` ran and reported a tracking RMSE of 3.5e6 kPa with exit 0."""
    config = _study(tmp_path, section + "\n")
    for command in ("validate", "run"):
        assert main([command, str(config), *(["--out", str(tmp_path)] if command == "run" else [])]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"error: {config}: {key}: the ")
        assert "steady pressure at u0 = 50 A is" in err and "outside the output limits [101.325, 160] kPa" in err
    assert not (tmp_path / "accepted").exists()


def test_a_reference_beyond_the_output_limits_runs_with_a_warning(tmp_path, capsys):
    (tmp_path / "profile.csv").write_text("t_s,y_Pa\n0,120000\n4,200000\n")
    config = _study(tmp_path, "reference: {path: profile.csv}\n")
    assert main(["validate", str(config)]) == 0
    assert _run(config, tmp_path) == 0
    err = capsys.readouterr().err
    row = pd.read_csv(tmp_path / "accepted" / "summary.csv", keep_default_na=False).iloc[0]
    assert row["warning"] == "the reference reaches 200 kPa, above the output limit y_max = 160 kPa"
    assert err == f"warning: accepted: 1 point: {row['warning']}\n"


#: Files of the hostile campaign that validate accepted and run failed on (tests/hostile_configs.py): the changes to
#: its short studies, and what was wrong.
CAMPAIGN_FINDS = {
    "quadtank, a tank runs dry": ("multi_quadtank", {"model.values.a3": 0.4995, "model.values.a1": 0.07461,
                                                     "runs[0].q_I": 2533.0}),  # NaN levels
    "quadtank, information beyond rounding": ("multi_quadtank", {"model.values.a3": 2.624, "model.values.a1":
                                                                 0.07902, "controller.q_R": 5.335e-06}),
    "validation, fits beyond V = 100 m^3": ("validation", {"model.c": 6.698e-4, "model.V": 10.39, "sigma": 29.25,
                                                           "designs[2].q_I": 4.632e6}),  # the fits' ModelError
}


@pytest.mark.parametrize("name", sorted(CAMPAIGN_FINDS))
def test_what_the_campaign_found_validate_accepting_now_runs(tmp_path, capsys, name):
    from hostile_configs import _set_path, _small

    kind, values = CAMPAIGN_FINDS[name]
    tree = _small(kind)
    for key, value in values.items():
        tree = _set_path(tree, key, value)
    config = tmp_path / "found.yaml"
    config.write_text(yaml.safe_dump(tree))
    assert main(["validate", str(config)]) == 0
    assert _run(config, tmp_path) == 0
    assert capsys.readouterr().err == ""


def test_a_validation_design_refused_on_a_mismatch_plant_is_refused_by_validate(tmp_path, capsys):
    """The oracle design is built on the mismatch case's plant: where that controller is refused, validate says so
    (the run stopped with exit 2 after its first closed loops)."""
    from hostile_configs import _set_path, _small

    tree = _set_path(_set_path(_small("validation"), "model.c", 0.001205), "designs[2].q_I", 1.483e-4)
    config = tmp_path / "refused.yaml"
    config.write_text(yaml.safe_dump(tree))
    assert main(["validate", str(config)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {config}: design doe_V: on the plant V=0.007: the outputs do not depend on ")


PARETO_QUADTANK = """
kind: pareto
study: fronts
model: {kind: quadtank}
n_steps: 40
benchmark: {kind: random_steps, seed: 0, min_dwell_s: 20.0, max_dwell_s: 80.0}
horizon: 5
fronts: {a1: {tangent_q_I: [300.0], tangent_r: [0.0]}}
"""


@pytest.mark.parametrize("kind", ["multi", "pareto"])
def test_a_steps_reference_beyond_the_output_limits_is_refused_by_every_kind(tmp_path, capsys, kind):
    """As a doe study of a registered model refuses it (the multi and Pareto kinds ran a 1e5 cm level)."""
    from hostile_configs import _small

    tree = _small("multi_quadtank") if kind == "multi" else yaml.safe_load(PARETO_QUADTANK)
    tree["reference"] = {"steps": [[0.0, 12.0], [20.0, 30.0]]}
    config = tmp_path / "levels.yaml"
    config.write_text(yaml.safe_dump(tree))
    assert main(["validate", str(config)]) == 2
    err = capsys.readouterr().err
    assert err == (f"error: {config}: reference.steps[1] = [20.0, 30.0]: the reference 30, 30 lies outside the output "
                   "limits [4, 19], [4, 19] (cm, cm); give levels within them or widen limits.y_min/y_max\n")
    tree["reference"] = {"steps": [[0.0, 12.0], [20.0, 15.0]]}
    config.write_text(yaml.safe_dump(tree))
    assert main(["validate", str(config)]) == 0
