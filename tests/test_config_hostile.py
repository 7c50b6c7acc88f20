"""Hostile study files (tests/hostile_configs.py) through ``doe-mpc validate``, each under a deadline and with
the worker's address space capped: every one ends in success or in ``error:`` lines with exit status 2, never a
traceback, a hang or a blow-up, and no error quotes a file's content; every file ``validate`` accepts then runs
(``doe-mpc run``) to exit 0, ``warning:`` lines allowed.

``make test`` runs a seeded sample of the 680 generated cases: three of each of the 17 generators (every category),
drawn with ``random.Random(QUICK_SEED)`` from the whole campaign; ``make stress`` runs all 680.
"""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import pytest
from hostile_configs import DEADLINE_S, GENERATORS, RUN_DEADLINE_S, SECRET, generate

pytestmark = pytest.mark.xdist_group("launcher")  # one launcher per worker (conftest; make test: --dist loadgroup)

WORKER = Path(__file__).with_name("hostile_configs.py")
N_FULL = 680
#: The quick sample: this many cases of each generator (case ``i`` comes from generator ``i % len(GENERATORS)``).
QUICK_PER_GENERATOR, QUICK_SEED = 3, 0


def quick_ids() -> list[int]:
    """The ids of ``make test``'s sample of the full campaign, the same at every run."""
    rng, step = random.Random(QUICK_SEED), len(GENERATORS)
    return sorted(i for g in range(step) for i in rng.sample(range(g, N_FULL, step), QUICK_PER_GENERATOR))


def run_hostile(launcher, cases: list[dict[str, Any]], folder: Path) -> list[dict[str, Any]]:
    """Run the cases in one capped worker process (forked by the launcher, conftest); one result per case, in
    order."""
    cases_file, results_file = folder / "cases.json", folder / "results.jsonl"
    cases_file.write_text(json.dumps(cases))
    worker = launcher.start(folder, [str(cases_file), str(results_file)], script=WORKER, name="worker")
    code = worker.wait((DEADLINE_S + RUN_DEADLINE_S) * len(cases) + 120)
    assert code == 0, worker.output()[1][-3000:]
    return [json.loads(line) for line in results_file.read_text().splitlines()]


def problem(result: dict[str, Any]) -> str | None:
    """What is wrong with one case's outcome from a user's point of view, or None: ``validate`` ends in ``ok`` or in
    ``error:`` lines with exit 2, and a file it accepts runs to exit 0 (``warning:`` lines allowed)."""
    if result["escaped"]:
        return result["escaped"]
    out, err = result["stdout"], result["stderr"]
    if SECRET in out + err or "root:x:" in out + err:
        return "an error quotes a file's content"
    if result["code"] == 0:
        if err != "" or ": ok, study " not in out:
            return f"exit 0 with stderr {err!r}"
        if "run_code" not in result:
            return None
        run_err = result["run_stderr"]
        if result["run_escaped"]:
            return f"accepted, then run: {result['run_escaped']}"
        if result["run_code"] != 0 or any(not line.startswith("warning: ") for line in run_err.splitlines()):
            return f"accepted, then run exits {result['run_code']}: {run_err[-1500:]!r}"
        return None
    lines = err.splitlines()
    if result["code"] != 2 or out or not lines or not err.endswith("\n"):
        return f"exit {result['code']}, stdout {out!r}, stderr {err!r}"
    if any(not line.startswith("error: ") for line in lines) or "Traceback" in err:
        return f"not only error lines: {err!r}"
    if len(set(lines)) != len(lines):
        return f"an error line repeated: {err!r}"
    if len(lines) > 1 and not all(" point" in line or " design" in line for line in lines):  # distinct refusals
        return f"several lines for one file error: {err!r}"
    return None


def _check(launcher, ids: list[int], tmp_path: Path) -> list[dict[str, Any]]:
    cases = generate(N_FULL, keep=ids)  # each the case of the full campaign, only these written out
    results = run_hostile(launcher, cases, tmp_path)
    assert [r["id"] for r in results] == [c["id"] for c in cases]
    bad = {r["id"]: (r["category"], problem(r)) for r in results if problem(r)}
    assert not bad, json.dumps(bad, indent=1)[:6000]
    categories = {r["category"] for r in results}
    assert {"numbers", "nesting", "alias", "duplicate", "sweep", "file", "name", "rmse", "csv", "in_range"} <= (
        categories)
    assert any(r["code"] == 2 for r in results) and sum("run_code" in r for r in results) >= 10
    return results


def test_hostile_configs_quick(tmp_path, launcher):
    _check(launcher, quick_ids(), tmp_path)


@pytest.mark.stress
def test_hostile_configs_full(tmp_path, launcher):
    results = _check(launcher, list(range(N_FULL)), tmp_path)
    ran = [r for r in results if "run_code" in r]
    summary = {
        "cases": len(results), "ok": sum(r["code"] == 0 for r in results),
        "refused": sum(r["code"] == 2 for r in results), "ran": len(ran),
        "not_run_costly": sum("run_skipped" in r for r in results),
        "accepted_then_failed": sum(r["run_code"] != 0 for r in ran),
        "tracebacks": sum(r["code"] == -2 or r.get("run_code") == -2 for r in results),
        "hangs": sum(r["code"] == -1 or r.get("run_code") == -1 for r in results),
        "slowest_validate_s": round(max(r["seconds"] for r in results), 2),
        "slowest_run_s": round(max(r["run_seconds"] for r in ran), 2),
        "worker_peak_rss_mb": round(max(r["maxrss_kb"] for r in results) / 1024, 1),
    }
    print(json.dumps(summary))
