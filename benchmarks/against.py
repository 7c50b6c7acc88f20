"""The same jobs on this tree and on an earlier commit, back to back: CPU-second ratios that hold across machines.

Absolute times differ between machines by up to 7x and drift on one machine by up to 2x within minutes, so a
speed claim is a ratio of runs that alternate on one machine. The earlier commit (``--base``, e.g. the commit an
issue measured on) is checked out into a temporary git worktree. Both trees run with this virtual environment and
one BLAS thread, alternating ``--rounds`` times:

* ``cold run, one process``: ``doe-mpc run <the base's experiments/*.yaml> --force --jobs 1``, the CPU time of the
  one process (robust to other load). Both trees run the *base's* study files, so they do the same work where the
  studies have grown since;
* ``cold run, workers``: the same with the default workers, the whole machine's busy CPU time (Linux; run on an
  otherwise quiet machine), as ``make experiments`` runs it;
* ``make test``: each tree's own suite (``pytest -n 2 --dist loadgroup``), the CPU time of its process tree; a
  failing suite is recorded (``base_passed``, ``head_passed``), not an error: an old commit may have flaky tests.

Writes ``results/bench/against.csv`` (one row per job and round: seconds for base and head, their ratio) and prints
the median ratio of each job.

    python benchmarks/against.py --base 6e566af [--rounds 2] [--jobs cold1,cold,suite]
"""

from __future__ import annotations

import argparse
import os
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import pandas as pd

from doe_mpc_cvx.files import atomic_write
from doe_mpc_cvx.workers import SINGLE_THREAD_ENV

OUT = Path("results/bench")
HEAD = Path(__file__).resolve().parents[1]


def machine_busy_s() -> float:
    """Busy CPU seconds of the whole machine since boot (``/proc/stat``: all but idle and iowait)."""
    fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    return (sum(fields) - fields[3] - fields[4]) / os.sysconf("SC_CLK_TCK")


def children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def timed(tree: Path, command: list[str], clock: Callable[[], float], must_pass: bool) -> tuple[float, bool]:
    """``clock`` seconds of ``command`` run in ``tree`` with that tree's package first on the path, and whether it
    exited 0 (``must_pass``: else stop, with its output's end)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"} | SINGLE_THREAD_ENV | {
        "PYTHONPATH": str(tree)}
    start = clock()
    done = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True, check=False)
    seconds = clock() - start
    if done.returncode != 0 and must_pass:
        output = (done.stdout + done.stderr)[-2000:]
        raise SystemExit(f"{tree}: {' '.join(command)} exited {done.returncode}:\n{output}")
    return seconds, done.returncode == 0


def command(job: str, base_studies: list[str], out: Path) -> list[str]:
    """The command line of a job; a cold run writes into ``out``."""
    if job == "suite":
        return [sys.executable, "-m", "pytest", "-q", "-n", "2", "--dist", "loadgroup", "-p", "no:cacheprovider"]
    run = [sys.executable, "-m", "doe_mpc_cvx", "run", *base_studies, "--quiet", "--force", "--out", str(out)]
    return [*run, "--jobs", "1"] if job == "cold1" else run


CLOCKS: dict[str, Callable[[], float]] = {"cold1": children_cpu_s, "cold": machine_busy_s, "suite": children_cpu_s}

NAMES = {"cold1": "cold run, one process (CPU s)", "cold": "cold run, workers (machine CPU s)",
         "suite": "make test (CPU s)"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="the earlier commit (any git revision)")
    parser.add_argument("--rounds", type=int, default=2, help="alternations of base and head (default 2)")
    parser.add_argument("--jobs", default="cold1,cold,suite", help="which jobs, comma-separated: cold1, cold, suite")
    args = parser.parse_args()
    # the jobs start with Ctrl-C's default action, also when this runs as a shell's background job (which ignores
    # SIGINT, and a child would inherit that: an old commit's interrupt tests then fail)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    chosen = args.jobs.split(",")
    if args.rounds < 1 or not set(chosen) <= set(NAMES):
        raise SystemExit(f"--rounds >= 1 and --jobs from {', '.join(NAMES)}")
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        base = Path(scratch) / "base"
        added = subprocess.run(["git", "worktree", "add", "--detach", str(base), args.base], cwd=HEAD,
                               capture_output=True, text=True, check=False)
        if added.returncode != 0:
            raise SystemExit(f"--base {args.base}: git cannot check it out ({added.stderr.strip()}); give a commit of "
                             "this clone's history")
        try:
            studies = sorted(str(p) for p in (base / "experiments").glob("*.yaml"))
            trees = {"base": base, "head": HEAD}
            for job in chosen:
                for k in range(args.rounds):
                    runs = {tree: timed(path, command(job, studies, Path(scratch) / f"results_{tree}"), CLOCKS[job],
                                        must_pass=job != "suite") for tree, path in trees.items()}
                    seconds = {tree: run[0] for tree, run in runs.items()}
                    rows.append({"job": NAMES[job], "round": k + 1, "base": args.base, "base_s": seconds["base"],
                                 "head_s": seconds["head"], "ratio": seconds["head"] / seconds["base"],
                                 "base_passed": runs["base"][1], "head_passed": runs["head"][1],
                                 "load_1min": round(os.getloadavg()[0], 2), "when": time.strftime("%Y-%m-%d %H:%M")})
                    print(f"{NAMES[job]}, round {k + 1}: base {seconds['base']:.1f}, head {seconds['head']:.1f}, "
                          f"ratio {seconds['head'] / seconds['base']:.2f}", flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=HEAD, check=False)
    table = pd.DataFrame(rows)
    atomic_write(OUT / "against.csv", lambda p: table.to_csv(p, index=False, float_format="%.4g"))
    for job, group in table.groupby("job", sort=False):
        print(f"{job}: median head/base {statistics.median(group['ratio']):.2f} over {len(group)} rounds")


if __name__ == "__main__":
    main()
