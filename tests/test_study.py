"""The paper study as a user runs it: YAML in, summary.csv, summary.md, time series and figures out."""

import io
import subprocess
import sys

import pandas as pd
from PIL import Image

from doe_mpc_cvx.cli import main
from doe_mpc_cvx.studies.config import load_study
from doe_mpc_cvx.studies.experiment import TIMING_COLUMNS

DESIGN_COLUMNS = [
    "run_id", "param", "q_R", "q_I", "r", "r_min", "disturbance", "fisher", "fisher_benchmark", "fisher_gain_pct",
    "tracking_rmse_kpa", "max_slack_kpa", "n_steps", "solver_failures",
]

SMALL = """
study: small
n_steps: 60
controller: {horizon: 15, q_R: 1.0, convexify: fold}
runs:
  - controller: {param: c, q_I: 0.06}
  - controller: {param: V, q_I: 1.0e+4}
  - controller: {param: V, q_I: 1.0e+4, r: 1.0}
sweep:
  disturbance: [null, {t: 5.0, amplitude: -50.0}]
"""


def test_paper_config_expands_to_both_parameters_and_both_scenarios():
    study = load_study("experiments/paper.yaml")
    keys = sorted((c.controller.param, c.disturbance is None) for c in study.runs)
    assert keys == [("V", False), ("V", True), ("c", False), ("c", True)]
    assert len({c.run_id() for c in study.runs}) == 4


def test_cli_writes_every_output_and_a_refused_point_becomes_a_row(tmp_path, capsys):
    config = tmp_path / "small.yaml"
    config.write_text(SMALL)
    assert main(["run", str(config), "--out", str(tmp_path / "results"), "--quiet", "--jobs", "1"]) == 1  # refused
    err = capsys.readouterr().err.splitlines()  # the reason once, with its count, not once per point
    assert len(err) == 1 and err[0].startswith("error: small: 2 points: input-increment penalty r = 1 ")
    folder = tmp_path / "results" / "small"
    table = pd.read_csv(folder / "summary.csv", keep_default_na=False)
    assert list(table.columns[: len(DESIGN_COLUMNS)]) == DESIGN_COLUMNS
    assert len(table) == 6
    refused = table[pd.to_numeric(table["r"]) == 1.0]
    assert len(refused) == 2 and refused["error"].str.contains("r_min").all()
    done = table[table["error"] == ""]
    assert len(done) == 4 and (done["n_steps"].astype(int) == 60).all()
    assert set(done["disturbance"]) == {"none", "step -50 A at 5 s"}
    for run_id in done["run_id"]:
        assert (folder / "timeseries" / f"{run_id}.csv").stat().st_size > 0
        assert (folder / "figures" / f"{run_id}.png").stat().st_size > 0
    assert (folder / "fig2_none.png").exists() and (folder / "fig3_benchmark.png").exists()
    assert "fisher_gain_pct" in (folder / "summary.md").read_text()
    assert not list(folder.rglob(".*"))  # no temporary files left


def test_same_config_gives_the_same_numbers(tmp_path):
    config = tmp_path / "small.yaml"
    config.write_text(SMALL + "outputs: {figures: [], timeseries: false}\n")
    for out in ("a", "b"):
        assert main(["run", str(config), "--out", str(tmp_path / out), "--quiet", "--jobs", "1"]) == 1  # 2 refused
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "a/small/summary.csv"),
                                  pd.read_csv(tmp_path / "b/small/summary.csv"))


TINY = """
study: tiny
n_steps: 60
controller: {param: V, horizon: 5}
disturbance: {t: 2.0, amplitude: -50.0}
outputs: {timeseries: false}
sweep:
  controller.q_I: [0.0, 1.0e+4]
  controller.r: [auto]
"""


def test_timing_is_in_timing_csv_and_a_forced_rerun_gives_the_same_bytes(tmp_path):
    """summary.csv, summary.md and the figures are the same bytes run after run (they are committed); the solve
    times, which are not, are only in timing.csv."""
    config = tmp_path / "tiny.yaml"
    config.write_text(TINY)
    written = {}
    for out in ("a", "b"):
        assert main(["run", str(config), "--out", str(tmp_path / out), "--quiet", "--jobs", "1", "--force"]) == 0
        folder = tmp_path / out / "tiny"
        written[out] = {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*")
                        if p.is_file() and (p.suffix == ".png" or p.name in ("summary.csv", "summary.md"))}
    folder = tmp_path / "a" / "tiny"
    summary, timing = pd.read_csv(folder / "summary.csv"), pd.read_csv(folder / "timing.csv")
    assert not set(TIMING_COLUMNS) & set(summary) and "solve_ms" not in (folder / "summary.md").read_text()
    assert list(timing) == ["run_id", *TIMING_COLUMNS] and list(timing["run_id"]) == list(summary["run_id"])
    assert (timing[list(TIMING_COLUMNS)] > 0).all().all()
    pngs = [data for p, data in written["a"].items() if p.suffix == ".png"]
    assert len(pngs) >= 5 and all(set(Image.open(io.BytesIO(data)).info) == {"dpi"} for data in pngs)  # no version
    assert written["a"] == written["b"]


def test_missing_file_and_module_entry_point(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "doe_mpc_cvx", "run", str(tmp_path / "none.yaml")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "no such file" in proc.stderr and "Traceback" not in proc.stderr
