"""The model kinds study files name (``model: {kind: name, values: {...}}``): built in, registered, or installed.

A kind is a *factory*: a function of keyword parameter values returning a model (a
:class:`~doe_mpc_cvx.models.greybox.GreyBoxModel` whose ``ModelInfo`` carries names, units, limits and sample
time, or the :class:`~doe_mpc_cvx.models.CathodeModel`). :func:`register_model` adds one::

    @dmc.register_model("heater")
    def heater(tau=60.0, gain=0.5):
        return dmc.GreyBoxModel.linear(...)

The kinds come from three places: the built-in ``cathode`` and ``quadtank``; Python files or modules loaded by
:func:`load_models` (what ``doe-mpc run|validate|show --models PATH.py`` does: the person running the command
names the code, a study file never does); and installed packages, through the entry-point group
:data:`ENTRY_POINT_GROUP` (loaded when a name is first looked up that is not known otherwise). Every loaded file is
recorded with its text, so worker processes (:mod:`~doe_mpc_cvx.workers`, the Dask executor) load the same code
before they build a model, and :func:`model_source_digest` puts that text's digest in the cache keys: editing the
model file invalidates the points computed with it. Every mistake is one :class:`~doe_mpc_cvx.errors.ConfigError`
line.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import inspect
import re
import sys
import traceback
import types
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from ..errors import ConfigError
from ..workers import add_worker_setup
from .cathode import CathodeModel
from .quadtank import NOMINAL as QUADTANK_NOMINAL
from .quadtank import quadruple_tank

#: The entry-point group through which an installed package registers model kinds (``name = "pkg.mod:factory"``;
#: the object may also be a module whose import registers its kinds with :func:`register_model`).
ENTRY_POINT_GROUP = "doe_mpc_cvx.models"
#: The kinds that are part of the package (their cache keys carry no source digest).
BUILT_IN = ("cathode", "quadtank")

Factory = Callable[..., Any]
F = TypeVar("F", bound=Factory)

_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_.-]{0,63}$")
_FACTORIES: dict[str, Factory] = {}
_SOURCES: dict[str, str | None] = {}  # kind -> sha256 of the code that registered it (None: built in)
_LOADED: dict[str, str] = {}  # --models file (resolved path) -> sha256 of the text it executed
_LOADING: list[str] = []  # digest of the file being executed by load_models (its registrations carry it)
_ENTRY_POINTS_LOADED = False


def register_model(name: str) -> Callable[[F], F]:
    """Decorator: register ``factory`` (keyword parameter values -> model) as the model kind ``name``.

    ``name`` is letters, digits, ``_ . -`` (starting with a letter); the built-in kinds cannot be replaced. A kind
    registered again (the same file loaded again, or edited) takes the new factory.
    """
    if not isinstance(name, str) or not _NAME.match(name):
        raise ConfigError(f"register_model({name!r}): a model kind is a name of letters, digits and _ . - starting "
                          "with a letter")

    def register(factory: F) -> F:
        if not callable(factory):
            raise ConfigError(f"register_model({name!r}) decorates a function returning a model, not "
                              f"{type(factory).__name__}")
        if name in BUILT_IN and name in _FACTORIES:
            raise ConfigError(f"register_model({name!r}): {name} is a built-in model kind; give yours another name")
        _FACTORIES[name] = factory
        _SOURCES[name] = _LOADING[-1] if _LOADING else _module_digest(factory)
        return factory

    return register


def _module_digest(factory: Factory) -> str | None:
    """sha256 of the file that defines ``factory`` (None for the package's own modules)."""
    module = sys.modules.get(getattr(factory, "__module__", "") or "")
    if module is not None and module.__name__.startswith("doe_mpc_cvx."):
        return None
    try:
        source = inspect.getsourcefile(factory)
        return hashlib.sha256(Path(source).read_bytes()).hexdigest() if source else None
    except (OSError, TypeError):
        return None


def _quadtank(a1: float = QUADTANK_NOMINAL["a1"], a2: float = QUADTANK_NOMINAL["a2"],
              a3: float = QUADTANK_NOMINAL["a3"], a4: float = QUADTANK_NOMINAL["a4"],
              gamma1: float = QUADTANK_NOMINAL["gamma1"], gamma2: float = QUADTANK_NOMINAL["gamma2"]) -> Any:
    """The quadruple tank (:func:`~doe_mpc_cvx.models.quadtank.quadruple_tank`) at these parameter values."""
    return quadruple_tank({"a1": a1, "a2": a2, "a3": a3, "a4": a4, "gamma1": gamma1, "gamma2": gamma2})


register_model("cathode")(CathodeModel)
register_model("quadtank")(_quadtank)


def _load_entry_points() -> None:
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED = True
    for entry in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            loaded = entry.load()
        except Exception as exc:  # a broken installed package: one line naming it
            raise ConfigError(f"model entry point {entry.name} = {entry.value}: cannot be loaded "
                              f"({_first_line(exc)})") from None
        if callable(loaded) and not isinstance(loaded, types.ModuleType) and entry.name not in _FACTORIES:
            register_model(entry.name)(loaded)


def model_factory(name: str) -> Factory:
    """The factory of model kind ``name``; an unknown kind is one line listing the known ones."""
    if name not in _FACTORIES:
        _load_entry_points()
    factory = _FACTORIES.get(name)
    if factory is None:
        raise ConfigError(f"model.kind = {name!r}: unknown model kind; known: {', '.join(sorted(_FACTORIES))} "
                          "(register yours with doe_mpc_cvx.register_model and pass its file with --models)")
    return factory


def factory_parameters(name: str) -> tuple[str, ...] | None:
    """The keyword parameters of kind ``name``'s factory (None if it takes any, ``**values``)."""
    try:
        signature = inspect.signature(model_factory(name))
    except (TypeError, ValueError):
        return None
    params = signature.parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    return tuple(p.name for p in params if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD,
                                                       inspect.Parameter.KEYWORD_ONLY))


def build_model(name: str, values: Mapping[str, float], where: str = "model") -> Any:
    """``model_factory(name)(**values)``; an unknown keyword or a value the model refuses is one
    :class:`ConfigError` line naming the key path (``model.values.R0``), never a traceback."""
    factory = model_factory(name)
    accepted = factory_parameters(name)
    if accepted is not None:
        for key in values:
            if key not in accepted:
                raise ConfigError(f"{where}.values.{key}: not a parameter of model {name!r}; its parameters are "
                                  f"{', '.join(accepted) or '(none)'}")
    try:
        model = factory(**values)
    except ConfigError:
        raise
    except Exception as exc:  # the user's code refused a value (or failed): one line, naming the key if it can
        message = _first_line(exc)
        named = [key for key in values if re.search(rf"\b{re.escape(key)}\b", message)]
        named = named or list(values)  # no key in the message: the one value given (the defaults are the model's)
        key = f"{where}.values.{named[0]}" if len(named) == 1 else f"{where}.values"
        shown = f" = {values[named[0]]!r}" if len(named) == 1 else f" = {dict(values)!r}" if values else ""
        raise ConfigError(f"{key}{shown}: model {name!r} refuses it: {message}") from None
    if not (callable(getattr(model, "state_space", None)) and hasattr(model, "param_names")
            and hasattr(model, "info")):
        raise ConfigError(f"{where}.kind = {name!r}: its factory returned {type(model).__name__}, not a model "
                          "(return a GreyBoxModel with a ModelInfo)")
    return model


def model_source_digest(name: str) -> str | None:
    """sha256 of the code that registered kind ``name`` (None for a built-in kind): what cache keys hold of it."""
    model_factory(name)
    return _SOURCES.get(name)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def load_models(spec: str | Path) -> None:
    """Import a Python file (a path) or an importable module (a dotted name), whose import registers model kinds
    (:func:`register_model`); worker processes started later load it too. A missing file, a syntax error or an
    exception while importing it is one :class:`ConfigError` line."""
    spec = str(spec)
    if spec.endswith(".py") or "/" in spec or "\\" in spec or Path(spec).is_file():
        path = Path(spec).expanduser()
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"--models {spec}: no such file; give a Python file or an importable module") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"--models {spec}: cannot be read ({getattr(exc, 'strerror', None) or exc})") from None
        load_source(str(path.resolve()), text)
        add_worker_setup(load_source, str(path.resolve()), text)
        return
    if not re.match(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$", spec):
        raise ConfigError(f"--models {spec}: neither a Python file (.py) nor a module name")
    try:
        importlib.import_module(spec)
    except Exception as exc:
        raise ConfigError(f"--models {spec}: cannot be imported ({_first_line(exc)})") from None
    add_worker_setup(importlib.import_module, spec)


def load_source(path: str, text: str) -> None:
    """Execute a models file's ``text`` as a module (named by its digest, so its functions pickle by name in
    processes that loaded the same text); its registrations carry the text's digest. Loading the same text twice
    does nothing."""
    key = hashlib.sha256(text.encode()).hexdigest()
    if _LOADED.get(path) == key:
        return
    try:
        code = compile(text, path, "exec")
    except SyntaxError as exc:
        raise ConfigError(f"--models {path}: line {exc.lineno}: syntax error: {exc.msg}") from None
    module = types.ModuleType(f"doe_mpc_cvx_models_{key[:16]}")
    module.__file__ = path
    sys.modules[module.__name__] = module
    _LOADING.append(key)
    try:
        exec(code, module.__dict__)
    except Exception as exc:
        sys.modules.pop(module.__name__, None)
        frames = traceback.extract_tb(exc.__traceback__)
        line = next((f.lineno for f in reversed(frames) if f.filename == path), None)
        raise ConfigError(f"--models {path}: {f'line {line}: ' if line else ''}raised {_first_line(exc)}") from None
    finally:
        _LOADING.pop()
    _LOADED[path] = key


__all__ = ["BUILT_IN", "ENTRY_POINT_GROUP", "build_model", "factory_parameters", "load_models",
           "load_source", "model_factory", "model_source_digest", "register_model"]
