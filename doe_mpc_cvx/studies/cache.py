"""The cache of every study kind: one entry layout, read as untrusted input and bound to its key by a digest.

An entry is ``<stem>.json`` (a record of plain JSON: the entry format, its key, the digest of its content and the
kind's data) and, if it holds arrays, ``<stem>.npz`` (float64 arrays), both written atomically, the arrays first, so
an entry counts as finished exactly when its JSON file exists. ``stem`` is :func:`~doe_mpc_cvx.keys.digest` of the
key and :data:`ENTRY_FORMAT`, so a new format never reads an old layout (its files are simply not looked up). Every
kind uses :class:`EntryCache`: the doe points (:class:`PointCache` below, keyed by
:meth:`~doe_mpc_cvx.studies.config.RunConfig.digest`), a ``multi`` study as a whole, each Pareto point, and the
validation study's open-loop inputs, closed loops, ceilings, Monte Carlo chunks (:class:`MonteCarloCache`) and
summary.

Cache files are untrusted input (:mod:`~doe_mpc_cvx.untrusted`; docs/reliability.md). An entry is used only if
both files are regular files of bounded size, the record has exactly its fields and names the key it is looked up
for (a file copied or swapped from another entry names another), its arrays are float64 of the kind's shapes, the
digest of key, data and arrays' bytes is the recorded one (an edit by hand, however consistent, changes it), and
the kind's own checks pass. Anything else is one :class:`~doe_mpc_cvx.errors.CacheEntryWarning` line, and the
entry is removed (a folder in its place too) and computed again. File names and run ids always come from the
configuration, never from a cache file.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..control.closed_loop import ClosedLoopResult
from ..errors import CacheEntryError, CacheEntryWarning, DoeMpcError, OutputPathError
from ..files import atomic_write
from ..keys import array_digest, digest, model_fingerprint, plain
from ..untrusted import DEFAULT_MAX_BYTES, parse_json, parse_npz, read_capped
from .config import Point
from .experiment import TIMING_COLUMNS, Experiment, RunOutcome, column, summary_columns

if TYPE_CHECKING:
    from ..analysis.identify import MonteCarloChunk

#: The layout of an entry (bump it when the layout changes: entries of another format are never looked up).
ENTRY_FORMAT = 1
RECORD_FIELDS = {"format", "key", "digest", "data"}
#: Version of the numbers of the fits, in the keys of the Monte Carlo chunks and of the validation study's adaptive
#: closed loops (3: :data:`~doe_mpc_cvx.analysis.identify.FIT_TOLERANCE` and Levenberg-Marquardt).
FIT_VERSION = 3
#: The shapes of an entry's arrays, or how to get them from its data.
Shapes = Mapping[str, tuple[int, ...]] | Callable[[Any], Mapping[str, tuple[int, ...]]]


def content_digest(key: str, data: Any, arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 of an entry's key, data (JSON with sorted keys) and arrays (names, shapes, float64 bytes)."""
    h = hashlib.sha256(json.dumps({"format": ENTRY_FORMAT, "key": key, "data": data}, sort_keys=True).encode())
    for name in sorted(arrays):
        values = np.ascontiguousarray(arrays[name], dtype="<f8")
        h.update(json.dumps([name, list(values.shape)]).encode())
        h.update(values.tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class EntryCache:
    """Entries of one cache folder (module docstring); ``root`` is the study folder, which every write stays inside
    (:func:`~doe_mpc_cvx.files.atomic_write`)."""

    folder: Path
    root: Path | None = None

    def paths(self, key: str) -> tuple[Path, Path]:
        """The entry's record and arrays files."""
        stem = digest({"entry_format": ENTRY_FORMAT, "key": key})
        return self.folder / f"{stem}.json", self.folder / f"{stem}.npz"

    def store(self, key: str, data: Any, arrays: Mapping[str, np.ndarray] | None = None) -> None:
        """Write an entry: its arrays (float64), then its record with the digest of its content."""
        data = json.loads(json.dumps(plain(data)))  # as it is read back (tuples are lists)
        values = {name: np.ascontiguousarray(a, dtype=float) for name, a in (arrays or {}).items()}
        record_path, arrays_path = self.paths(key)
        if values:
            def write_npz(tmp: Path) -> None:
                with open(tmp, "wb") as f:  # np.savez(path) would append ".npz" to the temporary name
                    np.savez(f, **values)

            atomic_write(arrays_path, write_npz, root=self.root)
        record = {"format": ENTRY_FORMAT, "key": key, "digest": content_digest(key, data, values), "data": data}
        text = json.dumps(record)
        atomic_write(record_path, lambda p: p.write_text(text), root=self.root)

    def load(self, key: str, shapes: Shapes | None = None, *, max_bytes: int = DEFAULT_MAX_BYTES,
             check: Callable[[Any, dict[str, np.ndarray]], None] | None = None
             ) -> tuple[Any, dict[str, np.ndarray]] | None:
        """The data and arrays of the entry ``key``, or None if there is none or it was discarded (module
        docstring). ``shapes`` are those of its arrays (a function of its data where they depend on it; none: it
        holds none), ``max_bytes`` caps its record, and ``check(data, arrays)`` raises
        :class:`~doe_mpc_cvx.errors.CacheEntryError` for what the kind refuses."""
        record_path, arrays_path = self.paths(key)
        try:
            raw = read_capped(record_path, max_bytes)
            if raw is None:
                return None
            record = parse_json(raw)
            if not isinstance(record, dict) or set(record) != RECORD_FIELDS:
                raise CacheEntryError(f"is not a record with exactly the fields {', '.join(sorted(RECORD_FIELDS))}")
            if record["format"] != ENTRY_FORMAT or record["key"] != key:
                raise CacheEntryError("is another entry's record (copied or swapped): its key is not this one's")
            data = record["data"]
            wanted = dict((shapes(data) if callable(shapes) else shapes) or {})
            arrays: dict[str, np.ndarray] = {}
            if wanted:
                cap = 2**16 + sum(2**10 + 8 * math.prod(shape) for shape in wanted.values())
                npz = read_capped(arrays_path, cap)
                if npz is None:
                    raise CacheEntryError(f"has no arrays ({arrays_path.name} is missing)")
                arrays = parse_npz(npz, wanted)
            if record["digest"] != content_digest(key, data, arrays):
                raise CacheEntryError("does not match its digest: edited, or another entry's arrays")
            if check is not None:
                check(data, arrays)
        except CacheEntryError as exc:
            self.discard(key, str(exc))
            return None
        return data, arrays

    def discard(self, key: str, reason: str) -> None:
        """Warn once (:class:`~doe_mpc_cvx.errors.CacheEntryWarning`) that an entry is discarded and remove its
        files, a folder in their place too; one :class:`~doe_mpc_cvx.errors.OutputPathError` line if they cannot
        be removed."""
        record_path, arrays_path = self.paths(key)
        for path in (record_path, arrays_path):
            try:
                if path.is_dir() and not path.is_symlink():
                    shutil.rmtree(path)
                else:
                    path.unlink(missing_ok=True)
            except OSError as exc:
                raise OutputPathError(f"cache entry {path} {reason} and cannot be removed ({exc.strerror or exc}); "
                                      "remove it, or give --out a folder you can write to") from None
        warnings.warn(CacheEntryWarning(f"cache entry {record_path} {reason}: discarded, computing it again"),
                      stacklevel=3)


ARRAYS = ("u_cmd", "u", "y", "y_ref", "psi", "slack_kpa", "solve_times_s")
SCALARS = ("param", "dt", "fisher", "disturbance", "disturbance_t", "theta")
#: Arrays that may hold NaN: the slack of a step whose solve failed is unknown.
MAY_BE_NAN = ("slack_kpa",)
#: Summary columns that are text.
TEXT_COLUMNS = ("run_id", "param", "disturbance", "error", "warning")
#: Summary columns that are a number, or the label asked for (``auto``, ``max_rmse=5``) when the point was refused.
LABEL_COLUMNS = ("q_I", "r")
#: Summary columns that must be finite numbers in the row of a point that ran.
FINITE_WHEN_RUN = ("q_R", "q_I", "r", "fisher", "fisher_benchmark", "fisher_gain_pct", "tracking_rmse_kpa",
                   "n_steps", *TIMING_COLUMNS, "solver_failures")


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
    """The doe points of one study (``results/<study>/cache``), each an :class:`EntryCache` entry keyed by its
    configuration's digest: ``{row, result}`` (the summary row; the scalars and step statuses, None for a refused
    point) and the trajectories."""

    entries: EntryCache

    def store(self, outcome: RunOutcome) -> None:
        """Write a finished point: its arrays (if it ran), then its record."""
        result, arrays = outcome.result, None
        scalars = None
        if result is not None:
            arrays = {name: getattr(result, name) for name in ARRAYS} | {"benchmark_u": outcome.benchmark_u}
            scalars = {name: getattr(result, name) for name in SCALARS} | {"status": list(result.status)}
        self.entries.store(outcome.config.digest(), {"row": outcome.row, "result": scalars}, arrays)

    def load(self, config: Point) -> RunOutcome | None:
        """The cached outcome of a point, or None if it has not finished or its entry was discarded
        (:meth:`EntryCache.load` and the point's checks: its row, scalars and arrays)."""
        try:
            exp: Experiment | None = Experiment.from_config(config)
        except DoeMpcError:  # a point refused before its controller is built: only an error row can be cached
            exp = None
        n_steps = 0 if exp is None else exp.n_steps

        def shapes(data: Any) -> dict[str, tuple[int, ...]]:
            ran = isinstance(data, dict) and data.get("result") is not None
            return array_shapes(exp) if ran and exp is not None else {}

        def check(data: Any, arrays: dict[str, np.ndarray]) -> None:
            if not isinstance(data, dict) or set(data) != {"row", "result"}:
                raise CacheEntryError("does not hold exactly a row and a result")
            if data["result"] is None:
                check_row(data["row"], config, None)
                return
            if exp is None:
                raise CacheEntryError("has trajectories although its configuration is refused")
            row = check_row(data["row"], config, n_steps)
            _check_scalars(data["result"], config, n_steps)
            _check_arrays(arrays)
            result = _result(exp, data["result"], arrays)
            if result.solver_failures != row["solver_failures"] or result.fisher != row["fisher"]:
                raise CacheEntryError("row.solver_failures or row.fisher disagrees with the trajectories")

        # the record's size cap: the row, the scalars and one status string per step
        found = self.entries.load(config.digest(), shapes, max_bytes=2**20 + 1024 * n_steps, check=check)
        if found is None:
            return None
        data, arrays = found
        if data["result"] is None or exp is None:
            return RunOutcome(config, data["row"], None, None)
        return RunOutcome(config, data["row"], _result(exp, data["result"], arrays), arrays["benchmark_u"])


def _result(exp: Experiment, scalars: dict[str, Any], arrays: dict[str, np.ndarray]) -> ClosedLoopResult:
    return ClosedLoopResult(**{name: arrays[name] for name in ARRAYS}, **{name: scalars[name] for name in SCALARS},
                            status=tuple(scalars["status"]), plant=exp.plant, limits=exp.limits)


@dataclass(frozen=True)
class MonteCarloCache:
    """The finished Monte Carlo chunks of a study (an :class:`~doe_mpc_cvx.analysis.identify.ChunkStore`), each an
    :class:`EntryCache` entry of its fits' rows, estimates then standard errors, keyed by everything they depend on:
    :data:`FIT_VERSION`, the plant by its numbers (the same in every process), ``source`` (the digest of a registered
    model's code) and the chunk's settings and realisations. A chunk read is used only if each row is a failed fit
    (all NaN) or positive finite estimates with positive (possibly inf) standard errors."""

    entries: EntryCache
    source: str | None = None

    def key(self, chunk: MonteCarloChunk) -> str:
        key = digest({"version": FIT_VERSION, "plant": model_fingerprint(chunk.plant), "source": self.source,
                      "params": list(chunk.params), "sigma": chunk.sigma, "seed": chunk.seed,
                      "guess_spread": chunk.guess_spread, "dt": chunk.dt, "u": array_digest(chunk.u)})
        return f"{key}_{chunk.start:06d}_{chunk.stop:06d}"

    def load(self, chunk: MonteCarloChunk) -> np.ndarray | None:
        found = self.entries.load(self.key(chunk), {"values": (chunk.stop - chunk.start, 2 * len(chunk.params))},
                                  check=_check_chunk)
        return None if found is None else found[1]["values"]

    def store(self, chunk: MonteCarloChunk, values: np.ndarray) -> None:
        self.entries.store(self.key(chunk), {}, {"values": values})


def _check_chunk(_: object, arrays: dict[str, np.ndarray]) -> None:
    values = arrays["values"]
    estimates, errors = np.split(values[~np.isnan(values).all(axis=1)], 2, axis=1)
    if not (np.isfinite(estimates).all() and (estimates > 0).all() and (errors > 0).all()):
        raise CacheEntryError("holds estimates that are neither positive nor a failed fit (a row of NaN), or "
                              "standard errors that are not positive")
