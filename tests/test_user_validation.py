"""Validation studies of a user's own model (``kind: validation`` with ``model: {kind: <registered>, values}``).

A first-order heater (and a two-output linear pair of tanks) are registered in a temporary ``--models`` file, as a
user would; the study identifies the model's parameters from a DOE design, a PRBS and the benchmark (random steps)
by a Monte Carlo of noisy repetitions, with fixed seeds.
"""

import numpy as np
import pandas as pd
import pytest

from doe_mpc_cvx.cli import main
from doe_mpc_cvx.models import registry

pytestmark = pytest.mark.usefixtures("isolated_registry")  # conftest: each test its own models file

MODELS = '''
import numpy as np

import doe_mpc_cvx as dmc


@dmc.register_model("heater_uv")
def heater(tau=30.0, gain=0.5, ambient=20.0, u0=40.0):
    if tau <= 0:
        raise ValueError(f"tau = {tau} must be positive")

    def matrices(th):  # a closure: the model does not pickle, its study's workers rebuild it
        return np.array([[-1.0 / th[0]]]), np.array([[th[1] / th[0]]]), np.array([[1.0]])

    def operating_point(th):
        return np.array([th[1] * u0]), np.array([ambient + th[1] * u0])

    limits = dmc.Limits(u_min=0.0, u_max=100.0, du_dt_max=5.0, y_min=20.0, y_max=80.0)
    info = dmc.ModelInfo(input_names=("P",), output_names=("T",), input_units=("W",), output_units=("degC",),
                         limits=limits, sample_time_s=1.0)
    return dmc.GreyBoxModel.linear(matrices, {"tau": tau, "gain": gain}, 1, operating_point, u0=u0, info=info)


@dmc.register_model("tanks_uv")
def tanks(t1=20.0, t2=40.0):
    def matrices(th):  # two tanks in series, both levels measured (cm), inflow u (cm/s)
        return np.array([[-1 / th[0], 0.0], [1 / th[1], -1 / th[1]]]), np.array([[1.0], [0.0]]), np.eye(2)

    info = dmc.ModelInfo(input_names=("q",), output_names=("h1", "h2"), input_units=("cm/s",),
                         output_units=("cm", "cm"), limits=dmc.Limits(u_min=0.0, u_max=1.0, du_dt_max=0.1),
                         sample_time_s=1.0)
    return dmc.GreyBoxModel.linear(matrices, {"t1": t1, "t2": t2}, 1, u0=0.5, info=info)
'''

STUDY = """
kind: validation
study: heater_val
model: {kind: heater_uv, values: {tau: 25.0}}
params: [tau, gain]
n_steps: 150
benchmark: {kind: random_steps, seed: 0, min_dwell_s: 10, max_dwell_s: 30}
controller: {horizon: 10}
sigma: 0.2
monte_carlo: {n_realisations: 30, seed: 3, chunk_size: 10}
designs:
  - {signal: benchmark}
  - {signal: doe, name: doe_tau, param: tau, q_I: 1.0}
  - {signal: prbs, low: 10.0, high: 90.0, bit_s: 20.0}
mismatch:
  cases: [{design: doe_tau, plant: {tau: 30.0}}]
  update_every_s: 50.0
ceiling: {n_random_starts: 1}
"""

TANKS = """
kind: validation
study: tanks_val
model: {kind: tanks_uv}
n_steps: 120
sigma: [0.01, 0.02]
monte_carlo: {n_realisations: 10, seed: 1, chunk_size: 5}
designs:
  - {signal: benchmark, name: steps}
  - {signal: doe, name: doe_t2, param: t2, q_I: 1.0e+3}
  - {signal: aprbs, min_hold_s: 5, max_hold_s: 20}
"""


def _write(tmp_path, study=STUDY):
    models = tmp_path / "my_models.py"
    models.write_text(MODELS)
    config = tmp_path / "study.yaml"
    config.write_text(study)
    return models, config


def test_validation_of_a_user_model_identifies_it_shows_and_reruns_from_cache(tmp_path, capsys):
    models, config = _write(tmp_path)
    assert main(["validate", str(config), "--models", str(models)]) == 0  # builds the signals and controllers
    assert "ok, study 'heater_val', 3 points" in capsys.readouterr().out
    run = ["run", str(config), "--models", str(models), "--out", str(tmp_path / "out"), "--jobs", "1", "--quiet"]
    assert main(run) == 0
    assert "7 points computed, 0 from cache" in capsys.readouterr().out
    folder = tmp_path / "out" / "heater_val"
    table = pd.read_csv(folder / "summary.csv", keep_default_na=False)
    assert list(table["design"]) == ["benchmark", "doe_tau", "prbs", "benchmark", "doe_tau guess", "doe_tau oracle",
                                     "doe_tau adaptive"]
    assert set(table["plant"]) == {"nominal", "tau=30"}
    assert not any(c.endswith(("_kpa", "_a", "_c", "_V")) or "polarization" in c for c in table.columns)
    assert {"tracking_rmse_T", "u_min_P", "y_max_T", "limit_violation", "std_error_tau_rel_pct",
            "std_tau_vs_benchmark", "achieved_over_ceiling_gain"} <= set(table.columns)
    assert (table["fits_failed"] == 0).all() and (table["limit_violation"] <= 1e-9).all()
    final = table["adaptive_final_estimate"].iloc[-1]
    assert final.startswith("tau=") and final.endswith(" s")
    for p in ("tau", "gain"):
        spread, crb, error = (table[f"{kind}_{p}_rel_pct"] for kind in ("std", "crb", "std_error"))
        np.testing.assert_allclose(spread / crb, 1.0, atol=0.3)  # 30 realisations: a sampling error of about 13 %
        np.testing.assert_allclose(error / spread, 1.0, atol=0.3)  # the reported error bars are the spread's
        assert (table[f"achieved_over_ceiling_{p}"] <= 1 + 1e-9).all()
        assert (table.loc[table["design"] == "benchmark", f"fisher_gain_{p}_pct"] == 0).all()
    assert table.loc[1, "fisher_gain_tau_pct"] > 50  # the DOE design for tau carries more information on tau
    markdown = (folder / "summary.md").read_text()
    assert "sigma = 0.2 degC" in markdown and "150 samples of 1 s" in markdown and "| nominal | tau |" in markdown
    for name in ("identification.png", "estimates.png", "excitations.png", "ceiling.png", "experiments.csv"):
        assert (folder / name).stat().st_size > 0, name
    assert list(pd.read_csv(folder / "experiments.csv").columns[:2]) == ["t_s", "benchmark [nominal]"]

    assert main(["show", str(config), "--models", str(models), "--out", str(tmp_path / "out")]) == 0
    shown = capsys.readouterr().out
    assert shown.split()[0] == "design" and "std_over_crb_tau" in shown and "doe_tau adaptive" in shown
    assert main(["show", str(folder)]) == 0  # by its folder: the table says its kind
    assert "std_error_gain_rel_pct" in capsys.readouterr().out

    assert main(run) == 0
    assert "0 points computed, 7 from cache" in capsys.readouterr().out
    pd.testing.assert_frame_equal(pd.read_csv(folder / "summary.csv", keep_default_na=False), table)


def test_a_model_of_two_outputs_runs_on_workers_without_a_ceiling(tmp_path, capsys):
    """Two outputs: no ceiling (its columns left out, summary.md says why); ``--jobs 2``: the closure-based model
    does not pickle, so every task reaches the workers with its plants by their place in the study."""
    models, config = _write(tmp_path, TANKS)
    run = ["run", str(config), "--models", str(models), "--out", str(tmp_path / "out"), "--jobs", "2", "--quiet"]
    assert main(run) == 0
    capsys.readouterr()
    folder = tmp_path / "out" / "tanks_val"
    table = pd.read_csv(folder / "summary.csv")
    assert list(table["design"]) == ["steps", "doe_t2", "aprbs"]
    assert {"tracking_rmse_h1", "tracking_rmse_h2", "y_min_h2", "std_t1_vs_benchmark"} <= set(table.columns)
    assert not any("ceiling" in c for c in table.columns) and (table["fits_failed"] == 0).all()
    markdown = (folder / "summary.md").read_text()
    assert "No information ceiling: the information ceiling handles one input and one output; this model has 1 " \
           "input and 2 outputs." in markdown and "sigma = h1 0.01 cm, h2 0.02 cm" in markdown
    assert not (folder / "ceiling.png").exists() and (folder / "excitations.png").stat().st_size > 0


@pytest.mark.parametrize(
    "change,message",
    [
        (("kind: heater_uv,", "kind: nosuch,"), "model.kind = 'nosuch': unknown model kind; known: "),
        (("params: [tau, gain]", "params: [tau, R]"), "params: 'R' is not a parameter of model 'heater_uv'; its "
                                                      "parameters are tau, gain"),
        (("params: [tau, gain]", "params: [gain]"), "designs[1].param: 'tau' is not among the parameters identified "
                                                    "(params: gain)"),
        (("{tau: 25.0}", "{tau: -1.0}"), "model.values.tau = -1.0: model 'heater_uv' refuses it"),
        (("plant: {tau: 30.0}", "plant: {R: 3.0}"), "mismatch.cases[0].plant.R: not a parameter of model"),
        (("sigma: 0.2", "sigma: [0.2, 0.1]"), "sigma = (0.2, 0.1): give one standard deviation for every output or "
                                              "one per output (model 'heater_uv' has 1)"),
        (("{signal: benchmark}", "{signal: polarization}"), "designs.0"),
        (("kind: random_steps,", "kind: polarization_curve,"), "the polarization curve is the cathode's benchmark"),
        (("low: 10.0, high: 90.0", "low: 10.0, high: 120.0"), "designs[2] (prbs): the levels low 10, high 120 must "
                                                              "satisfy 0 <= low < high <= 100 (the input limits)"),
    ],
)
def test_mistakes_in_a_user_validation_study_are_one_line_and_exit_2(tmp_path, capsys, change, message):
    models, config = _write(tmp_path, STUDY.replace(*change))
    assert change[0] in STUDY
    assert main(["validate", str(config), "--models", str(models)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err and "Traceback" not in err


def test_the_cathode_in_the_kind_form_is_the_cathode_study(tmp_path):
    from doe_mpc_cvx.studies.registry import load
    from doe_mpc_cvx.studies.validation_config import ModelValidationConfig, ValidationConfig

    config = tmp_path / "s.yaml"
    config.write_text("kind: validation\nstudy: s\nmodel: {kind: cathode, values: {V: 0.012}}\n"
                      "designs: [{signal: polarization}]\n")
    study = load(config)[1]
    assert isinstance(study, ValidationConfig) and study.model.V == 0.012 and study.sigma == 100.0
    models, config = _write(tmp_path)
    registry.load_models(str(models))
    assert isinstance(load(config)[1], ModelValidationConfig)
