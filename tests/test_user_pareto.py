"""Pareto studies of a user's own model, registered in a Python file named by ``--models``.

A first-order heater (linear) and a nonlinear one (in minutes) are written here as text and loaded by the command
line, as a user would. The study's numbers are checked against an independent computation with the public API on
the same model, benchmark and reference; the offline optimum is left out, with its reason, for the nonlinear model.
"""

import numpy as np
import pandas as pd
import pytest

import doe_mpc_cvx as dmc
from doe_mpc_cvx.cli import main
from doe_mpc_cvx.studies.pareto_config import FRONT_COLUMNS, MODEL_FRONT_COLUMNS

pytestmark = pytest.mark.usefixtures("isolated_registry")  # conftest: each test its own models file

MODELS = '''
import numpy as np

import doe_mpc_cvx as dmc

LIMITS = dmc.Limits(u_min=0.0, u_max=100.0, du_dt_max=5.0)


@dmc.register_model("heater_pp")
def heater(tau=30.0, gain=0.5):
    def matrices(th):
        return np.array([[-1.0 / th[0]]]), np.array([[th[1] / th[0]]]), np.array([[1.0]])

    info = dmc.ModelInfo(input_names=("P",), output_names=("T",), input_units=("W",), output_units=("K",),
                         limits=LIMITS, sample_time_s=1.0)
    return dmc.GreyBoxModel.linear(matrices, {"tau": tau, "gain": gain}, 1, u0=50.0, info=info)


@dmc.register_model("heater_nl")
def heater_nl(tau=20.0, gain=0.5):
    def f(x, u, th):  # a heat loss that grows with the temperature
        return np.array([(th[1] * u[0] - x[0] - 0.01 * x[0] ** 2) / th[0]])

    info = dmc.ModelInfo(input_names=("P",), output_names=("T",), input_units=("W",), output_units=("K",),
                         limits=LIMITS, sample_time_s=1.0, time_unit="min")
    return dmc.GreyBoxModel.nonlinear(f, lambda x, th: x, theta={"tau": tau, "gain": gain}, u0=50.0, x0=[20.0],
                                      info=info)
'''

STUDY = """
kind: pareto
study: heater_pareto
model: {kind: heater_pp, values: {tau: 25.0}}
n_steps: 40
benchmark: {kind: prbs, bit_s: 8, seed: 1}
reference: {steps: [[0, 0.0], [10, 3.0]]}
q_R: 1.0
horizon: 8
fronts: {tau: {tangent_q_I: [0.1, 3.0], tangent_r: [0.1], offline_q_I: [1.0], offline_r: [0.1]}}
offline: {reversals: [2], max_iter: 3}
"""

NONLINEAR = """
kind: pareto
study: heater_nl_pareto
model: {kind: heater_nl}
n_steps: 30
benchmark: {kind: random_steps, seed: 2, min_dwell_s: 5, max_dwell_s: 10}
reference: benchmark
horizon: 6
disturbances: [none, {t: 10, amplitude: -10}]
fronts: {gain: {tangent_q_I: [10.0], tangent_r: [0.1], offline_q_I: [1.0, 2.0]}}
"""


def _write(tmp_path, study=STUDY):
    models = tmp_path / "heater_models.py"
    models.write_text(MODELS)
    config = tmp_path / "study.yaml"
    config.write_text(study)
    return models, config


def _independent(q_I_values):
    """The heater's benchmark row and tangent points with the public API alone: model, PRBS, reference steps,
    DoeMpc, run_closed_loop, fisher_information."""
    matrices = lambda th: (np.array([[-1.0 / th[0]]]), np.array([[th[1] / th[0]]]), np.array([[1.0]]))  # noqa: E731
    limits = dmc.Limits(u_min=0.0, u_max=100.0, du_dt_max=5.0)
    info = dmc.ModelInfo(input_names=("P",), output_names=("T",), input_units=("W",), output_units=("K",),
                         limits=limits, sample_time_s=1.0)
    model = dmc.GreyBoxModel.linear(matrices, {"tau": 25.0, "gain": 0.5}, 1, u0=50.0, info=info)
    n = 40
    bench = dmc.prbs(n, 50.0, limits, 0.0, 100.0, 8.0, 1, 1.0)  # the full input range keeps the (unlimited) output
    reference = np.where((np.arange(n) + 1) * 1.0 >= 10.0, 3.0, 0.0)  # each level from its time on
    fisher_bench = dmc.fisher_information(model, bench, "tau", dt=1.0)
    y_bench = dmc.output_response(model, bench, 1.0)
    rows = [(0.0, float(np.sqrt(np.mean((y_bench - reference) ** 2))))]
    for q_I in q_I_values:
        ctrl = dmc.DoeMpc(model, param="tau", q_R=1.0, q_I=q_I, r=0.1, horizon=8, convexify="tangent", dt=1.0)
        res = dmc.run_closed_loop(model, ctrl, reference=reference, n_steps=n)
        rows.append((100.0 * (res.fisher / fisher_bench - 1.0), float(res.tracking_rmse_display[0])))
    return rows, fisher_bench


def test_pareto_study_of_a_user_model_equals_the_public_api_shows_and_reruns_from_cache(tmp_path, capsys):
    models, config = _write(tmp_path)
    out = ["--out", str(tmp_path / "results"), "--jobs", "1", "--quiet"]
    assert main(["validate", str(config), "--models", str(models)]) == 0
    assert "ok, study 'heater_pareto', 5 points" in capsys.readouterr().out
    assert main(["run", str(config), "--models", str(models), *out]) == 0
    assert "5 points computed, 0 from cache, 0 with errors" in capsys.readouterr().out
    folder = tmp_path / "results" / "heater_pareto"
    table = pd.read_csv(folder / "fronts.csv", keep_default_na=False, na_values=[""])
    assert list(table.columns) == ["run_id", *MODEL_FRONT_COLUMNS]
    assert not any(c.endswith("_kpa") for c in table.columns)
    assert table["method"].tolist() == ["benchmark", "ceiling", "tangent", "tangent", "offline"]
    assert table["error"].isna().all() and (table.drop(index=1)["solver_failures"] == 0).all()
    ceiling = table.iloc[1]
    assert ceiling["over_ceiling"] == 1.0 and (table["over_ceiling"].drop(index=1) < 1.0).all()

    rows, fisher_bench = _independent([0.1, 3.0])
    online = table.iloc[[0, 2, 3]]
    assert online["fisher_gain_pct"].tolist() == pytest.approx([g for g, _ in rows], rel=1e-9, abs=1e-9)
    assert online["tracking_rmse"].tolist() == pytest.approx([e for _, e in rows], rel=1e-9)
    assert table["fisher_benchmark"].tolist() == pytest.approx([fisher_bench] * 5, rel=1e-12)
    assert table["fisher_gain_pct"].iloc[3] > table["fisher_gain_pct"].iloc[2]  # more q_I, more information
    offline = table.iloc[4]
    assert offline["start"] in ("benchmark", "triangle_2", *table["run_id"].iloc[2:4])  # the online designs too
    assert 1 <= offline["iterations"] <= 3
    assert offline["max_slack"] == 0.0 and np.isfinite(offline["tracking_rmse"])

    markdown = (folder / "summary.md").read_text()
    assert "in K (y / output_scale" in markdown and "Left out" not in markdown
    assert set(pd.read_csv(folder / "envelopes.csv").columns) == {"param", "disturbance", "method", "tracking_rmse",
                                                                  "fisher_gain_pct"}
    assert (folder / "fronts.png").is_file()

    assert main(["show", str(config), "--models", str(models), "--out", str(tmp_path / "results")]) == 0
    shown = capsys.readouterr().out
    assert shown.split()[0] == "run_id" and "tracking_rmse" in shown and "max_slack" in shown
    assert "tau-tangent-none-qI3-r0.1-N8" in shown

    assert main(["run", str(config), "--models", str(models), *out]) == 0
    assert "0 points computed, 5 from cache" in capsys.readouterr().out
    pd.testing.assert_frame_equal(pd.read_csv(folder / "fronts.csv", keep_default_na=False, na_values=[""]), table)

    models.write_text(models.read_text() + "\n# edited\n")  # the model's code changed: its points are computed again
    assert main(["run", str(config), "--models", str(models), *out]) == 0
    assert "5 points computed, 0 from cache" in capsys.readouterr().out


def test_a_nonlinear_model_leaves_out_the_offline_optimum_with_the_reason(tmp_path, capsys):
    models, config = _write(tmp_path, NONLINEAR)
    assert main(["run", str(config), "--models", str(models), "--out", str(tmp_path), "--jobs", "1",
                 "--quiet"]) == 0
    assert "4 points computed" in capsys.readouterr().out
    folder = tmp_path / "heater_nl_pareto"
    table = pd.read_csv(folder / "fronts.csv", keep_default_na=False, na_values=[""])
    assert table["method"].tolist() == ["benchmark", "tangent"] * 2  # no offline rows
    assert table["disturbance"].tolist() == ["none", "none", "step -10 W at 10 min", "step -10 W at 10 min"]
    assert table["error"].isna().all()
    assert table.loc[0, "fisher_gain_pct"] == 0.0 and table.loc[0, "tracking_rmse"] == 0.0  # it tracks itself
    markdown = (folder / "summary.md").read_text()
    assert "Left out: offline: the offline optimum needs a linear model" in markdown
    assert "Left out: ceiling: the information ceiling needs a linear model" in markdown
    assert "'heater_nl' is nonlinear" in markdown


def test_the_cathode_keeps_its_columns():
    assert FRONT_COLUMNS == ("param", "method", "disturbance", "q_I", "r", "horizon", "max_rmse_kpa",
                             "tracking_rmse_kpa",
                             "fisher_gain_pct", "fisher", "fisher_benchmark", "over_ceiling", "max_slack_kpa",
                             "solver_failures", "start", "iterations", "note", "error")
    assert tuple(c.removesuffix("_kpa") for c in FRONT_COLUMNS) == MODEL_FRONT_COLUMNS


FRONTS = "fronts: {tau: {tangent_q_I: [0.1, 3.0], tangent_r: [0.1], offline_q_I: [1.0], offline_r: [0.1]}}"


@pytest.mark.parametrize(("change", "message", "parse_time"), [
    (("kind: heater_pp,", "kind: nosuch,"), "model.kind = 'nosuch': unknown model kind; known: ", True),
    ((FRONTS, "fronts: {R0: {tangent_q_I: [1.0]}}"),
     "fronts.R0: not a parameter of model 'heater_pp'; its parameters are tau, gain", True),
    ((FRONTS, "fronts: {}"), "fronts = {}: Dictionary should have at least 1 item", True),
    (("tau: 25.0", "tau: 25.0, R0: 1.0"), "model.values.R0: not a parameter of model 'heater_pp'", True),
    (("benchmark: {kind: prbs, bit_s: 8, seed: 1}\n", ""), "benchmark = None: model 'heater_pp' needs a benchmark",
     True),
    (("kind: prbs, bit_s: 8, seed: 1", "kind: polarization_curve"), "the polarization curve is the cathode's", True),
    (("q_R: 1.0", "disturbances: [{t: 10, amplitude: -500}]"),
     "disturbances.0.amplitude = -500.0: must be a finite number in [-100, 100] W (the inputs' range)", False),
])
@pytest.mark.parametrize("command", ["validate", "run"])
def test_hostile_user_model_studies_are_one_line_and_exit_2(tmp_path, capsys, change, message, parse_time, command):
    models, config = _write(tmp_path, STUDY.replace(*change))
    extra = ["--out", str(tmp_path), "--quiet"] if command == "run" else []
    assert main([command, str(config), "--models", str(models), *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err and "Traceback" not in err, err
    if parse_time:
        assert not (tmp_path / "heater_pareto").exists()


@pytest.mark.parametrize(("text", "message"), [
    ("fronts: {}\n", "fronts = {}: Dictionary should have at least 1 item"),
    ("fronts: {R0: {}}\n", "fronts.R0: not a parameter of model 'cathode'; its parameters are c, V"),
    ("model: {kind: nosuch}\nfronts: {V: {}}\n", "model.kind = 'nosuch': unknown model kind"),
    ("n_steps: 100\nfronts: {V: {}}\n", "n_steps: the cathode's Pareto study runs on its polarization curve"),
    ("disturbances: [{amplitude: -400}]\nfronts: {V: {}}\n", "disturbances.0.amplitude = -400.0: must be a finite "
                                                             "number in [-350, 350] A"),
])
@pytest.mark.parametrize("command", ["validate", "run"])
def test_hostile_cathode_studies_are_one_line_and_exit_2(tmp_path, capsys, text, message, command):
    config = tmp_path / "bad.yaml"
    config.write_text("kind: pareto\nstudy: bad\n" + text)
    extra = ["--out", str(tmp_path), "--quiet"] if command == "run" else []
    assert main([command, str(config), *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err and "Traceback" not in err, err
    assert not (tmp_path / "bad").exists()


TARGETS = STUDY.replace("offline: {reversals: [2], max_iter: 3}",
                        "offline: {reversals: [2], max_iter: 3, r_homotopy: [0.01]}").replace(
    FRONTS, "fronts: {tau: {tangent_q_I: {max_rmse: [0.3, 0.9, 1.5]}, tangent_r: [0.1], "
            "offline_q_I: {max_rmse: [0.3, 0.9, 1.5]}, offline_r: [0.0]}}")


def test_points_by_rmse_target_track_within_it_and_the_offline_optimum_is_never_below_the_online_design(
        tmp_path, capsys):
    """Three RMSE targets of the heater, online and offline: each online row is the largest weight found within its
    target (in the 2 % band below it, or a note says why not), and an independent closed loop at that q_I gives
    its numbers; the offline optimum's epsilon form holds each target exactly and, started from the online designs
    among others, is never below the online row of the same target; the ceiling bounds every row."""
    models, config = _write(tmp_path, TARGETS)
    out = ["--out", str(tmp_path / "results"), "--jobs", "1", "--quiet"]
    assert main(["run", str(config), "--models", str(models), *out]) == 0
    table = pd.read_csv(tmp_path / "results" / "heater_pareto" / "fronts.csv", keep_default_na=False,
                        na_values=[""])
    online, offline = table[table.method == "tangent"], table[table.method == "offline"]
    assert online["max_rmse"].tolist() == offline["max_rmse"].tolist() == [0.3, 0.9, 1.5]
    assert online["run_id"].tolist() == [f"tau-tangent-none-rmse{e:g}-r0.1-N8" for e in (0.3, 0.9, 1.5)]
    for rows in (online, offline):  # below the pure tracking optimum: a note and no numbers
        assert rows["note"].iloc[0].startswith("unreachable") and np.isnan(rows["fisher"].iloc[0])
    online, offline = online.iloc[1:], offline.iloc[1:]
    for _, row in online.iterrows():
        assert row["tracking_rmse"] <= row["max_rmse"]
        assert row["tracking_rmse"] >= 0.98 * row["max_rmse"] or row["note"], row
        (gain, rmse), = _independent([row["q_I"]])[0][1:]
        assert gain == pytest.approx(row["fisher_gain_pct"], rel=1e-9) and rmse == pytest.approx(
            row["tracking_rmse"], rel=1e-9)
    assert (offline["tracking_rmse"].to_numpy() <= offline["max_rmse"].to_numpy() * (1 + 1e-9)).all()
    assert (offline["fisher_gain_pct"].to_numpy() >= online["fisher_gain_pct"].to_numpy() - 1e-6).all()
    assert (table["over_ceiling"].dropna() <= 1.0 + 1e-9).all() and table["over_ceiling"].notna().sum() == 6
