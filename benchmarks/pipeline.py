"""Wall times of the main job as a user meets them: start-up, ``validate``, a cold ``run`` and a rerun from cache.

Writes ``results/bench/pipeline.csv`` (one row per measurement: what, seconds, the command, the load average and the
number of cores when it ran) and prints it. Every command runs as its own process, the way ``make experiments``
runs it, with one BLAS thread (the Makefile's setting). The cold run writes into a fresh scratch folder with
``--force``, so it recomputes every point of every study and draws every figure; the rerun repeats the command on
the same folder, where everything is cached. The cold run's rows ``of which <study>`` split it at the line each
study prints when it is done. ``--studies-alone`` also times each study file in a command of its own.

    python benchmarks/pipeline.py [--repeats 5] [--studies-alone]
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

OUT = Path("results/bench")
STUDIES = sorted(Path("experiments").glob("*.yaml"))
#: One BLAS thread (the Makefile's setting) and Python's bytecode cache on, as on a user's machine: with
#: PYTHONDONTWRITEBYTECODE set, every module edited since its cache was written compiles again at every start.
ENV = {name: value for name, value in os.environ.items() if name != "PYTHONDONTWRITEBYTECODE"} | {
    "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: A study file with one mistake in its schema: ``validate`` must refuse it before building any controller.
SCHEMA_ERROR = "study: broken\ncontroller: {param: V, q_I: 1.0e+4, horizon: -5}\n"


def timed(command: list[str], expect_ok: bool = True) -> float:
    """Wall time (s) of one command; raises if its exit status is not the expected one."""
    start = time.perf_counter()
    done = subprocess.run(command, env=ENV, capture_output=True, text=True, check=False)
    elapsed = time.perf_counter() - start
    if (done.returncode == 0) != expect_ok:
        raise SystemExit(f"{' '.join(command)} exited {done.returncode}:\n{done.stderr[-2000:]}")
    return elapsed


def timed_studies(command: list[str]) -> tuple[float, list[tuple[str, float]]]:
    """Wall time (s) of one ``doe-mpc run`` and each study's split: the time from the previous study's report line
    (``<study>: N points computed, ...``; the first split includes the start-up) to its own."""
    start = last = time.perf_counter()
    splits = []
    with tempfile.TemporaryFile("w+") as errors, subprocess.Popen(command, env=ENV, stdout=subprocess.PIPE,
                                                                  stderr=errors, text=True) as proc:
        for line in proc.stdout or ():
            if " points computed, " in line:
                now = time.perf_counter()
                splits.append((line.split(":", 1)[0], now - last))
                last = now
        proc.wait()
        if proc.returncode != 0:
            errors.seek(0)
            raise SystemExit(f"{' '.join(command)} exited {proc.returncode}:\n{errors.read()[-2000:]}")
    return time.perf_counter() - start, splits


def row(what: str, seconds: float, command: list[str]) -> dict[str, object]:
    shown = " ".join(command).replace(sys.executable, "python").replace(tempfile.gettempdir(), "<tmp>")
    return {"measurement": what, "seconds": round(seconds, 3), "command": re.sub(r"<tmp>/[^/ ]+", "<scratch>", shown),
            "load_1min": round(os.getloadavg()[0], 2), "cores": os.cpu_count()}


def median_of(what: str, command: list[str], repeats: int, expect_ok: bool = True) -> dict[str, object]:
    return row(f"{what} (median of {repeats})", statistics.median(timed(command, expect_ok) for _ in range(repeats)),
               command)


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} runs: give at least 1")
    return value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=_positive, default=5, help="runs of each start-up measurement (median)")
    parser.add_argument("--studies-alone", action="store_true", help="also time each study in its own command")
    args = parser.parse_args()
    cli = [sys.executable, "-m", "doe_mpc_cvx"]
    rows = [median_of("import doe_mpc_cvx", [sys.executable, "-c", "import doe_mpc_cvx"], args.repeats),
            median_of("doe-mpc --help", [*cli, "--help"], args.repeats)]
    with tempfile.TemporaryDirectory() as scratch:
        broken = Path(scratch) / "broken.yaml"
        broken.write_text(SCHEMA_ERROR)
        rows.append(median_of("doe-mpc validate, a schema error", [*cli, "validate", str(broken)], args.repeats,
                              expect_ok=False))
        validate = [*cli, "validate", *map(str, STUDIES)]
        rows.append(row("doe-mpc validate experiments/*.yaml", timed(validate), validate))
        out = Path(scratch) / "results"
        run = [*cli, "run", *map(str, STUDIES), "--quiet", "--out", str(out)]
        total, splits = timed_studies([*run, "--force"])
        rows.append(row("doe-mpc run experiments/*.yaml --force (cold)", total, [*run, "--force"]))
        rows += [row(f"  of which {study}", seconds, [*run, "--force"]) for study, seconds in splits]
        rows.append(row("doe-mpc run experiments/*.yaml (rerun from cache)", timed(run), run))
        if args.studies_alone:
            for study in STUDIES:
                alone = [*cli, "run", str(study), "--quiet", "--force", "--out", str(Path(scratch) / "alone")]
                rows.append(row(f"doe-mpc run {study} --force (alone)", timed(alone), alone))
    table = pd.DataFrame(rows)
    OUT.mkdir(parents=True, exist_ok=True)
    table.to_csv(OUT / "pipeline.csv", index=False)
    print(table.drop(columns="command").to_string(index=False))


if __name__ == "__main__":
    main()
