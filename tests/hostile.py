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
    record.pop(key)
    return record


def _row(record: dict, **values: object) -> dict:
    record["row"] |= values
    return record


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
        "tampered fisher": ("json", lambda p: _edit_json(p, lambda r: _row(r, fisher=r["row"]["fisher"] * 2))),
        "absolute run_id": ("json", lambda p: _edit_json(p, lambda r: _row(r, run_id=str(outside / "ESCAPED")))),
        "escaping run_id": ("json", lambda p: _edit_json(p, lambda r: _row(r, run_id="../../../../ESCAPED"))),
    }
