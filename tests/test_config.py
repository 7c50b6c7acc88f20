"""Study files: every mistake is one line naming the file, the key path, the value and what is allowed.

Also the references a study can track (benchmark, steps, CSV profile) and how they enter the cache key.
"""

import numpy as np
import pytest

from doe_mpc_cvx.cli import main
from doe_mpc_cvx.studies.config import load_study
from doe_mpc_cvx.studies.experiment import Experiment
from doe_mpc_cvx.studies.runner import run_experiment

PROFILE = "t_s,y_Pa\n0,108805\n2,115000\n4,112000\n"


@pytest.mark.parametrize(
    "text,message",
    [
        ("study: x\ncontroller: {horizon: ten}\n", "horizon = 'ten': must be an integer in [1, 2000] samples"),
        ("study: x\ncontroller: {q_I: -1}\n", "controller.q_I = -1: must be a finite number in [0, 1e+09] per kPa^2"),
        ("study: x\ncontroler: {q_I: 1}\n", "controler: unknown key; allowed: benchmark, controller, description,"),
        ("study: x\nmodel: {V: -0.01}\n", "model.V = -0.01: must be a finite number in [1e-06, 100] m^3"),
        ("study: x\nlimits: {u_min: 300, u_max: 200}\n", "u_min = 300.0 must be below u_max = 200.0"),
        ("study: x\nsweep: {controller.q_I: []}\n", "sweep.controller.q_I = []: give a non-empty list of values"),
        ("study: x\nsweep: {controller.nope: [1]}\n", "sweep.controller.nope: unknown key; allowed: backend,"),
        ("study: x\nruns:\n  - controller: {param: T}\n", "runs[0].controller.param = 'T': Input should be 'c' or"),
        ("study: x\ncontroller: {q_I: [1\n", "YAML syntax error at line 3"),
        ("controller: {}\n", "missing key 'study'"),
        ("study: x\ncontroller: {r: {r_min_factor: 0.5}}\n", "controller.r = {'r_min_factor': 0.5}: r must be auto"),
        ("study: x\nreference: {path: absent.csv}\n", "reference.path = 'absent.csv': no such CSV file"),
        ("study: x\nreference: {path: wrong.csv}\n", "wrong.csv does not have exactly the columns t_s,y_Pa"),
        ("study: x\nreference: {steps: [[5, 110000], [2, 120000]]}\n", "must be >= 0 and strictly increasing"),
        ("study: x\nkind: sweepy\n", "kind = 'sweepy': unknown study kind; use one of doe"),
        ("study: x\noutputs: {figures: [pie]}\n", "outputs.figures.0 = 'pie': Input should be 'runs', 'paper'"),
        ("study: my study\n", "study = 'my study': String should match pattern"),
    ],
)
def test_config_mistakes_give_one_line_errors_and_exit_2(tmp_path, capsys, text, message):
    (tmp_path / "wrong.csv").write_text("time,p\n0,1\n")
    config = tmp_path / "bad.yaml"
    config.write_text(text)
    for command in ("run", "validate"):
        args = [command, str(config)] + (["--out", str(tmp_path / "out"), "--quiet"] if command == "run" else [])
        assert main(args) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"error: {config}: ") and "Traceback" not in err
        assert message in err
    assert not (tmp_path / "out").exists()


def test_missing_file_gives_one_line(tmp_path, capsys):
    assert main(["validate", str(tmp_path / "none.yaml")]) == 2
    expected = f"error: {tmp_path / 'none.yaml'}: no such file; give the path of a study YAML file\n"
    assert capsys.readouterr().err == expected


def test_r_below_r_min_is_refused_by_validate_and_is_a_row_error_at_run_time(tmp_path, capsys):
    config = tmp_path / "r.yaml"
    config.write_text("study: r\nn_steps: 20\ncontroller: {horizon: 10, q_I: 1.0e+4, r: 1.0, convexify: fold}\n")
    assert main(["validate", str(config)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "r must exceed r_min = " in err and str(config) in err
    row = run_experiment(load_study(config).runs[0]).row
    assert "r must exceed r_min" in row["error"] and row["r"] == "1"


def test_validate_accepts_the_committed_studies(capsys):
    assert main(["validate", "experiments/paper.yaml", "experiments/sweep_c.yaml", "experiments/sweep_V.yaml"]) == 0
    assert capsys.readouterr().out.count(": ok, study") == 3


def test_steps_reference_holds_each_pressure_from_its_time_on(tmp_path):
    config = tmp_path / "s.yaml"
    config.write_text("study: s\nn_steps: 40\ncontroller: {horizon: 5}\n"
                      "reference: {steps: [[1.0, 115000], [2.0, 112000]]}\n")
    exp = Experiment.from_config(load_study(config).runs[0])
    y0 = exp.model.operating_point().y0[0]
    t = (np.arange(exp.reference.size) + 1) * 0.1
    expected = np.where(t < 1.0 - 1e-9, y0, np.where(t < 2.0 - 1e-9, 115000.0, 112000.0))
    np.testing.assert_allclose(exp.reference, expected)
    assert exp.reference.size == 40 + 5


def test_csv_reference_is_resolved_beside_the_study_file_and_hashed_by_content(tmp_path, monkeypatch):
    folder = tmp_path / "studies"
    folder.mkdir()
    (folder / "profile.csv").write_text(PROFILE)
    config = folder / "p.yaml"
    config.write_text("study: p\nn_steps: 30\ncontroller: {horizon: 5}\nreference: {path: profile.csv}\n")
    monkeypatch.chdir(tmp_path)  # the path is relative to the YAML file, not to the working directory
    run = load_study(config).runs[0]
    exp = Experiment.from_config(run)
    np.testing.assert_allclose(exp.reference[[9, 19, 34]], [111902.5, 115000.0, 112750.0])  # t = (k+1) dt
    np.testing.assert_allclose(exp.reference[4], 108805.0 + (115000.0 - 108805.0) * 0.25)
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    (moved / "profile.csv").write_text(PROFILE)
    (moved / "p.yaml").write_text(config.read_text())
    assert load_study(moved / "p.yaml").runs[0].digest() == run.digest()
    (moved / "profile.csv").write_text(PROFILE.replace("112000", "113000"))
    assert load_study(moved / "p.yaml").runs[0].digest() != run.digest()
    outcome = run_experiment(run)
    assert outcome.row["error"] == "" and outcome.row["n_steps"] == 30


def test_an_option_added_later_names_only_the_points_that_give_it():
    """``pulse_starts`` came after the committed run ids: at its default it leaves a point's id as it was (the
    committed studies' ids are held by test_the_committed_cathode_studies_keep_their_run_ids), given it is a
    different point with its own id."""
    from doe_mpc_cvx.studies.config import RunConfig

    tangent = RunConfig(controller={"convexify": "tangent", "q_I": 50.0})
    explicit = RunConfig(controller={"convexify": "tangent", "q_I": 50.0, "pulse_starts": []})
    pulsed = RunConfig(controller={"convexify": "tangent", "q_I": 50.0, "pulse_starts": [2.0]})
    assert tangent.run_id() == explicit.run_id() != pulsed.run_id()
