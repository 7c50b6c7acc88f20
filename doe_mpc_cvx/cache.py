"""Cache of finished study points: ``<digest>.json`` (summary row, scalars) and ``<digest>.npz`` (trajectories).

A point is keyed by :meth:`~doe_mpc_cvx.config.RunConfig.digest`, the hash of its resolved configuration, the
package version and :data:`~doe_mpc_cvx.config.CACHE_VERSION`. Both files are written atomically, the arrays
first, so a point counts as finished exactly when its JSON file exists; an interrupted run leaves no partial point.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import CACHE_VERSION, RunConfig
from .outputs import atomic_write
from .runner import Experiment, RunOutcome
from .simulate import ClosedLoopResult

ARRAYS = ("u_cmd", "u", "y", "y_ref", "psi", "slack_kpa", "solve_times_s")
SCALARS = ("param", "dt", "fisher", "disturbance", "disturbance_t", "theta")


@dataclass(frozen=True)
class PointCache:
    """The cache folder of one study (``results/<study>/cache``)."""

    folder: Path

    def _paths(self, config: RunConfig) -> tuple[Path, Path]:
        digest = config.digest()
        return self.folder / f"{digest}.json", self.folder / f"{digest}.npz"

    def store(self, outcome: RunOutcome) -> None:
        """Write a finished point: its arrays (if it ran), then its JSON record."""
        meta_path, arrays_path = self._paths(outcome.config)
        record: dict[str, object] = {"cache_version": CACHE_VERSION, "row": outcome.row, "result": None}
        result = outcome.result
        if result is not None:
            arrays = {name: getattr(result, name) for name in ARRAYS} | {"benchmark_u": outcome.benchmark_u}
            atomic_write(arrays_path, lambda p: np.savez(p, **arrays))
            record["result"] = {name: getattr(result, name) for name in SCALARS} | {"status": list(result.status)}
        atomic_write(meta_path, lambda p: p.write_text(json.dumps(record, indent=1)))

    def load(self, config: RunConfig) -> RunOutcome | None:
        """The cached outcome of a point, or None if it has not finished (or the cache is unreadable)."""
        meta_path, arrays_path = self._paths(config)
        try:
            record = json.loads(meta_path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None
        if record.get("cache_version") != CACHE_VERSION:
            return None
        if record["result"] is None:
            return RunOutcome(config, record["row"], None, None)
        try:
            with np.load(arrays_path) as data:
                arrays = {name: data[name] for name in (*ARRAYS, "benchmark_u")}
        except (FileNotFoundError, ValueError, KeyError, OSError):
            return None
        exp = Experiment.from_config(config)
        scalars = record["result"]
        result = ClosedLoopResult(
            **{name: arrays[name] for name in ARRAYS},
            **{name: scalars[name] for name in SCALARS},
            status=tuple(scalars["status"]),
            plant=exp.plant,
            limits=exp.limits,
        )
        return RunOutcome(config, record["row"], result, arrays["benchmark_u"])
