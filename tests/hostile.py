"""Helpers of the file-safety tests: what a finished point looks like on disk, and ways to damage a cache entry."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np


def finished_points(cache: Path) -> list[Path]:
    """Cached points: JSON records in place. A record being written is a hidden ``.<name>.*.tmp`` file, which this
    glob must not count (pathlib's ``*.json`` matches hidden files)."""
    return [p for p in cache.glob("*.json") if not p.name.startswith(".")]


def _edit_json(path: Path, edit: Callable[[dict], object]) -> None:
    record = json.loads(path.read_text())
    path.write_text(json.dumps(edit(record)))


def _drop(record: dict, key: str) -> dict:
    record["data"].pop(key)
    return record


def _row(record: dict, **values: object) -> dict:
    record["data"]["row"] |= values
    return record


def scaled(value: object, factor: float = 1.5) -> object:
    """Every number in ``value`` (mappings and lists) times ``factor``: a forgery consistent within itself."""
    if isinstance(value, dict):
        return {k: scaled(v, factor) for k, v in value.items()}
    if isinstance(value, list):
        return [scaled(v, factor) for v in value]
    if isinstance(value, int | float) and not isinstance(value, bool):
        return value * factor
    return value


def forge(record_path: Path, factor: float = 1.5) -> None:
    """A cache entry with every number of its data and arrays times ``factor``, its digest left as it was."""
    _edit_json(record_path, lambda r: r | {"data": scaled(r["data"], factor)})
    arrays = record_path.with_suffix(".npz")
    if arrays.exists():
        _rewrite_npz(arrays, lambda a: {k: v * factor for k, v in a.items()})


def swap(first: Path, second: Path) -> None:
    """Swap two cache entries' files (the record and, where there are any, the arrays)."""
    for a, b in ((first, second), (first.with_suffix(".npz"), second.with_suffix(".npz"))):
        if a.exists() and b.exists():
            tmp = a.with_name("swap.tmp")
            a.rename(tmp)
            b.rename(a)
            tmp.rename(b)


def _copy_other(path: Path) -> None:
    """The entry's files replaced by copies of another entry's in the same folder."""
    other = next(q for q in sorted(path.parent.glob("*.json")) if q != path)
    for suffix in (".json", ".npz"):
        if other.with_suffix(suffix).exists():
            path.with_suffix(suffix).write_bytes(other.with_suffix(suffix).read_bytes())


def _folder(path: Path) -> None:
    path.unlink()
    (path / "inside").mkdir(parents=True)


def _rewrite_npz(path: Path, change: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]]) -> None:
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files}
    with open(path, "wb") as f:
        np.savez(f, **change(arrays))


def _replace_by(path: Path, make: Callable[[Path], None]) -> None:
    path.unlink()
    make(path)


#: name -> (which file of the entry, how it is damaged); ``outside`` is a folder nothing may be written into.
def cache_damages(outside: Path) -> dict[str, tuple[str, Callable[[Path], None]]]:
    return {
        "binary json": ("json", lambda p: p.write_bytes(bytes(range(256)) * 4)),
        "truncated npz": ("npz", lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])),
        "json []": ("json", lambda p: p.write_text("[]")),
        "missing result": ("json", lambda p: _edit_json(p, lambda r: _drop(r, "result"))),
        "wrong-length arrays": ("npz", lambda p: _rewrite_npz(p, lambda a: {k: v[:-1] for k, v in a.items()})),
        "nan in u": ("npz", lambda p: _rewrite_npz(p, lambda a: a | {"u": np.full_like(a["u"], np.nan)})),
        "pickled object array": ("npz", lambda p: _rewrite_npz(
            p, lambda a: a | {"u": np.array([object()] * a["u"].size, dtype=object)})),
        "symlink to /dev/zero": ("json", lambda p: _replace_by(p, lambda q: q.symlink_to("/dev/zero"))),
        "npz symlink to /dev/zero": ("npz", lambda p: _replace_by(p, lambda q: q.symlink_to("/dev/zero"))),
        "fifo": ("json", lambda p: _replace_by(p, lambda q: os.mkfifo(q))),
        "too large": ("json", lambda p: p.write_text(p.read_text() + " " * (3 * 2**20))),
        "tampered fisher": ("json", lambda p: _edit_json(p, lambda r: _row(r, fisher=r["data"]["row"]["fisher"] * 2))),
        "absolute run_id": ("json", lambda p: _edit_json(p, lambda r: _row(r, run_id=str(outside / "ESCAPED")))),
        "escaping run_id": ("json", lambda p: _edit_json(p, lambda r: _row(r, run_id="../../../../ESCAPED"))),
        "every number x1.5": ("json", forge),
        "copied from another entry": ("json", _copy_other),
        "folder in place of the record": ("json", _folder),
        "folder in place of the arrays": ("npz", _folder),
    }
