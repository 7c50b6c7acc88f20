"""Sweeps: a 3 x 3 grid in parallel, the point cache (interrupted runs, regeneration without solving), Dask."""

import os
import shutil
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest
from hostile import finished_points

import doe_mpc_cvx.studies.runner as runner
from doe_mpc_cvx.cli import main
from doe_mpc_cvx.control.controller import DoeMpc

# its module fixtures are built once: the whole file runs on one xdist worker (make test: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("sweep")

GRID = """
study: grid
n_steps: 100
controller: {param: V, horizon: 15, convexify: fold}
outputs: {figures: [pareto, heatmap, best]}
sweep:
  controller.q_I: [0.0, 1.0e+4, 3.0e+4]
  controller.r: [auto, {r_min_factor: 2}, 1.0]
"""

def read(folder):
    table = pd.read_csv(folder / "summary.csv")
    return table.assign(error=table["error"].fillna(""))


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """The grid, run once uninterrupted on two local processes."""
    root = tmp_path_factory.mktemp("grid")
    config = root / "grid.yaml"
    config.write_text(GRID)
    assert main(["run", str(config), "--out", str(root / "results"), "--jobs", "2", "--quiet"]) == 1  # 2 refused
    return config, root / "results" / "grid"


def test_a_3x3_grid_gives_9_rows_with_sweep_columns_and_refused_points(grid):
    _, folder = grid
    table = read(folder)
    assert len(table) == 9 and table["run_id"].is_unique
    assert list(table.columns[-4:]) == ["controller.q_I", "controller.r", "error", "warning"]
    assert sorted(set(table["controller.r"])) == ["1", "auto", "r_min_factor=2"]
    refused = table[table["error"] != ""]
    assert set(zip(refused["q_I"], refused["controller.r"], strict=True)) == {(1e4, "1"), (3e4, "1")}
    assert refused["error"].str.contains("r must exceed r_min").all()
    done = table[table["error"] == ""]
    assert (done["hessian_min_eig"] > 0).all() and (done["n_steps"] == 100).all()
    factor = done[(done["controller.r"] == "r_min_factor=2") & (done["q_I"] > 0)]
    assert ((factor["r"] / factor["r_min"]).between(2.0, 2.01)).all()
    for name in ("pareto_V_none.png", "heatmap_V_none.png", "best_V_none.png"):
        assert (folder / name).stat().st_size > 0
    assert len(list((folder / "cache").glob("*.json"))) == 9
    assert not list(folder.rglob(".*"))  # no temporary files left


def test_table_and_figures_are_regenerated_from_the_cache_without_solving(grid, tmp_path, monkeypatch, capsys):
    config, folder = grid
    copy = tmp_path / "grid"
    shutil.copytree(folder / "cache", copy / "cache")

    def refuse(*args, **kwargs):
        raise AssertionError("solved again although every point is cached")

    monkeypatch.setattr(DoeMpc, "solve", refuse)
    monkeypatch.setattr(runner, "run_closed_loop", refuse)
    assert main(["run", str(config), "--out", str(tmp_path), "--jobs", "1", "--quiet"]) == 1
    out, err = capsys.readouterr()
    assert "0 points computed, 9 from cache, 2 with errors" in out
    assert err.count("\n") == 2 and err.count("error: grid: 1 point: input-increment penalty r = 1 ") == 2
    assert (copy / "summary.csv").read_bytes() == (folder / "summary.csv").read_bytes()
    assert (copy / "summary.md").read_text() == (folder / "summary.md").read_text()
    for name in ("pareto_V_none.png", "heatmap_V_none.png", "best_V_none.png"):
        assert (copy / name).stat().st_size > 0
    assert main(["show", "grid", "--out", str(tmp_path)]) == 0
    shown = capsys.readouterr().out
    assert shown.count("\n") == 10 and "controller.r" in shown and "r must exceed r_min" in shown


def test_a_sweep_killed_mid_run_resumes_with_only_the_missing_points(grid, tmp_path, monkeypatch, capsys):
    config, folder = grid
    cache = tmp_path / "grid" / "cache"
    proc = subprocess.Popen([sys.executable, "-m", "doe_mpc_cvx", "run", str(config), "--out", str(tmp_path),
                             "--jobs", "1", "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 600  # generous: the machine may be shared
        while len(finished_points(cache)) < 3 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    finished = len(finished_points(cache))
    assert 3 <= finished < 9 and not (tmp_path / "grid" / "summary.csv").exists()

    calls = []
    original = runner.run_experiment
    monkeypatch.setattr(runner, "run_experiment", lambda cfg: calls.append(cfg.run_id()) or original(cfg))
    assert main(["run", str(config), "--out", str(tmp_path), "--jobs", "1", "--quiet"]) == 1
    assert f"{9 - finished} points computed, {finished} from cache" in capsys.readouterr().out
    assert len(calls) == 9 - finished
    resumed, uninterrupted = read(tmp_path / "grid"), read(folder)
    pd.testing.assert_frame_equal(resumed, uninterrupted)


def test_dask_cluster_gives_the_same_rows_as_local_cores(grid, tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    config, folder = grid
    small = tmp_path / "small.yaml"
    small.write_text(config.read_text().replace("study: grid", "study: small")
                     .replace("[auto, {r_min_factor: 2}, 1.0]", "[auto, 1.0]").replace(", 3.0e+4]", "]"))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        assert main(["run", str(small), "--out", str(tmp_path), "--quiet", "--executor", "dask",
                     "--scheduler", cluster.scheduler_address]) == 1  # q_I 1e4 with r = 1 is refused
    assert "4 points computed" in capsys.readouterr().out
    table = read(tmp_path / "small").set_index("run_id")
    local = read(folder).set_index("run_id").loc[table.index]
    pd.testing.assert_frame_equal(table, local)


def test_dask_executor_errors_are_one_line(grid, tmp_path, monkeypatch, capsys):
    config, _ = grid
    args = ["run", str(config), "--out", str(tmp_path), "--quiet", "--executor", "dask", "--force"]
    assert main(args) == 2
    assert capsys.readouterr().err == "error: --executor dask needs --scheduler ADDRESS, e.g. tcp://127.0.0.1:8786\n"
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if the optional extra were not installed
    assert main([*args, "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert capsys.readouterr().err == ("error: --executor dask needs the optional extra: "
                                       "pip install 'doe_mpc_cvx[dask]'\n")
