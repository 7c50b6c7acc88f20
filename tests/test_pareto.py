"""The Pareto study: its configuration, its points, the benchmark row and the envelopes; a user's mistake is one
line from the command line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import doe_mpc_cvx as dmc
from doe_mpc_cvx.cli import main
from doe_mpc_cvx.errors import CacheEntryWarning, ConfigError
from doe_mpc_cvx.studies.cache import EntryCache
from doe_mpc_cvx.studies.pareto import (
    ParetoPoint,
    envelopes,
    run_point,
    study_points,
)
from doe_mpc_cvx.studies.pareto_config import parse_pareto_study

RAW = {
    "kind": "pareto", "study": "p", "disturbances": ["none", {"t": 70.0, "amplitude": -50.0}],
    "fronts": {"V": {"fold_q_I": [1e3, 1e4], "tangent_q_I": [300.0], "tangent_r": [1.0, 10.0],
                     "multistart_q_I": [300.0], "multistart_r": [1.0], "offline_q_I": [100.0]}},
}


def test_points_cover_every_method_and_disturbance():
    config = parse_pareto_study(RAW, Path("p.yaml"))
    points = study_points(config)
    per_disturbance = 1 + 1 + 2 + 2 + 1 + 1  # benchmark, ceiling, fold, tangent, multistart, offline
    assert len(points) == 2 * per_disturbance
    grid = {**RAW["fronts"]["V"], "tangent_horizon": [50, 100], "multistart_horizon": [80]}
    tangent = [p for p in study_points(parse_pareto_study({**RAW, "fronts": {"V": grid}}, Path("p.yaml")))
               if p.method.startswith("tangent")]
    assert sorted(p.horizon for p in tangent) == [50] * 4 + [80] * 2 + [100] * 4  # q_I x r x horizon
    assert len({p.label() for p in tangent}) == len(tangent)
    assert {p.disturbance for p in points} == {None, (70.0, -50.0)}
    assert len({p.key() for p in points}) == len(points)  # every point has its own cache file


def test_benchmark_row_has_zero_gain_and_its_own_tracking_error():
    point = ParetoPoint("benchmark", "V", (70.0, -50.0), 0.0, float("nan"), 1.0, 50, 5, (), (4,), (), 1e-6, 10)
    (row,), _ = run_point(point)
    model = dmc.CathodeModel()
    bench = dmc.applied_current(dmc.polarization_curve(model), dmc.InputStep(), model.default_limits(), 0.1)
    y = dmc.output_response(model, bench, 0.1)
    ref = dmc.benchmark_reference(model, 0.1)
    assert row["fisher_gain_pct"] == 0.0 and row["disturbance"] == "step -50 A at 70 s"
    assert row["tracking_rmse_kpa"] == pytest.approx(np.sqrt(np.mean((y - ref) ** 2)) / 1e3, rel=1e-12)
    assert row["tracking_rmse_kpa"] > 1.0  # the step moves the benchmark's pressure off its own reference


def test_envelopes_per_method():
    table = pd.DataFrame({"param": "V", "disturbance": "none", "method": ["fold"] * 3 + ["offline"] * 2,
                          "tracking_rmse_kpa": [1.0, 2.0, 3.0, 1.0, 2.0], "fisher_gain_pct": [50, 40, 90, 100, 150],
                          "error": ""})
    env = envelopes(table)
    assert env[env.method == "fold"].fisher_gain_pct.tolist() == [50, 90]
    assert env[env.method == "offline"].tracking_rmse_kpa.tolist() == [1.0, 2.0]


@pytest.mark.parametrize(("text", "expected"), [
    ("kind: pareto\nstudy: p\nfronts: {V: {fold_q_I: [-1.0]}}\n", "fronts.V.fold_q_I.0 = -1.0"),
    ("kind: pareto\nstudy: p\nfronts: {x: {}}\n", "fronts.x"),
    ("kind: pareto\nstudy: p\nfronts: {V: {}}\noffline: {max_iter: 0}\n", "offline.max_iter = 0"),
    ("kind: pareto\nstudy: p\nreversal_starts: 0\nfronts: {V: {multistart_q_I: [10.0], multistart_r: [0.3]}}\n",
     "fronts.V.multistart_q_I: the multi-start front needs extra starts: give reversal_starts >= 1 or pulse_starts"),
    ("kind: pareto\nstudy: p\npulse_starts: [0.0]\nfronts: {V: {}}\n", "pulse_starts.0 = 0.0"),
])
def test_a_mistake_is_one_line(tmp_path, capsys, text, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and expected in err and "Traceback" not in err
    with pytest.raises(ConfigError):
        parse_pareto_study(__import__("yaml").safe_load(text), path)


@pytest.mark.parametrize("damage", [b"\xff\xfe binary", b"[]", b'{"param": "V"}'])
def test_a_damaged_cache_row_is_discarded_with_one_warning_and_recomputed(tmp_path, capsys, damage):
    from doe_mpc_cvx.studies.pareto import run_pareto_study
    from doe_mpc_cvx.studies.runner import RunOptions

    config = parse_pareto_study({"kind": "pareto", "study": "p", "fronts": {"V": {}}}, Path("p.yaml"))
    options = RunOptions(out_root=tmp_path, jobs=1, progress=False)
    run_pareto_study(config, options)
    first = pd.read_csv(tmp_path / "p" / "fronts.csv")
    point = study_points(config)[0]
    EntryCache(tmp_path / "p" / "cache").paths(point.key())[0].write_bytes(damage)
    with pytest.warns(CacheEntryWarning, match="discarded, computing it again"):
        report = run_pareto_study(config, options)
    assert report.computed == 1 and report.cached == 1  # the benchmark again; the ceiling from the cache
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "p" / "fronts.csv"), first)


@pytest.mark.parametrize(("grid", "expected"), [
    ("{tangent_q_I: {max_rmse: [1.0, -2.0]}, tangent_r: [0.3]}", "fronts.V.tangent_q_I.max_rmse.1 = -2.0"),
    ("{tangent_q_I: {max_rmse: []}}", "fronts.V.tangent_q_I.max_rmse"),
    ("{tangent_q_I: {rmse: [1.0]}}", "fronts.V.tangent_q_I.max_rmse: Field required"),
    ("{offline_q_I: {max_rmse: [1.0], tolerance: 0.9}}", "fronts.V.offline_q_I.tolerance = 0.9"),
])
def test_a_mistaken_rmse_target_is_one_line_naming_the_key(tmp_path, capsys, grid, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(f"kind: pareto\nstudy: p\nfronts: {{V: {grid}}}\n")
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and expected in err and "Traceback" not in err
