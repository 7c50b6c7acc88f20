"""Writing a study's files: atomically, inside its folder, with the user's umask, and no leftovers.

Every file of a study is written by :func:`atomic_write`: to a hidden temporary file beside its target, then
renamed into place, so a reader (or a rerun after a kill) sees either the old file or the new one, never half of
one. The rules a bench operator can rely on (docs/reliability.md):

* **Inside the study folder.** Given ``root`` (the study folder ``<--out>/<study>/``), a write refuses a target
  outside it and never goes through a folder that is a symbolic link (an
  :class:`~doe_mpc_cvx.errors.OutputPathError` naming it, before anything runs, :func:`prepare_study_folder`, and
  again at write time); a *file* that is a link is replaced (a rename replaces the link, never its target).
  ``--out`` itself may be a link. :func:`check_study_name` refuses a name that could place results outside it.
* **Permissions.** Files are created ``0o666 & ~umask``, as any program's, not :func:`tempfile.mkstemp`'s ``0o600``.
* **No leftovers.** Temporary files are named ``.<name>.<host>-<pid>-<random>.tmp``, so no glob of finished files
  (``*.json``, ``*.csv``) matches them; :func:`prepare_study_folder` removes those of this host whose process no
  longer runs (a write killed by SIGKILL or a power loss; a concurrent run's files are left alone).
* **Unchanged tables stay untouched.** :func:`write_if_changed` leaves a ``.csv`` file alone when the new table
  differs from it only by round-off (:data:`ROUND_OFF_RTOL`): a rerun on another machine's BLAS changes no
  committed table, so a changed file means a changed result.

The checks are made by path, just before each write: they keep mistakes, stale links and hostile cache contents
from sending files elsewhere, not another local user who swaps a folder for a link while the write runs.
"""

from __future__ import annotations

import csv
import hashlib
import math
import os
import re
import secrets
import socket
import stat
from collections.abc import Callable
from pathlib import Path

from .errors import OutputPathError

#: Relative difference up to which two numbers of a result table are round-off (:func:`write_if_changed`): far above
#: what another machine's BLAS or summation order changes (about 1e-12), far below any figure a study reports.
ROUND_OFF_RTOL = 1e-9

#: Host tag of temporary file names: a leftover is removed only by a run on the host that wrote it.
HOST_TAG = hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]
_TEMP_NAME = re.compile(r"^\.(?P<name>.+)\.(?P<host>[0-9a-f]{8})-(?P<pid>\d+)-[0-9a-f]{8}\.tmp$")
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)


def check_study_name(name: str) -> str:
    """``name`` if it is a plain folder name (not empty, ``.`` or ``..``, no path separator or NUL), else raise
    :class:`~doe_mpc_cvx.errors.OutputPathError`."""
    if name in {"", ".", ".."} or any(sep in name for sep in "/\\\0") or Path(name).name != name:
        raise OutputPathError(f"study = {name!r}: not a plain folder name, so its results could land outside the "
                              "results folder; use letters, digits, _ . - (not '.' or '..')")
    return name


def prepare_out_root(out_root: Path | str) -> Path:
    """Create the results root (``--out``) if needed; one-line :class:`~doe_mpc_cvx.errors.OutputPathError` if it
    is a file or cannot be created."""
    out_root = Path(out_root)
    if out_root.exists() and not out_root.is_dir():
        raise OutputPathError(f"--out {out_root}: is a file, not a folder; give the folder the results go to")
    try:
        out_root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(f"--out {out_root}: the folder cannot be created ({exc.strerror or exc}); give a "
                              "folder you can write to") from None
    return out_root


def _refuse_link(path: Path, root: Path) -> None:
    raise OutputPathError(f"{path} is a symbolic link (to {os.readlink(path)}); study results are only written "
                          f"inside {root}, never through a link: remove the link (to keep results on another "
                          "disk, give that disk's folder as --out)")


def _real_folder(path: Path, root: Path) -> None:
    """Create ``path`` if missing; refuse it if it is a symbolic link or not a folder."""
    try:
        os.mkdir(path)
    except FileExistsError:
        pass
    except OSError as exc:
        raise OutputPathError(f"{path}: the folder cannot be created ({exc.strerror or exc})") from None
    mode = os.lstat(path).st_mode
    if stat.S_ISLNK(mode):
        _refuse_link(path, root)
    if not stat.S_ISDIR(mode):
        raise OutputPathError(f"{path} is not a folder; remove it so that the study can write its results")


def ensure_folder(folder: Path, root: Path) -> Path:
    """Create ``folder`` inside ``root`` one level at a time, never through a symbolic link (module docstring)."""
    parts = folder.relative_to(root).parts if folder != root else ()
    if ".." in parts:
        raise OutputPathError(f"{folder} is outside the study folder {root}")
    if not root.is_dir() or root.is_symlink():
        prepare_out_root(root.parent)
        _real_folder(root, root)
    current = root
    for part in parts:
        current = current / part
        _real_folder(current, root)
    return folder


def _inside(path: Path, root: Path) -> Path:
    try:
        path.relative_to(root)
    except ValueError:
        raise OutputPathError(f"{path} is outside the study folder {root}") from None
    if path.name in {"", ".", ".."}:
        raise OutputPathError(f"{path} is not a file name inside the study folder {root}")
    return ensure_folder(path.parent, root)


def _create_temp(folder: Path, name: str) -> Path:
    """A new empty temporary file beside ``folder / name``, created with ``0o666 & ~umask``."""
    while True:
        tmp = folder / f".{name}.{HOST_TAG}-{os.getpid()}-{secrets.token_hex(4)}.tmp"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW, 0o666))
        except FileExistsError:
            continue
        return tmp


def atomic_write(path: Path, write: Callable[[Path], None], *, root: Path | None = None) -> None:
    """Write through ``write(tmp)`` to a temporary file beside ``path``, then rename it into place.

    Parameters
    ----------
    path
        The file to write (a symbolic link there is replaced, its target untouched).
    write
        Writes the content to the path it is given, which exists, is empty and ends in ``.tmp`` (numpy's
        ``np.save(path)`` would append ``.npy``: write to an open file instead).
    root
        The study folder: ``path`` must lie inside it and no folder on the way may be a symbolic link
        (:class:`~doe_mpc_cvx.errors.OutputPathError`). Without it, missing parent folders are created as usual.
    """
    path = Path(path)
    if root is None:
        path.parent.mkdir(parents=True, exist_ok=True)
    else:
        _inside(path, Path(root))
    tmp: Path | None = None
    try:
        tmp = _create_temp(path.parent, path.name)
        write(tmp)
        os.replace(tmp, path)
    except OSError as exc:  # named by its target, not by the temporary file (a read-only folder, a full disk)
        raise OSError(exc.errno, exc.strerror or type(exc).__name__, str(path)) from None
    finally:
        if tmp is not None and os.path.lexists(tmp):
            os.unlink(tmp)


def write_if_changed(path: Path, text: str, *, root: Path | None = None) -> bool:
    """:func:`atomic_write` of ``text`` (UTF-8) unless ``path`` is a regular file that holds it already (a ``.csv``
    table: up to round-off, :func:`same_table`), so that a rerun that changes nothing writes nothing (and runs in a
    read-only results folder); whether it wrote."""
    data = text.encode()
    try:
        info = os.lstat(path)
        if stat.S_ISREG(info.st_mode):
            old = Path(path).read_bytes()
            if old == data or (Path(path).suffix == ".csv" and same_table(old.decode(errors="replace"), text)):
                return False
    except OSError:
        pass
    atomic_write(path, lambda p: p.write_bytes(data), root=root)
    return True


def same_table(old: str, new: str) -> bool:
    """Whether two CSV texts hold the same table: the same lines and cells, numbers equal within
    :data:`ROUND_OFF_RTOL` relative (NaN equal to NaN), every other cell identical."""
    old_rows, new_rows = old.splitlines(), new.splitlines()
    if len(old_rows) != len(new_rows):
        return False
    for old_row, new_row in zip(old_rows, new_rows, strict=True):
        if old_row == new_row:
            continue
        old_cells, new_cells = next(csv.reader([old_row])), next(csv.reader([new_row]))
        if len(old_cells) != len(new_cells):
            return False
        for a, b in zip(old_cells, new_cells, strict=True):
            if a != b and not _same_number(a, b):
                return False
    return True


def _same_number(a: str, b: str) -> bool:
    try:
        x, y = float(a), float(b)
    except ValueError:
        return False
    if math.isnan(x) or math.isnan(y):
        return math.isnan(x) and math.isnan(y)
    return math.isclose(x, y, rel_tol=ROUND_OFF_RTOL, abs_tol=0.0)


def is_leftover(name: str) -> bool:
    """Whether a file name is a temporary file of an interrupted write that no running process still owns."""
    match = _TEMP_NAME.match(name)
    if match is None or match["host"] != HOST_TAG:
        return False
    try:
        os.kill(int(match["pid"]), 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # another user's process
        pass
    return False


def prepare_study_folder(out_root: Path | str, name: str) -> Path:
    """The study folder ``<out_root>/<name>``, created and checked before a study runs (module docstring).

    Refuses (:class:`~doe_mpc_cvx.errors.OutputPathError`, one line) a study name that is not a plain folder name,
    an ``out_root`` that is a file or cannot be created, and a study folder that is, or contains, a symbolic link
    to a folder; removes the temporary files that interrupted runs left in it (:func:`is_leftover`).
    """
    check_study_name(name)
    folder = prepare_out_root(out_root) / name
    _real_folder(folder, folder)
    for dirpath, dirnames, filenames in os.walk(folder):
        here = Path(dirpath)
        for sub in dirnames:
            if (here / sub).is_symlink():
                _refuse_link(here / sub, folder)
        for file in filenames:
            if is_leftover(file) and not (here / file).is_dir():
                (here / file).unlink(missing_ok=True)
    return folder
