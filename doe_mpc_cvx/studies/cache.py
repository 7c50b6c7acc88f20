"""Cache of finished study points: ``<digest>.json`` (summary row, scalars) and ``<digest>.npz`` (trajectories).

A point is keyed by :meth:`~doe_mpc_cvx.studies.config.RunConfig.digest`, the hash of its resolved configuration, the
package version and :data:`~doe_mpc_cvx.version.CACHE_VERSION` (a registered model's point by
:meth:`~doe_mpc_cvx.studies.config.ModelRunConfig.digest`, which also holds its kind's code). Both files are
written atomically, the arrays first, so a point counts as finished exactly when its JSON file exists; an
interrupted run leaves no partial point.

Cache files are untrusted input (:mod:`~doe_mpc_cvx.untrusted`): an entry is used only if it is a regular file of
bounded size, its JSON record has every field with the right type, its run id, parameter and weights are those of
the configuration it is looked up for, its arrays are float64 of the point's length and finite, and its summary
numbers agree with its trajectories. Anything else is discarded with one warning line and computed again. File
names and run ids always come from the configuration, never from a cache file.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..control.closed_loop import ClosedLoopResult
from ..errors import CacheEntryError, DoeMpcError
from ..files import atomic_write, save_npz
from ..untrusted import discard, parse_json, parse_npz, read_capped
from ..version import CACHE_VERSION
from .config import Point
from .experiment import Experiment, RunOutcome, column, summary_columns

ARRAYS = ("u_cmd", "u", "y", "y_ref", "psi", "slack_kpa", "solve_times_s")
SCALARS = ("param", "dt", "fisher", "disturbance", "disturbance_t", "theta")
#: Arrays that may hold NaN: the slack of a step whose solve failed is unknown.
MAY_BE_NAN = ("slack_kpa",)
#: Summary columns that are text.
TEXT_COLUMNS = ("run_id", "param", "disturbance", "error")
#: Summary columns that are a number, or the label asked for (``auto``, ``max_rmse=5``) when the point was refused.
LABEL_COLUMNS = ("q_I", "r")
#: Summary columns that must be finite numbers in the row of a point that ran.
FINITE_WHEN_RUN = ("q_R", "q_I", "r", "fisher", "fisher_benchmark", "fisher_gain_pct", "tracking_rmse_kpa",
                   "n_steps", "solve_ms_median", "solve_ms_p95", "solver_failures")


def max_json_bytes(n_steps: int) -> int:
    """Size cap of a point's JSON record: the row, the scalars and one status string per step."""
    return 2**20 + 1024 * n_steps


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and not math.isinf(value)


def check_row(row: Any, config: Point, n_steps: int | None) -> dict[str, object]:
    """The cached summary row of ``config``, checked: every column, the right types, the configuration's run id,
    parameter and weights, finite numbers if the point ran (``n_steps`` its length; None if it was refused)."""
    columns = summary_columns(config.cathode)
    if not isinstance(row, dict) or set(row) != set(columns):
        raise CacheEntryError(f"row does not have exactly the columns {', '.join(columns)}")
    for key in columns:
        value = row[key]
        if key in TEXT_COLUMNS and not isinstance(value, str):
            raise CacheEntryError(f"row.{key} is a {type(value).__name__}, not text")
        if key not in TEXT_COLUMNS and not (_number(value) or (key in LABEL_COLUMNS and isinstance(value, str))):
            raise CacheEntryError(f"row.{key} is not a number")
    c = config.controller
    expected = {"run_id": config.run_id(), "param": c.param, "q_R": c.q_R}
    if isinstance(c.q_I, float):  # a weight chosen by runs ({max_rmse: e}) is whatever the runs found
        expected["q_I"] = c.q_I
    for key, value in expected.items():
        if row[key] != value:
            raise CacheEntryError(f"row.{key} is not this point's ({value!r})")
    if n_steps is None:
        if not row["error"]:
            raise CacheEntryError("has no trajectories although its row has no error")
        return row
    if row["error"]:
        raise CacheEntryError("has trajectories although its row is an error")
    for key in (column(name, config.cathode) for name in FINITE_WHEN_RUN):
        if not _number(row[key]) or math.isnan(row[key]):
            raise CacheEntryError(f"row.{key} is not a finite number")
    if row["n_steps"] != n_steps:
        raise CacheEntryError(f"row.n_steps is {row['n_steps']} instead of the point's {n_steps}")
    return row


def _check_scalars(scalars: Any, config: Point, n_steps: int) -> dict[str, Any]:
    if not isinstance(scalars, dict) or set(scalars) != {*SCALARS, "status"}:
        raise CacheEntryError(f"result does not have exactly the fields {', '.join((*SCALARS, 'status'))}")
    if scalars["param"] != config.controller.param or not isinstance(scalars["disturbance"], str):
        raise CacheEntryError("result.param or result.disturbance is not this point's")
    theta = scalars["theta"] if isinstance(scalars["theta"], list) else [scalars["theta"]]  # one per parameter
    for key, value in (("dt", scalars["dt"]), ("fisher", scalars["fisher"]), *(("theta", v) for v in theta)):
        if not _number(value) or math.isnan(value):
            raise CacheEntryError(f"result.{key} is not a finite number")
    if scalars["dt"] <= 0 or not theta or (config.cathode and min(theta) <= 0) or scalars["fisher"] < 0:
        raise CacheEntryError("result.dt, result.theta or result.fisher is out of range")  # a user's may be < 0
    t = scalars["disturbance_t"]
    if t is not None and not (_number(t) and not math.isnan(t)):
        raise CacheEntryError("result.disturbance_t is neither null nor a finite number")
    status = scalars["status"]
    if not isinstance(status, list) or len(status) != n_steps or not all(isinstance(s, str) for s in status):
        raise CacheEntryError(f"result.status is not a list of {n_steps} strings")
    return scalars


def array_shapes(exp: Experiment) -> dict[str, tuple[int, ...]]:
    """The shapes of a point's cached arrays: (N,) each for one input and one output (the cathode), else (N, m)
    for the inputs, (N, p) for the outputs and (N, 1, p) for the output sensitivities (as the closed loop gives
    them)."""
    n, op = exp.n_steps, exp.model.operating_point()
    m, p = op.u0.size, op.y0.size
    inputs, outputs = ((n,) if m == 1 else (n, m)), ((n,) if p == 1 else (n, p))
    psi = (n,) if m == p == 1 else (n, 1, p)
    return {"u_cmd": inputs, "u": inputs, "y": outputs, "y_ref": outputs, "psi": psi, "slack_kpa": (n,),
            "solve_times_s": (n,), "benchmark_u": inputs}


def _check_arrays(arrays: dict[str, np.ndarray]) -> None:
    for name, values in arrays.items():
        finite = np.isfinite(values) | (np.isnan(values) if name in MAY_BE_NAN else False)
        if not finite.all():
            raise CacheEntryError(f"array {name} holds non-finite values")


@dataclass(frozen=True)
class PointCache:
    """The cache folder of one study (``results/<study>/cache``); ``root`` is the study folder, which every
    write stays inside (:func:`~doe_mpc_cvx.files.atomic_write`)."""

    folder: Path
    root: Path | None = None

    def _paths(self, config: Point) -> tuple[Path, Path]:
        digest = config.digest()
        return self.folder / f"{digest}.json", self.folder / f"{digest}.npz"

    def store(self, outcome: RunOutcome) -> None:
        """Write a finished point: its arrays (if it ran), then its JSON record."""
        meta_path, arrays_path = self._paths(outcome.config)
        record: dict[str, object] = {"cache_version": CACHE_VERSION, "row": outcome.row, "result": None}
        result = outcome.result
        if result is not None:
            arrays = {name: getattr(result, name) for name in ARRAYS} | {"benchmark_u": outcome.benchmark_u}
            save_npz(arrays_path, arrays, root=self.root)
            record["result"] = {name: getattr(result, name) for name in SCALARS} | {"status": list(result.status)}
        atomic_write(meta_path, lambda p: p.write_text(json.dumps(record, indent=1)), root=self.root)

    def load(self, config: Point) -> RunOutcome | None:
        """The cached outcome of a point, or None if it has not finished or its entry was discarded (malformed,
        truncated, too large, not a regular file, inconsistent: one :class:`~doe_mpc_cvx.errors.CacheEntryWarning`
        line, and the entry is removed so that the point is computed again)."""
        meta_path, arrays_path = self._paths(config)
        try:
            exp: Experiment | None = Experiment.from_config(config)
        except DoeMpcError:  # a point refused before its controller is built: only an error row can be cached
            exp = None
        n_steps = 0 if exp is None else exp.n_steps
        try:
            data = read_capped(meta_path, max_json_bytes(n_steps))
            if data is None:
                return None
            record = parse_json(data)
            if not isinstance(record, dict) or set(record) != {"cache_version", "row", "result"}:
                raise CacheEntryError("is not a record with exactly the keys cache_version, row and result")
            if record["cache_version"] != CACHE_VERSION:
                raise CacheEntryError(f"has cache_version {record['cache_version']!r}, not {CACHE_VERSION}")
            if record["result"] is None:
                return RunOutcome(config, check_row(record["row"], config, None), None, None)
            if exp is None:
                raise CacheEntryError("has trajectories although its configuration is refused")
            row = check_row(record["row"], config, n_steps)
            scalars = _check_scalars(record["result"], config, n_steps)
            shapes = array_shapes(exp)
            npz = read_capped(arrays_path, 2**16 + 2 * 8 * sum(math.prod(shape) for shape in shapes.values()))
            if npz is None:
                raise CacheEntryError(f"has no trajectories ({arrays_path.name} is missing)")
            arrays = parse_npz(npz, shapes)
            _check_arrays(arrays)
            result = ClosedLoopResult(
                **{name: arrays[name] for name in ARRAYS},
                **{name: scalars[name] for name in SCALARS},
                status=tuple(scalars["status"]),
                plant=exp.plant,
                limits=exp.limits,
            )
            if result.solver_failures != row["solver_failures"] or result.fisher != row["fisher"]:
                raise CacheEntryError("row.solver_failures or row.fisher disagrees with the trajectories")
        except CacheEntryError as exc:
            discard(meta_path, str(exc))
            if not arrays_path.is_dir():
                arrays_path.unlink(missing_ok=True)
            return None
        return RunOutcome(config, row, result, arrays["benchmark_u"])
