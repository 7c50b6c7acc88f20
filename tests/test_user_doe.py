"""The ``doe`` study kind on a user's own model: a first-order heater registered in a ``--models`` file.

The model is written here as text, saved to a temporary ``.py`` file and loaded by the command line, as a user would
(a study file never names code). Its study has two runs (two parameters) crossed with a small sweep of ``q_I``; its
information gain is checked against an independent computation with the public API on the same model, benchmark
and reference.
"""

import numpy as np
import pandas as pd
import pytest
from conftest import HEATER_SOURCE

import doe_mpc_cvx as dmc
from doe_mpc_cvx.cli import main
from doe_mpc_cvx.models import registry
from doe_mpc_cvx.studies.config import load_study

pytestmark = pytest.mark.usefixtures("isolated_registry")  # conftest: each test its own models file

HEATER = HEATER_SOURCE.format(kind="heater_d")

STUDY = """
study: heater_doe
model: {kind: heater_d, values: {tau: 25.0}}
n_steps: 80
benchmark: {kind: random_steps, seed: 3, min_dwell_s: 10.0, max_dwell_s: 30.0}
reference: {kind: benchmark}
disturbance: {t: 40.0, amplitude: -10.0}
controller: {param: tau, q_I: 0.5, horizon: 8}
outputs: {figures: [pareto, best], timeseries: true}
runs:
  - controller: {param: tau}
  - controller: {param: gain}
sweep:
  controller.q_I: [0.5, 2.0]
"""


def _write(tmp_path, study=STUDY):
    models = tmp_path / "heater_models.py"
    models.write_text(HEATER)
    config = tmp_path / "study.yaml"
    config.write_text(study)
    return models, config


def _independent_gain(param: str, q_I: float) -> float:
    """The FI gain of one point computed with the public API alone: the same heater, the APRBS benchmark of the
    study (at full amplitude: the heater's response to any power in [0, 100] W stays within its 20-80 degC), the
    benchmark's own response as the reference, the same disturbance on the benchmark and the closed loop."""
    model = registry.model_factory("heater_d")(tau=25.0)
    limits = model.default_limits()
    bench = dmc.random_steps(80, [0.0], [100.0], 10.0, 30.0, [5.0], [40.0], 3, dt=1.0)[:, 0]
    reference = dmc.output_response(model, bench, 1.0)
    step = dmc.InputStep(t=40.0, amplitude=-10.0)
    ctrl = dmc.DoeMpc(model, param=param, q_R=1.0, q_I=q_I, horizon=8, dt=1.0, limits=limits)
    res = dmc.run_closed_loop(model, ctrl, disturbance=step, reference=reference, n_steps=80)
    fisher_bench = dmc.fisher_information(model, dmc.applied_current(bench, step, limits, 1.0), param, dt=1.0)
    return 100.0 * (res.fisher / fisher_bench - 1.0)


def test_doe_study_of_a_user_model_runs_shows_caches_and_matches_the_public_api(tmp_path, capsys):
    models, config = _write(tmp_path)
    out = ["--out", str(tmp_path / "results"), "--quiet", "--jobs", "1"]
    # on two worker processes: each loads the models file, and the outcomes (and the figures' points) travel
    # without the user's model, which the receiving process builds again
    assert main(["run", str(config), "--models", str(models), *out[:-1], "2"]) == 0
    assert "4 points computed, 0 from cache, 0 with errors" in capsys.readouterr().out
    folder = tmp_path / "results" / "heater_doe"
    table = pd.read_csv(folder / "summary.csv", keep_default_na=False)
    assert (table["error"] == "").all() and list(table["param"]) == ["tau", "tau", "gain", "gain"]
    assert not any("_kpa" in c for c in table.columns)
    assert {"tracking_rmse", "max_slack", "fisher", "fisher_benchmark", "fisher_gain_pct"} <= set(table.columns)
    assert set(table["disturbance"]) == {"step -10 W at 40 s"}
    for _, row in table.iterrows():
        assert row["fisher_gain_pct"] == pytest.approx(_independent_gain(row["param"], row["q_I"]), rel=1e-8)
    markdown = (folder / "summary.md").read_text()
    assert "random-steps (APRBS) benchmark" in markdown and "80 samples of 1 s" in markdown and "in degC" in markdown
    assert {p.name for p in folder.glob("*.png")} == {f"{kind}_{param}_step_-10_W_at_40_s.png"
                                                     for kind in ("pareto", "best") for param in ("tau", "gain")}
    series = pd.read_csv(folder / "timeseries" / f"{table['run_id'][0]}.csv")
    assert {"t_s", "u", "y", "y_ref", "psi_tau", "slack_degc"} <= set(series.columns)

    assert main(["show", str(config), "--models", str(models), "--out", str(tmp_path / "results")]) == 0
    shown = capsys.readouterr().out
    assert "tracking_rmse" in shown and table["run_id"][0] in shown

    assert main(["run", str(config), "--models", str(models), *out]) == 0
    assert "0 points computed, 4 from cache" in capsys.readouterr().out

    models.write_text(HEATER.replace("ambient=20.0", "ambient=21.0"))  # the model's code changed, not the study
    assert main(["run", str(config), "--models", str(models), *out]) == 0
    assert "4 points computed, 0 from cache" in capsys.readouterr().out


def test_operating_point_and_steps_references_in_the_models_units_and_no_tracking_weight(tmp_path, capsys):
    study = STUDY.replace("reference: {kind: benchmark}", "reference: {steps: [[0, 40.0], [30, 45.0]]}").replace(
        "controller: {param: tau, q_I: 0.5, horizon: 8}",
        "controller: {param: tau, q_R: 0.0, q_I: 0.5, horizon: 8, reversal_starts: 2}")
    models, config = _write(tmp_path, study)
    assert main(["validate", str(config), "--models", str(models)]) == 0
    assert "ok, study 'heater_doe', 4 points" in capsys.readouterr().out
    from doe_mpc_cvx.studies.experiment import Experiment

    exp = Experiment.from_config(load_study(config).runs[0])
    assert exp.reference[0] == 40.0 and exp.reference[-1] == 45.0 and exp.reference.size == 80 + 8
    assert exp.dt == 1.0 and exp.limits.u_max == 100.0 and exp.benchmark_u.shape == (80,)
    config.write_text(STUDY.replace("reference: {kind: benchmark}", "reference: {kind: operating_point}"))
    exp = Experiment.from_config(load_study(config).runs[0])
    assert np.all(exp.reference == 40.0)


def test_the_committed_cathode_studies_keep_their_run_ids():
    for name in ("paper", "sweep_V", "sweep_c"):
        committed = pd.read_csv(f"results/{name}/summary.csv", keep_default_na=False)
        assert [p.run_id() for p in load_study(f"experiments/{name}.yaml").runs] == list(committed["run_id"])


@pytest.mark.parametrize("change, message", [
    (("kind: heater_d,", "kind: nosuch,"), "model.kind = 'nosuch': unknown model kind; known: cathode, heater_d"),
    (("tau: 25.0", "R0: 3.0"), "model.values.R0: not a parameter of model 'heater_d'; its parameters are tau, gain"),
    (("tau: 25.0", "tau: -1.0"), "model.values.tau = -1.0: model 'heater_d' refuses it: ValueError"),
    (("{param: gain}", "{param: R}"), "runs[1].controller.param = 'R': not a parameter of model 'heater_d'; its "
                                      "parameters are tau, gain"),
    (("n_steps: 80", "n_steps: 80\nlimits: {u_min: [0.0, 1.0], u_max: 100.0, du_dt_max: 5.0}"),
     "limits: limits.u_min = (0.0, 1.0) has 2 values; give one or 1"),
    (("reference: {kind: benchmark}", "reference: {steps: [[0, 40.0], [20, 90.0]]}"),
     "reference.steps[1] = [20.0, 90.0]: the reference 90 lies outside the output limits [20, 80] (degC)"),
    (("n_steps: 80", "n_steps: 80\nlimits: {u_min: 0.0, u_max: 100.0, du_dt_max: 5.0, y_min: 50.0}\n"
                     "reference: {kind: operating_point}"), "the reference 40 lies outside the output limits"),
    (("{t: 40.0,", "{t: 80.0,"), "disturbance.t = 80.0: must lie inside the experiment, [0, 80) s"),
    (("kind: random_steps,", "kind: polarization_curve,"), "benchmark.kind = 'polarization_curve'"),
])
@pytest.mark.parametrize("command", ["validate", "run"])
def test_user_model_doe_mistakes_are_one_line_and_exit_2(tmp_path, capsys, change, message, command):
    text = STUDY.replace(*change)
    if "reference: {kind: operating_point}" in text:
        text = text.replace("reference: {kind: benchmark}\n", "")
    models, config = _write(tmp_path, text)
    extra = ["--out", str(tmp_path), "--quiet"] if command == "run" else []
    assert main([command, str(config), "--models", str(models), *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err and "Traceback" not in err, err
    assert not (tmp_path / "heater_doe").exists()


def test_pulse_starts_in_the_models_time_unit_leave_the_rest_where_the_tangent_is_flat(tmp_path, capsys):
    """On the operating point the heater's sensitivity to tau is zero and so is the tangent at the shifted plan:
    the single start stays at rest (no information); a 2 s pulse start (two samples of 1 s) begins an excitation.
    A rise beyond half the horizon is that point's error row (exit 1), naming the option and the sample counts."""
    study = STUDY.replace("reference: {kind: benchmark}", "reference: {kind: operating_point}").replace(
        "disturbance: {t: 40.0, amplitude: -10.0}\n", "").replace("controller: {param: tau, q_I: 0.5, horizon: 8}",
                                                                 "controller: {param: tau, q_I: 5.0, horizon: 8}")
    study = study[:study.index("runs:")] + ("runs:\n  - controller: {pulse_starts: []}\n"
                                            "  - controller: {pulse_starts: [2.0]}\n"
                                            "  - controller: {pulse_starts: [5.0]}\n")
    models, config = _write(tmp_path, study)
    assert main(["run", str(config), "--models", str(models), "--out", str(tmp_path), "--quiet", "--jobs", "1"]) == 1
    assert "1 point: pulse_starts: a rise of 5" in capsys.readouterr().err
    table = pd.read_csv(tmp_path / "heater_doe" / "summary.csv", keep_default_na=False)
    rest, pulse, too_long = (table.iloc[i] for i in range(3))
    assert rest["error"] == "" and float(rest["fisher"]) == 0.0
    assert pulse["error"] == "" and float(pulse["fisher"]) > 1.0 and float(pulse["tracking_rmse"]) > 1.0
    assert "pulse_starts: a rise of 5 is 5 samples of 1; a pulse must rise for 1 to 4 samples" in too_long["error"]
