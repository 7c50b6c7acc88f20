"""Reading study files, and the files they name, as untrusted input.

A study file is read only if it is a regular file (a FIFO, a device such as ``/dev/zero``, a directory or a
symlink to one of them is refused before reading) of at most :data:`MAX_STUDY_BYTES`, in UTF-8. Its YAML is parsed
by :class:`StudyLoader`, a ``yaml.SafeLoader`` (no Python objects) that also refuses anchors and aliases (so no
"billion laughs" expansion), duplicate keys at any level, keys that are not text, nesting deeper than
:data:`MAX_DEPTH` and more than :data:`MAX_NODES` values (the caps bound the parse time). Unquoted numbers in
exponent notation without a dot (``1e5``, ``1e-3``) are numbers, as in YAML 1.2 (PyYAML alone reads them as
text). Every refusal is one
:class:`~doe_mpc_cvx.errors.ConfigError` line naming the file, where in it, and what to change.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path
from typing import Any

import yaml

from ..errors import ConfigError
from ..untrusted import read_at_most

#: Largest study file read (bytes); the shipped ones are about 2 kB.
MAX_STUDY_BYTES = 256_000
#: Deepest nesting of mappings and lists in a study file (the schema needs 5 levels).
MAX_DEPTH = 32
#: Most values (mapping keys and values, list items) in a study file; the shipped ones have about 150.
MAX_NODES = 10_000


def read_capped(path: Path, limit: int, what: str) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes; anything else is a one-line :class:`ConfigError`.

    The file is opened without blocking and checked on the open descriptor, so a FIFO cannot hang the reader and
    a symlink to a device (``/dev/zero``) is refused before a byte is read.

    Parameters
    ----------
    path
        The file to read (symlinks are followed, and judged by their target).
    limit
        Largest size accepted, in bytes.
    what
        What the file should be, for the message (``a study YAML file``).
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file; give the path of {what}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be opened ({exc.strerror}); give the path of {what}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = "a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else (
                "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "not a regular file")
            raise ConfigError(f"{path}: is {kind}, not a regular file; give the path of {what}")
        data = read_at_most(fd, limit)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be read ({exc.strerror}); give the path of {what}") from None
    finally:
        os.close(fd)
    if len(data) > limit:
        raise ConfigError(f"{path}: larger than {limit:,} bytes; give {what} of at most that size")
    return data


class StudyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` for untrusted study files (see the module docstring for what it refuses)."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0
        self._nodes = 0

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node | None:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise _refusal(event.start_mark, f"alias *{event.anchor} refused: YAML anchors and aliases are not "
                           "supported in study files; write the values out")
        event = self.peek_event()
        if getattr(event, "anchor", None) is not None:
            raise _refusal(event.start_mark, f"anchor &{event.anchor} refused: YAML anchors and aliases are not "
                           "supported in study files; write the values out")
        self._depth += 1
        self._nodes += 1
        if self._nodes > MAX_NODES:
            raise _refusal(event.start_mark, f"more than {MAX_NODES:,} values; a study file needs a few hundred "
                           "(a long reference profile belongs in a CSV file: reference: {path: ...})")
        try:
            if self._depth > MAX_DEPTH:
                raise _refusal(event.start_mark, f"nested deeper than {MAX_DEPTH} levels; a study file needs at "
                               "most 5")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


class _Refused(yaml.MarkedYAMLError):
    """Valid YAML that a study file may not contain (alias, duplicate key, deep nesting)."""


def _refusal(mark: yaml.Mark | None, problem: str) -> _Refused:
    return _Refused(problem=problem, problem_mark=mark)


#: Numbers as YAML 1.2's core schema reads them, not PyYAML's YAML 1.1: ``1e5`` and ``2.5e4`` are floats (1.1 reads
#: them as text), while ``1:40`` (1.1: sexagesimal 100), ``1_00`` (1.1: 100) and ``0b11`` are text, ``017`` is 17
#: (1.1: octal 15), and octal is spelled ``0o17``.
YAML12_INT = re.compile(r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$")
YAML12_FLOAT = re.compile(r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?|[-+]?\.(?:inf|Inf|INF)"
                          r"|\.(?:nan|NaN|NAN))$")
_INT, _FLOAT = "tag:yaml.org,2002:int", "tag:yaml.org,2002:float"
StudyLoader.yaml_implicit_resolvers = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag not in (_INT, _FLOAT)]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}
StudyLoader.add_implicit_resolver(_INT, YAML12_INT, list("-+0123456789"))
StudyLoader.add_implicit_resolver(_FLOAT, YAML12_FLOAT, list("-+0123456789."))


def _construct_int(loader: StudyLoader, node: yaml.ScalarNode) -> int:
    """A YAML 1.2 integer: decimal (leading zeros allowed), ``0o`` octal or ``0x`` hexadecimal."""
    text = loader.construct_scalar(node)
    return int(text, 0) if text[:2] in ("0o", "0x") else int(text, 10)


StudyLoader.add_constructor(_INT, _construct_int)


def _key_path(parent: str, key: object) -> str:
    return f"{parent}.{key}" if parent else str(key)


def _check_keys(root: yaml.Node, loader: StudyLoader) -> None:
    """Refuse duplicate and non-text mapping keys anywhere in the document, naming the key path."""
    pending: list[tuple[yaml.Node, str]] = [(root, "")]
    while pending:
        node, where = pending.pop()
        if isinstance(node, yaml.SequenceNode):
            pending.extend((child, f"{where}[{i}]") for i, child in enumerate(node.value))
        elif isinstance(node, yaml.MappingNode):
            seen: set[str] = set()
            for key_node, value_node in node.value:
                key = loader.construct_object(key_node, deep=True) if isinstance(key_node, yaml.ScalarNode) else None
                if not isinstance(key, str):
                    raise _refusal(key_node.start_mark, f"{_key_path(where, '') or '(top level)'}: key "
                                   f"{_short(key_node)} is not a name; keys must be text")
                if key in seen:
                    raise _refusal(key_node.start_mark, f"{_key_path(where, key)}: duplicate key; give each key "
                                   "once")
                seen.add(key)
                pending.append((value_node, _key_path(where, key)))


def _short(node: yaml.Node) -> str:
    value = node.value if isinstance(node, yaml.ScalarNode) else f"<{node.id}>"
    return repr(value) if len(str(value)) <= 40 else f"{str(value)[:40]!r}..."


def parse_yaml(text: str, path: Path) -> Any:
    """Parse one YAML document with :class:`StudyLoader`; a refusal or syntax error is one :class:`ConfigError`."""
    loader = None
    try:
        loader = StudyLoader(text)  # it checks that every character is printable
        node = loader.get_single_node()
        if node is None:
            return None
        _check_keys(node, loader)
        return loader.construct_document(node)
    except yaml.YAMLError as exc:  # scanner, parser (syntax) or constructor (tag) errors, and the refusals
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        if not isinstance(exc, yaml.scanner.ScannerError | yaml.parser.ParserError):
            hint = "" if isinstance(exc, _Refused) else "; study files hold plain mappings, lists, numbers and text"
            raise ConfigError(f"{path}: {where or 'YAML'}: {problem}{hint}") from None
        raise ConfigError(f"{path}: YAML syntax error{' at ' + where if where else ''}: {problem}") from None
    except (ValueError, OverflowError) as exc:  # int('9' * 5000), an impossible date 2023-02-30
        reason = "an integer of more than 4300 digits" if "digits" in str(exc) else str(exc).splitlines()[0][:60]
        raise ConfigError(f"{path}: a YAML value cannot be read ({reason}); write plain numbers and text") from None
    finally:
        if loader is not None:
            loader.dispose()


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a study file into a mapping; raise :class:`ConfigError` (one line) if it is unreadable or not YAML."""
    path = Path(path)
    data = read_capped(path, MAX_STUDY_BYTES, "a study YAML file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}); save the study file as UTF-8") from None
    raw = parse_yaml(text, path)
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: the file must be a mapping with at least the key 'study'")
    return raw
