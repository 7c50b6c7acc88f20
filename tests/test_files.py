"""Hostile files: damaged cache entries, symbolic links, unusable output folders, leftovers, umask, exit status."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hostile import cache_damages, forge, swap

from doe_mpc_cvx.analysis import identify
from doe_mpc_cvx.cli import main
from doe_mpc_cvx.errors import CacheEntryWarning, OutputPathError
from doe_mpc_cvx.files import HOST_TAG, atomic_write, write_if_changed
from doe_mpc_cvx.maths.signals import polarization_curve
from doe_mpc_cvx.models import CathodeModel
from doe_mpc_cvx.studies.cache import EntryCache, MonteCarloCache
from doe_mpc_cvx.studies.config import load_study
from doe_mpc_cvx.studies.runner import RunOptions, run_study
from doe_mpc_cvx.studies.validation import _Study
from doe_mpc_cvx.studies.validation_config import validation_from_dict

# its module fixtures are built once: the whole file runs on one xdist worker (make test: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("files")

STUDY = """
study: hostile
n_steps: 40
controller: {param: V, horizon: 5, backend: daqp}
outputs: {figures: []}
sweep:
  controller.q_I: [0.0, 1.0e+4]
"""


def run(config: Path, out: Path, *extra: str) -> int:
    return main(["run", str(config), "--out", str(out), "--jobs", "1", "--quiet", *extra])


def table(folder: Path) -> pd.DataFrame:
    return pd.read_csv(folder / "summary.csv", keep_default_na=False)


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    """The study, run once: its config and results folder."""
    root = tmp_path_factory.mktemp("baseline")
    config = root / "hostile.yaml"
    config.write_text(STUDY)
    assert run(config, root / "results") == 0
    return config, root / "results" / "hostile"


def copy_of(folder: Path, out: Path) -> Path:
    shutil.copytree(folder, out / folder.name, symlinks=True)
    return out / folder.name


@pytest.mark.parametrize("damage", sorted(cache_damages(Path("/unused"))))
def test_a_damaged_cache_entry_is_discarded_with_one_warning_and_recomputed_identically(baseline, tmp_path, capsys,
                                                                                       damage):
    config, reference = baseline
    out = tmp_path / "a" / "b" / "results"  # ../../../../ from timeseries/ stays inside tmp_path
    folder = copy_of(reference, out)
    entry = sorted((folder / "cache").glob("*.json"))[0]
    which, make = cache_damages(tmp_path / "outside")[damage]
    make(entry if which == "json" else entry.with_suffix(".npz"))
    assert run(config, out) == 0
    captured = capsys.readouterr()
    warnings = captured.err.splitlines()
    assert len(warnings) == 1 and warnings[0].startswith(f"warning: cache entry {entry} "), captured.err
    assert warnings[0].endswith("discarded, computing it again") and len(warnings[0]) < 400  # no file content
    assert "1 points computed, 1 from cache, 0 with errors" in captured.out
    pd.testing.assert_frame_equal(table(folder), table(reference))
    for series in (reference / "timeseries").glob("*.csv"):
        pd.testing.assert_frame_equal(pd.read_csv(folder / "timeseries" / series.name).drop(columns="solve_ms"),
                                      pd.read_csv(series).drop(columns="solve_ms"))
    assert sorted(p.name for p in folder.rglob("*")) == sorted(p.name for p in reference.rglob("*"))
    assert not list(tmp_path.rglob("*ESCAPED*")) and not (tmp_path / "outside").exists()
    assert run(config, out) == 0  # the recomputed entry is valid again
    assert "0 points computed, 2 from cache" in capsys.readouterr().out


def _small_validation(folder: Path) -> _Study:
    cfg = validation_from_dict({
        "kind": "validation", "study": "v", "benchmark": {"high": 70.0, "step": 10.0, "dwell_s": 1.0},
        "monte_carlo": {"n_realisations": 2, "workers": 1},
        "designs": [{"signal": "polarization"}, {"signal": "doe", "name": "doe_V", "param": "V", "q_I": 5.0e4}],
        "mismatch": {"cases": [{"design": "doe_V", "plant": {"V": 0.013}}], "update_every_s": 2.0},
    })
    return _Study(cfg, folder)


@pytest.fixture(scope="module")
def small_validation_first(tmp_path_factory) -> tuple[Path, tuple[np.ndarray, ...]]:
    """The small validation study's closed loops computed once, with no cache warning: its folder and the inputs
    (read-only). Tests damage copies of the folder."""
    folder = tmp_path_factory.mktemp("small_validation")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        first = [e.u.copy() for e in _small_validation(folder).experiments()]
    assert not [w for w in caught if w.category is CacheEntryWarning]
    for u in first:
        u.flags.writeable = False
    return folder, tuple(first)


def _copy_of_small_validation(small_validation_first, tmp_path: Path) -> list[np.ndarray]:
    """This test's copy of the first computation's folder (in ``tmp_path``) and the inputs it computed."""
    folder, first = small_validation_first
    shutil.copytree(folder, tmp_path, dirs_exist_ok=True)
    return list(first)


def test_truncated_validation_closed_loops_are_discarded_and_recomputed_identically(tmp_path, recwarn,
                                                                                   small_validation_first):
    first = _copy_of_small_validation(small_validation_first, tmp_path)
    entries = sorted((tmp_path / "cache" / "experiments").glob("*.npz"))
    assert len(entries) == 4  # the nominal design, then guess, oracle and adaptive on the mismatched plant
    for path in entries:
        path.write_bytes(path.read_bytes()[:-7])
    assert not [w for w in recwarn.list if w.category is CacheEntryWarning]
    again = [e.u for e in _small_validation(tmp_path).experiments()]
    messages = [str(w.message) for w in recwarn.list if w.category is CacheEntryWarning]
    assert len(messages) == 4 and all("not a valid .npz" in m and "computing it again" in m for m in messages)
    for a, b in zip(again, first, strict=True):
        np.testing.assert_array_equal(a, b)


def test_damaged_monte_carlo_chunks_are_discarded_and_refitted_identically(tmp_path, recwarn):
    model = CathodeModel()
    u = polarization_curve(model, high=70.0, step=10.0, dwell_s=1.0)
    cache = MonteCarloCache(EntryCache(tmp_path))
    first = identify.monte_carlo(model, u, 4, 100.0, seed=3, chunk_size=2, n_workers=1, cache=cache)
    chunks = sorted(tmp_path.glob("*.json"), key=lambda p: json.loads(p.read_text())["key"])
    npz = chunks[0].with_suffix(".npz")
    npz.write_bytes(npz.read_bytes()[:40])  # truncated inside the archive
    cache.entries.store(json.loads(chunks[1].read_text())["key"], {}, {"values": np.full((2, 4), -1.0)})  # negative
    again = identify.monte_carlo(model, u, 4, 100.0, seed=3, chunk_size=2, n_workers=1, cache=cache)
    messages = [str(w.message) for w in recwarn.list if w.category is CacheEntryWarning]
    assert len(messages) == 2 and "not a valid .npz" in messages[0] and "neither positive nor a failed" in messages[1]
    np.testing.assert_array_equal(again.estimates, first.estimates)


def test_a_symlinked_timeseries_folder_is_refused_before_anything_runs(baseline, tmp_path, capsys):
    config, _ = baseline
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (tmp_path / "results" / "hostile").mkdir(parents=True)
    (tmp_path / "results" / "hostile" / "timeseries").symlink_to(elsewhere)
    assert run(config, tmp_path / "results") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "timeseries is a symbolic link" in err
    assert not list(elsewhere.iterdir()) and not (tmp_path / "results" / "hostile" / "cache").exists()


def test_writes_refuse_paths_outside_the_study_folder_and_links_on_the_way(tmp_path):
    root = tmp_path / "study"
    (tmp_path / "elsewhere").mkdir()
    atomic_write(root / "figures" / "a.csv", lambda p: p.write_text("ok"), root=root)
    (root / "timeseries").symlink_to(tmp_path / "elsewhere")
    for target in (root / "timeseries" / "x.csv", root / "timeseries" / "deeper" / "x.csv",
                   root / ".." / "x.csv", root / "figures" / ".." / ".." / "x.csv", tmp_path / "x.csv"):
        with pytest.raises(OutputPathError):
            atomic_write(target, lambda p: p.write_text("no"), root=root)
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a.csv", "elsewhere", "figures", "study", "timeseries"]
    link = root / "figures" / "b.csv"  # a link to a file is replaced by the file, its target untouched
    link.symlink_to(tmp_path / "elsewhere" / "target.csv")
    atomic_write(link, lambda p: p.write_text("new"), root=root)
    assert not link.is_symlink() and link.read_text() == "new" and not list((tmp_path / "elsewhere").iterdir())


@pytest.mark.parametrize("name", [".", "..", "a/b", "../up", "/abs", ""])
def test_a_study_name_that_is_not_a_plain_folder_name_never_writes_outside_out(tmp_path, name):
    study = load_study_text(tmp_path, STUDY).model_copy(update={"study": name})  # as if the schema had let it in
    with pytest.raises(OutputPathError, match="not a plain folder name"):
        run_study(study, RunOptions(out_root=tmp_path / "out", jobs=1, progress=False))
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["hostile.yaml"]


def load_study_text(folder: Path, text: str):
    config = folder / "hostile.yaml"
    config.write_text(text)
    return load_study(config)


@pytest.mark.parametrize("name", [".", ".."])
def test_the_cli_refuses_a_dot_study_name_in_one_line(tmp_path, capsys, name):
    config = tmp_path / "dots.yaml"
    config.write_text(STUDY.replace("study: hostile", f"study: '{name}'"))
    assert run(config, tmp_path / "sub" / "out") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {config}: ")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["dots.yaml"]


def test_two_study_files_with_the_same_name_are_refused_before_anything_runs(tmp_path, capsys):
    first, second = tmp_path / "first.yaml", tmp_path / "second.yaml"
    first.write_text(STUDY)
    second.write_text(STUDY.replace("q_I: [0.0, 1.0e+4]", "q_I: [2.0e+4]"))
    assert main(["run", str(first), str(second), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "both have study: 'hostile'" in err and str(second) in err
    assert not (tmp_path / "out" / "hostile").exists()


def test_an_unusable_out_is_one_line(tmp_path, capsys):
    config = tmp_path / "s.yaml"
    config.write_text(STUDY)
    (tmp_path / "file").write_text("not a folder")
    for out, message in ((tmp_path / "file", "is a file, not a folder"),
                         (tmp_path / "file" / "sub", "the folder cannot be created (Not a directory)")):
        assert run(config, out) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: --out {out}: {message}") and err.count("\n") == 1
    assert (tmp_path / "file").read_text() == "not a folder"


def test_a_folder_in_the_place_of_an_output_file_is_one_line(baseline, tmp_path, capsys):
    config, reference = baseline
    folder = copy_of(reference, tmp_path)
    (folder / "summary.csv").unlink()
    (folder / "summary.csv").mkdir()
    assert run(config, tmp_path) == 2
    err = capsys.readouterr().err
    assert err == f"error: {folder / 'summary.csv'}: Is a directory\n"


def test_leftovers_of_interrupted_writes_are_removed_by_the_next_run_but_not_a_running_ones(baseline, tmp_path):
    config, reference = baseline
    folder = copy_of(reference, tmp_path)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    leftovers = [folder / "cache" / f".abc.npz.{HOST_TAG}-{dead_pid}-0123abcd.tmp",
                 folder / "timeseries" / f".x.csv.{HOST_TAG}-{dead_pid}-89abcdef.tmp"]
    kept = [folder / "cache" / f".abc.json.{HOST_TAG}-{os.getpid()}-00000000.tmp",  # a running process's write
            folder / "cache" / f".abc.json.00000000-{dead_pid}-00000000.tmp",  # another host's
            folder / ".notes", folder / "timeseries" / ".keep.a1b2c3d4.txt"]  # the user's
    for path in leftovers + kept:
        path.write_text("partial")
    assert run(config, tmp_path) == 0
    assert not any(p.exists() for p in leftovers) and all(p.exists() for p in kept)


def test_outputs_follow_the_umask(tmp_path):
    config = tmp_path / "s.yaml"
    config.write_text(STUDY.replace("q_I: [0.0, 1.0e+4]", "q_I: [0.0]").replace("figures: []", "figures: [runs]"))
    previous = os.umask(0o027)
    try:
        assert run(config, tmp_path / "out") == 0
    finally:
        os.umask(previous)
    files = [p for p in (tmp_path / "out").rglob("*") if p.is_file()]
    assert {p.suffix for p in files} == {".csv", ".md", ".json", ".npz", ".png", ".key"}  # .key: cache/outputs/
    assert {oct(p.stat().st_mode & 0o777) for p in files} == {oct(0o640)}


def test_run_exits_non_zero_when_points_are_refused_with_each_reason_once(tmp_path, capsys):
    config = tmp_path / "refused.yaml"
    config.write_text("""
study: refused
n_steps: 20
controller: {param: V, horizon: 5, r: 1.0, convexify: fold}
outputs: {figures: []}
sweep:
  controller.q_I: [1.0e+4, 2.0e+4]
  disturbance: [null, {t: 1.0, amplitude: -50.0}, {t: 1.5, amplitude: -50.0}]
""")
    assert run(config, tmp_path) == 1
    out, err = capsys.readouterr()
    assert "6 points computed, 0 from cache, 6 with errors" in out
    lines = err.splitlines()
    assert len(lines) == 2 and all(line.startswith("error: refused: 3 points: input-increment penalty r = 1 ")
                                   for line in lines)
    assert len(pd.read_csv(tmp_path / "refused" / "summary.csv")) == 6  # everything computed is written


def _entries(folder: Path) -> list[Path]:
    """A cache folder's records, in the order of their keys."""
    return sorted(folder.glob("*.json"), key=lambda p: json.loads(p.read_text())["key"])


def _numbers(folder: Path) -> pd.DataFrame:
    """A study's summary (no wall-clock column: those are in timing.csv)."""
    return pd.read_csv(folder / "summary.csv", keep_default_na=False)


MULTI = """
kind: multi
study: joint
model: {kind: cathode}
params: [c, V]
n_steps: 40
controller: {horizon: 5}
runs: [{name: D, criterion: D, q_I: 1.0e+3}]
"""
PARETO = "kind: pareto\nstudy: fronts\nhorizon: 5\nfronts: {V: {}, c: {}}\n"


@pytest.fixture(scope="module")
def first_runs(tmp_path_factory):
    """The first run of a study text (exit 0), computed once per text: text -> its study folder. Tests damage
    copies of it only."""
    done: dict[str, Path] = {}

    def first_run(text: str) -> Path:
        if text not in done:
            root = tmp_path_factory.mktemp("first")
            config = root / "study.yaml"
            config.write_text(text)
            assert run(config, root / "out") == 0
            done[text] = next((root / "out").iterdir())
        return done[text]

    return first_run


@pytest.mark.parametrize("text, forgery", [(MULTI, "every number x1.5"), (PARETO, "every number x1.5"),
                                            (PARETO, "swapped"), (PARETO, "NaN in every number")],
                         ids=["multi x1.5", "pareto x1.5", "pareto swapped", "pareto NaN"])
def test_a_forged_cache_entry_of_any_kind_is_caught_and_recomputed(tmp_path, capsys, first_runs, text, forgery):
    """A consistent forgery (every number of an entry x1.5, two entries swapped, a Pareto row of NaN with its digest
    recomputed) changed the outputs of multi and Pareto studies silently, and the NaN row gave empty cells with
    exit 0: every kind now reads the one cache, whose digest binds an entry's content to its key."""
    config = tmp_path / "study.yaml"
    config.write_text(text)
    folder = copy_of(first_runs(text), tmp_path / "out")  # the study's first run (exit 0), this test's copy
    first = _numbers(folder)
    records = _entries(folder / "cache")
    if forgery == "swapped":
        swap(*records[:2])
    elif forgery == "every number x1.5":
        forge(records[0])
    else:
        record = json.loads(records[0].read_text())
        rows = [{k: float("nan") if isinstance(v, float) else v for k, v in row.items()}
                for row in record["data"]["rows"]]
        EntryCache(records[0].parent).store(record["key"], {**record["data"], "rows": rows})  # a valid digest:
        # caught by the rows' own check
    capsys.readouterr()
    assert run(config, tmp_path / "out") == 0
    warnings = capsys.readouterr().err.splitlines()
    assert len(warnings) == (2 if forgery == "swapped" else 1), warnings
    assert all(w.startswith("warning: cache entry ") and w.endswith("discarded, computing it again") for w in warnings)
    pd.testing.assert_frame_equal(_numbers(folder), first)
    assert run(config, tmp_path / "out") == 0 and capsys.readouterr().err == ""


def test_forged_and_swapped_validation_entries_are_caught_and_recomputed(tmp_path, recwarn, small_validation_first):
    first = _copy_of_small_validation(small_validation_first, tmp_path)
    loops = _entries(tmp_path / "cache" / "experiments")
    swap(loops[0], loops[1])
    forge(loops[2])
    again = [e.u for e in _small_validation(tmp_path).experiments()]
    messages = [str(w.message) for w in recwarn.list if w.category is CacheEntryWarning]
    assert len(messages) == 3 and sum("another entry's record" in m for m in messages) == 2
    assert sum("does not match its digest" in m for m in messages) == 1  # in the order the entries are read
    for a, b in zip(again, first, strict=True):
        np.testing.assert_array_equal(a, b)


@contextlib.contextmanager
def read_only(folder: Path):
    """``folder`` and every folder in it read-only: immutable for root (``chattr +i``), ``a-w`` for anyone else."""
    folders = [folder, *(p for p in folder.rglob("*") if p.is_dir())]
    if os.geteuid() == 0:
        if subprocess.run(["chattr", "+i", *map(str, folders)], capture_output=True).returncode != 0:
            pytest.skip("no way to make a folder read-only for root here (chattr +i)")
        undo = ["chattr", "-i", *map(str, folders)]
    else:
        modes = {p: p.stat().st_mode for p in folders}
        for p in folders:
            p.chmod(0o555)
    try:
        yield
    finally:
        if os.geteuid() == 0:
            subprocess.run(undo, check=True)
        else:
            for p, mode in modes.items():
                p.chmod(mode)


@pytest.mark.parametrize("text, change", [(STUDY, ("1.0e+4]", "2.0e+4]")), (MULTI, ("1.0e+3}", "2.0e+3}")),
                                          (PARETO, ("c: {}", "c: {fold_q_I: [1]}"))], ids=["doe", "multi", "pareto"])
def test_a_finished_study_reruns_in_a_read_only_folder_and_a_write_it_needs_is_one_line(tmp_path, capsys, first_runs,
                                                                                       text, change):
    config = tmp_path / "study.yaml"
    config.write_text(text)
    folder = copy_of(first_runs(text), tmp_path / "out")  # the finished study (its first run), this test's copy
    before = {p: p.stat().st_mtime_ns for p in folder.rglob("*")}
    capsys.readouterr()
    with read_only(folder):
        assert run(config, tmp_path / "out") == 0  # nothing to write: nothing written
        assert {p: p.stat().st_mtime_ns for p in folder.rglob("*")} == before
        assert capsys.readouterr().err == ""
        config.write_text(text.replace(*change))
        assert run(config, tmp_path / "out") == 2  # a new point must be cached
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"error: {folder}/") and ".tmp" not in err


def test_a_table_that_moved_only_by_round_off_is_not_rewritten(tmp_path):
    path = tmp_path / "summary.csv"
    assert write_if_changed(path, "run,fisher,note\na,1.234567891e+11,x\nb,nan,\n")
    stamp = path.stat().st_mtime_ns
    # another machine's last digits (1e-10 relative), the same NaN and text: the committed file stays as it was
    assert not write_if_changed(path, "run,fisher,note\na,1.234567891123e+11,x\nb,nan,\n")
    assert path.stat().st_mtime_ns == stamp and "1.234567891e+11" in path.read_text()
    # a real change of a number (1e-8), of a text cell or of the shape is written
    for text in ("run,fisher,note\na,1.23456790e+11,x\nb,nan,\n", "run,fisher,note\na,1.234567891e+11,y\nb,nan,\n",
                 "run,fisher,note\na,1.234567891e+11,x\n"):
        assert write_if_changed(path, text) and path.read_text() == text
    md = tmp_path / "summary.md"  # any other file is compared byte for byte
    write_if_changed(md, "| 1.0000000001 |\n")
    assert write_if_changed(md, "| 1.0000000002 |\n")
