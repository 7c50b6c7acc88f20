"""`kind: multi` studies from the command line: tables of log det, trace and smallest eigenvalue, one-line errors."""

import pandas as pd
import pytest

from doe_mpc_cvx.cli import main
from doe_mpc_cvx.studies import multi
from doe_mpc_cvx.studies.executors import run_points

SMALL = """
kind: multi
study: tiny
model: {kind: cathode}
params: [c, V]
n_steps: 60
controller: {q_R: 1.0, horizon: 10, prior: benchmark, convexify: fold}
runs:
  - {name: single_V, criterion: trace, params: [V], q_I: 1.0e+4}
  - {name: D, criterion: D, q_I: 1.0e+6, r: spectral}
"""


def test_multi_study_writes_the_fim_table_against_the_benchmark(tmp_path, monkeypatch):
    queued = []

    def recording(run_point, tasks, *args):  # the designs in the order they are queued
        queued.extend(index for _, index in tasks)
        return run_points(run_point, tasks, *args)

    monkeypatch.setattr(multi, "run_points", recording)
    config = tmp_path / "tiny.yaml"
    config.write_text(SMALL)
    assert main(["run", str(config), "--out", str(tmp_path), "--quiet", "--jobs", "1"]) == 0
    assert queued == [1, 0]  # the D design, several times dearer, queued before the trace design
    folder = tmp_path / "tiny"
    table = pd.read_csv(folder / "summary.csv", keep_default_na=False)
    assert list(table["run"]) == ["benchmark", "single_V", "D"]  # the file's order
    assert {"logdet", "trace", "lambda_min", "logdet_gain_vs_benchmark", "tracking_rmse"} <= set(table.columns)
    assert (table["n_steps"].astype(int) == 60).all() and (table["error"] == "").all()
    assert table.loc[0, "logdet_gain_vs_benchmark"] == 0.0
    assert (folder / "timeseries.png").stat().st_size > 0 and (folder / "logdet.png").stat().st_size > 0
    assert "lambda_min" in (folder / "summary.md").read_text()


@pytest.mark.parametrize(
    "change,message",
    [
        (("params: [c, V]", "params: [c, T]"), "params: 'T' is not a parameter of model 'cathode'"),
        (("n_steps: 60", "n_step: 60"), "n_step"),
        (("criterion: D", "criterion: G"), "runs.1.criterion"),
    ],
)
def test_multi_study_mistakes_give_one_line_errors(tmp_path, capsys, change, message):
    config = tmp_path / "bad.yaml"
    config.write_text(SMALL.replace(*change))
    assert main(["run", str(config), "--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err
