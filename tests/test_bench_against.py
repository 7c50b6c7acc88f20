"""``benchmarks/against.py`` (``make bench-against``): its clock counts the job's own processes, a failing job is
recorded or stops the comparison with its output, and a base git cannot check out is a one-line refusal."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

SPEC = importlib.util.spec_from_file_location("against", Path(__file__).parents[1] / "benchmarks" / "against.py")
against = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(against)


def test_the_clock_counts_the_cpu_of_the_job_and_its_children(tmp_path):
    loop = "import time; sum(range(20_000_000)); open('own.txt', 'w').write(repr(time.process_time()))"
    job = f"import subprocess, sys; subprocess.run([sys.executable, '-c', {loop!r}], check=True)"
    seconds, passed = against.timed(tmp_path, [sys.executable, "-c", job], against.children_cpu_s, must_pass=True)
    assert passed and seconds >= float((tmp_path / "own.txt").read_text())  # the grandchild's own CPU, and more


def test_a_failing_suite_is_recorded_and_a_failing_cold_run_stops_with_its_output(tmp_path):
    fail = [sys.executable, "-c", "print('the end of the output'); raise SystemExit(3)"]
    assert against.timed(tmp_path, fail, against.children_cpu_s, must_pass=False)[1] is False
    with pytest.raises(SystemExit, match="exited 3:\nthe end of the output"):
        against.timed(tmp_path, fail, against.children_cpu_s, must_pass=True)


def test_the_jobs_run_the_base_study_files_and_the_suite():
    studies = ["base/experiments/paper.yaml"]
    one = against.command("cold1", studies, Path("out"))
    assert one[-2:] == ["--jobs", "1"] and "--force" in one and studies[0] in one
    assert "--jobs" not in against.command("cold", studies, Path("out"))
    assert against.command("suite", studies, Path("out"))[1:3] == ["-m", "pytest"]


def test_a_base_git_cannot_check_out_is_refused_in_one_line(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["against.py", "--base", "no-such-commit-0000", "--jobs", "cold1"])
    with pytest.raises(SystemExit, match="--base no-such-commit-0000: git cannot check it out"):
        against.main()
