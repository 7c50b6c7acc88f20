"""The validation study honours ``--jobs``: without ``monte_carlo.workers`` a run with ``--jobs 1`` starts no
worker process (closed loops, ceilings and Monte Carlo chunks all run in this process)."""

from __future__ import annotations

import os

import pandas as pd

import doe_mpc_cvx.workers
from doe_mpc_cvx.cli import main

TINY = """
kind: validation
study: tiny
benchmark: {high: 70.0, step: 10.0, dwell_s: 1.0, rate_per_s: 10.0}
controller: {horizon: 10}
sigma: 100.0
monte_carlo: {n_realisations: 4, seed: 1, chunk_size: 2}
designs:
  - {signal: polarization}
  - {signal: doe, name: doe_V, param: V, q_I: 5.0e+4}
ceiling: {n_random_starts: 1}
"""


def test_jobs_1_runs_the_study_in_this_process(tmp_path, monkeypatch) -> None:
    def no_pool(*args: object, **kwargs: object) -> None:
        raise AssertionError("a worker pool was started although --jobs 1 was given")

    monkeypatch.setattr(os, "cpu_count", lambda: 4)  # a default of the core count would ask for 4 workers
    monkeypatch.setattr(doe_mpc_cvx.workers, "ProcessPoolExecutor", no_pool)
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    assert main(["run", str(path), "--out", str(tmp_path / "results"), "--quiet", "--jobs", "1"]) == 0
    table = pd.read_csv(tmp_path / "results" / "tiny" / "summary.csv")
    assert list(table["design"]) == ["polarization", "doe_V"]
    assert (table["fits_failed"] == 0).all()

