"""One study framework for every kind (issue 14): show, progress bars, Dask, honest cache counts, swept keys in
run ids, one cache-key scheme stable across processes, one controller-from-config, one schema base."""

import contextlib
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from doe_mpc_cvx.cli import main
from doe_mpc_cvx.control.settings import DEFAULTS
from doe_mpc_cvx.keys import digest, model_fingerprint
from doe_mpc_cvx.models import CathodeModel
from doe_mpc_cvx.studies import (
    config,
    multi_config,
    pareto,
    pareto_config,
    schema,
    validation,
    validation_config,
)
from doe_mpc_cvx.studies.config import study_from_dict
from doe_mpc_cvx.studies.mpc import controller_kwargs
from doe_mpc_cvx.studies.registry import STUDY_KINDS

# its module fixture is built once and the launcher (conftest) started once: the whole file runs on one xdist worker
# with the other files of the group (make test: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("launcher")

ROOT = Path(__file__).resolve().parents[1]

DOE = """
study: tiny_doe
n_steps: 40
controller: {param: V, q_I: 1.0e+4, horizon: 10}
outputs: {figures: [], timeseries: false}
"""
MULTI = """
kind: multi
study: tiny_multi
model: {kind: cathode}
params: [c, V]
n_steps: 40
controller: {q_R: 1.0, horizon: 10, convexify: fold}
runs:
  - {name: single_V, criterion: trace, params: [V], q_I: 1.0e+4}
  - {name: D, criterion: D, q_I: 1.0e+6, r: spectral}
"""
VALIDATION = """
kind: validation
study: tiny_validation
benchmark: {high: 70.0, step: 10.0, dwell_s: 1.0, rate_per_s: 10.0}
controller: {horizon: 10}
sigma: 100.0
monte_carlo: {n_realisations: 4, seed: 1, chunk_size: 2, workers: 1}
designs:
  - {signal: polarization}
  - {signal: doe, name: doe_V, param: V, q_I: 5.0e+4}
  - {signal: aprbs, low: 40.0, high: 80.0, min_hold_s: 0.5, max_hold_s: 2.0}
mismatch:
  cases: [{design: doe_V, plant: {V: 0.013}}]
  adaptive: false
ceiling: {n_random_starts: 0}
"""
PARETO = """
kind: pareto
study: tiny_pareto
horizon: 10
fronts: {V: {fold_q_I: [1000.0]}}
"""
KINDS = {"doe": DOE, "multi": MULTI, "validation": VALIDATION, "pareto": PARETO}


def _write(tmp_path: Path, kind: str) -> Path:
    path = tmp_path / f"{kind}.yaml"
    path.write_text(KINDS[kind])
    return path


def test_one_schema_base_for_every_kind():
    for module in (config, multi_config, validation_config, pareto_config):  # each kind's schema module
        assert module.Strict is schema.Strict
    assert validation.ValidationExperiment is not __import__("doe_mpc_cvx.studies.experiment").studies.experiment.\
        Experiment


def test_one_backend_default_for_every_kind():
    assert DEFAULTS["backend"] == "daqp"
    assert config.ControllerConfig().backend == multi_config.ControllerChoice().backend == "daqp"
    assert controller_kwargs(multi_config.ControllerChoice())["backend"] == "daqp"
    study = pareto_config.parse_pareto_study({"kind": "pareto", "study": "p", "fronts": {"V": {"fold_q_I": [1e3]}}},
                                             Path("p"))
    assert pareto._controller(pareto.study_points(study)[2], pareto.prepared(study)).backend == "daqp"


@pytest.mark.parametrize("study", ["paper", "sweep_V", "cathode_joint", "quadtank", "validation", "pareto"])
def test_show_works_on_every_kind_of_committed_results(study, capsys):
    assert main(["show", study, "--out", str(ROOT / "results")]) == 0
    out = capsys.readouterr().out
    first = {"paper": "run_id", "sweep_V": "run_id", "cathode_joint": "run", "quadtank": "run",
             "validation": "design", "pareto": "run_id"}[study]
    assert out.split()[0] == first
    rows = pd.read_csv(ROOT / "results" / study / "summary.csv")
    assert len(out.strip().splitlines()) == len(rows) + 1


def test_show_through_the_study_file(capsys):
    assert main(["show", str(ROOT / "experiments" / "validation.yaml"), "--out", str(ROOT / "results")]) == 0
    assert "achieved_over_ceiling_V" in capsys.readouterr().out


@pytest.fixture(scope="module")
def first_runs(tmp_path_factory):
    """Each kind's tiny study run once in this process (``--jobs 1``, with its progress bar): kind -> (study file,
    output root, stdout, stderr). The tests rerun, show or compare against copies of these results."""
    runs = {}
    for kind in KINDS:
        root = tmp_path_factory.mktemp(f"first_{kind}")
        path = _write(root, kind)
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            assert main(["run", str(path), "--out", str(root / "out"), "--jobs", "1"]) == 0
        runs[kind] = (path, root / "out", out.getvalue(), err.getvalue())
    return runs


def _copy_of_first_run(first_runs, kind: str, tmp_path: Path) -> tuple[Path, Path]:
    """The study file and a copy of the output root of its first run (the rerun may write into it)."""
    path, out, _, _ = first_runs[kind]
    shutil.copytree(out, tmp_path / "out", symlinks=True)
    return path, tmp_path / "out"


@pytest.mark.parametrize("kind", list(KINDS))
def test_every_kind_shows_progress_and_honest_counts(kind, first_runs, tmp_path, capsys):
    _, _, first_out, first_err = first_runs[kind]
    path, out = _copy_of_first_run(first_runs, kind, tmp_path)
    name = f"tiny_{kind}"
    assert f"{name}:" in first_err and "100%" in first_err, first_err  # tqdm's bar, on stderr
    n = len(pd.read_csv(out / name / "summary.csv"))
    expected_points = n - 1 if kind == "multi" else n  # multi: the benchmark row is not a point
    assert f"{name}: {expected_points} points computed, 0 from cache" in first_out
    assert main(["run", str(path), "--out", str(out), "--jobs", "1", "--quiet"]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""  # --quiet: no bar
    assert f"{name}: 0 points computed, {expected_points} from cache" in captured.out  # every kind has a cache
    show = main(["show", name, "--out", str(out)])
    assert show == 0 and capsys.readouterr().out.strip()


def test_a_multi_study_writes_its_solve_times_to_timing_csv_only(first_runs):
    folder = first_runs["multi"][1] / "tiny_multi"
    summary, timing = pd.read_csv(folder / "summary.csv"), pd.read_csv(folder / "timing.csv")
    assert "solve_ms_median" not in summary and "solve_ms" not in (folder / "summary.md").read_text()
    assert list(timing) == ["run", "solve_ms_median"] and list(timing["run"]) == list(summary["run"])


def test_validation_cache_hits_in_a_new_process(first_runs, tmp_path, launcher):
    """The cache the first run wrote (in this process) is hit by a new process with another hash seed (forked by
    the launcher, conftest, which was started with ``PYTHONHASHSEED=random``)."""
    path, out = _copy_of_first_run(first_runs, "validation", tmp_path)
    table = pd.read_csv(out / "tiny_validation" / "summary.csv")
    n = len(table)
    assert f"{n} points computed, 0 from cache" in first_runs["validation"][2]
    program = launcher.start(tmp_path, ["run", str(path), "--out", str(out), "--quiet", "--jobs", "1"],
                             module="doe_mpc_cvx")
    code, (second, err) = program.wait(600), program.output()
    assert code == 0, err
    assert f"0 points computed, {n} from cache" in second, second
    pd.testing.assert_frame_equal(pd.read_csv(out / "tiny_validation" / "summary.csv"), table)


def test_a_model_fingerprint_holds_numbers_not_addresses():
    model = CathodeModel().with_parameters(V=0.013)
    assert "0x" not in json.dumps(model_fingerprint(model))
    assert digest(model_fingerprint(model)) == digest(model_fingerprint(CathodeModel(V=0.013)))
    assert digest(model_fingerprint(model)) != digest(model_fingerprint(CathodeModel()))


def test_a_swept_horizon_is_in_the_run_id_and_shipped_run_ids_stay():
    study = study_from_dict({"study": "h", "controller": {"q_I": 500.0}, "sweep": {"controller.horizon": [20, 30]}})
    ids = [c.run_id() for c in study.runs]
    assert [i.rsplit("_", 1)[0] for i in ids] == ["V_qI500_none_h20", "V_qI500_none_h30"]
    assert ids[0].rsplit("_", 1)[1] == study.runs[0].digest()
    for name in ("paper", "sweep_V", "sweep_c"):  # the committed studies keep their run ids
        _, shipped = STUDY_KINDS["doe"], study_from_dict(
            __import__("yaml").safe_load((ROOT / "experiments" / f"{name}.yaml").read_text()),
            ROOT / "experiments" / f"{name}.yaml")
        committed = pd.read_csv(ROOT / "results" / name / "summary.csv")["run_id"].tolist()
        assert [c.run_id() for c in shipped.runs] == committed


def test_pareto_legend_labels_are_short():
    from doe_mpc_cvx.studies.outputs import short_label

    assert short_label(463.5268379094854) == "463.5" and short_label("auto") == "auto"


def test_dask_runs_a_pareto_and_a_multi_study_like_local_cores(first_runs, tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    paths = [first_runs[kind][0] for kind in ("pareto", "multi")]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        assert main(["run", *map(str, paths), "--out", str(tmp_path / "dask"), "--quiet", "--executor", "dask",
                     "--scheduler", cluster.scheduler_address]) == 0
    assert "tiny_pareto: 3 points computed" in capsys.readouterr().out  # benchmark, ceiling, fold
    for kind in ("pareto", "multi"):
        name = f"tiny_{kind}"
        local = pd.read_csv(first_runs[kind][1] / name / "summary.csv")
        dask = pd.read_csv(tmp_path / "dask" / name / "summary.csv")
        pd.testing.assert_frame_equal(dask, local)


def test_dask_runs_a_validation_study_like_local_cores(first_runs, tmp_path):
    distributed = pytest.importorskip("distributed")
    path, local_out, _, _ = first_runs["validation"]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        assert main(["run", str(path), "--out", str(tmp_path / "dask"), "--quiet", "--executor", "dask",
                     "--scheduler", cluster.scheduler_address]) == 0
    local = pd.read_csv(local_out / "tiny_validation" / "summary.csv")
    dask = pd.read_csv(tmp_path / "dask" / "tiny_validation" / "summary.csv")
    pd.testing.assert_frame_equal(dask, local)
    assert np.isfinite(dask["fisher_V"]).all()
