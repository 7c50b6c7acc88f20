"""Reading cache files as untrusted input: capped reads of regular files, strict JSON and ``.npy``/``.npz`` parsing.

A cache file may have been truncated by a crash, edited by hand, replaced by a symbolic link to ``/dev/zero`` or a
FIFO, or written by another version. Nothing read here is trusted:

* :func:`read_capped` opens without following a final symbolic link and without blocking, accepts only a regular
  file, and reads at most ``max_bytes`` (a larger file is refused before it is read);
* :func:`parse_json` and :func:`parse_npz` turn the bytes into plain values, refusing anything but UTF-8 JSON and
  float64 arrays of the expected shape (array headers are checked before any data is allocated; no pickled
  objects, ``allow_pickle`` is never enabled).

Every failure is a :class:`~doe_mpc_cvx.errors.CacheEntryError` whose message says what is wrong; the cache
(:class:`~doe_mpc_cvx.studies.cache.EntryCache`) then discards the entry with one warning line and computes it
again.
"""

from __future__ import annotations

import io
import json
import os
import stat
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from .errors import CacheEntryError

_FLAGS = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
#: Size cap of a cache file whose expected size is not known from its configuration.
DEFAULT_MAX_BYTES = 64 * 2**20


def read_capped(path: Path, max_bytes: int = DEFAULT_MAX_BYTES) -> bytes | None:
    """The bytes of the regular file ``path`` (at most ``max_bytes``), or None if there is no such file.

    Raises
    ------
    CacheEntryError
        ``path`` is a symbolic link, a FIFO, a device or a folder, is larger than ``max_bytes`` or cannot be read.
    """
    try:
        fd = os.open(path, _FLAGS)
    except FileNotFoundError:
        return None
    except OSError as exc:
        if os.path.islink(path):
            raise CacheEntryError("is a symbolic link, not a file the cache wrote") from None
        raise CacheEntryError(f"cannot be opened ({exc.strerror or type(exc).__name__})") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise CacheEntryError("is not a regular file")
        if info.st_size > max_bytes:
            raise CacheEntryError(f"has {info.st_size} bytes, more than the {max_bytes} an entry can have")
        data = read_at_most(fd, max_bytes)
        if len(data) > max_bytes:
            raise CacheEntryError(f"grew beyond the {max_bytes} bytes an entry can have while it was read")
        return data
    except OSError as exc:
        raise CacheEntryError(f"cannot be read ({exc.strerror or type(exc).__name__})") from None
    finally:
        os.close(fd)


def read_at_most(fd: int, limit: int) -> bytes:
    """At most ``limit + 1`` bytes of an open file (one more than ``limit`` tells that it is larger)."""
    chunks, size = [], 0
    while size <= limit and (chunk := os.read(fd, min(2**20, limit + 1 - size))):
        chunks.append(chunk)
        size += len(chunk)
    return b"".join(chunks)


def parse_json(data: bytes) -> Any:
    """The JSON value of UTF-8 ``data`` (``NaN`` is accepted, as :func:`json.dumps` writes it)."""
    try:
        return json.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise CacheEntryError("is not UTF-8 text (binary or corrupted)") from None
    except (ValueError, RecursionError) as exc:  # JSONDecodeError is a ValueError; so is a 5000-digit integer
        raise CacheEntryError(f"is not valid JSON ({type(exc).__name__})") from None


def _read_npy(f: IO[bytes], shape: tuple[int, ...], name: str) -> np.ndarray:
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            found, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            found, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise CacheEntryError(f"array {name}: unsupported .npy format version {version}")
    except (ValueError, EOFError, OSError, SyntaxError, TypeError, zipfile.BadZipFile) as exc:
        raise CacheEntryError(f"array {name}: not a valid .npy array ({type(exc).__name__})") from None
    if dtype != np.dtype("<f8"):
        raise CacheEntryError(f"array {name}: dtype {dtype} instead of float64")
    if tuple(found) != tuple(shape):
        raise CacheEntryError(f"array {name}: shape {tuple(found)} instead of {tuple(shape)}")
    count = int(np.prod(shape, dtype=np.int64))
    try:
        raw = f.read(8 * count)
    except (OSError, EOFError, zipfile.BadZipFile) as exc:
        raise CacheEntryError(f"array {name}: data cannot be read ({type(exc).__name__})") from None
    if len(raw) != 8 * count:
        raise CacheEntryError(f"array {name}: truncated ({len(raw)} of {8 * count} data bytes)")
    return np.frombuffer(raw, dtype="<f8").reshape(shape, order="F" if fortran else "C").copy()


def parse_npz(data: bytes, shapes: Mapping[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    """The arrays of ``.npz`` bytes: exactly the names of ``shapes``, each float64 of its shape."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise CacheEntryError(f"is not a valid .npz archive ({type(exc).__name__}: truncated or corrupted)") from None
    with archive:
        members = {info.filename: info for info in archive.infolist()}
        expected = {f"{name}.npy" for name in shapes}
        if set(members) != expected:
            raise CacheEntryError(f"holds arrays {sorted(members)} instead of {sorted(expected)}")
        out = {}
        for name, shape in shapes.items():
            info = members[f"{name}.npy"]
            if info.file_size > 1024 + 8 * int(np.prod(shape, dtype=np.int64)):
                raise CacheEntryError(f"array {name}: {info.file_size} bytes, too large for shape {shape}")
            try:
                with archive.open(info) as f:
                    out[name] = _read_npy(f, shape, name)
            except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError, RuntimeError) as exc:
                if isinstance(exc, CacheEntryError):
                    raise
                raise CacheEntryError(f"array {name}: cannot be read ({type(exc).__name__})") from None
    return out
