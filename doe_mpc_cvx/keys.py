"""The one cache-key scheme of the package (layer 0: imports only :mod:`~doe_mpc_cvx.version`).

A key is the SHA-256 of JSON with sorted keys holding :data:`~doe_mpc_cvx.version.CACHE_VERSION`, the package
version and the resolved configuration of what is cached, so it is the same in every process and on every
machine. What goes in is numbers and text only, never the ``repr()`` of an object: the repr of a grey-box model
holds the addresses of its functions, which differ from one process to the next (a cache keyed by it never hits).
A model enters a key by :func:`model_fingerprint`, its numbers.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any

import numpy as np

from .version import CACHE_VERSION, __version__


def plain(value: Any) -> Any:
    """``value`` as JSON-able numbers, text, lists and mappings (arrays as nested lists, dataclasses as mappings);
    anything else is refused, so that no ``repr()`` ever enters a key."""
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, int | float | np.integer | np.floating):
        return value.item() if isinstance(value, np.generic) else value
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    raise TypeError(f"{type(value).__name__} cannot enter a cache key: give its numbers")


def digest(config: Any, length: int = 16) -> str:
    """The key of a resolved configuration: ``sha256(json({cache_version, package, config}, sort_keys))``, its
    first ``length`` hex digits. A doe point's run id ends in ``digest(its configuration, 8)``."""
    payload = {"cache_version": CACHE_VERSION, "package": __version__, "config": plain(config)}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:length]


def array_digest(values: Any) -> str:
    """SHA-256 of an array's float64 bytes (a signal entering a key)."""
    return hashlib.sha256(np.ascontiguousarray(values, dtype=float).tobytes()).hexdigest()


def model_fingerprint(model: Any) -> dict[str, Any]:
    """The numbers that define a plant model (a :class:`~doe_mpc_cvx.models.base.LinearGreyBoxModel`): its class,
    parameter names and values, operating point, state-space matrices and their parameter derivatives at it, and
    its :class:`~doe_mpc_cvx.models.greybox.ModelInfo` (names, units, scales, limits, sample time). Never its
    functions: two processes building the same model get the same fingerprint."""
    names = tuple(model.param_names)
    op = model.operating_point()
    ss = model.state_space()
    info = getattr(model, "info", None)
    return {
        "type": type(model).__qualname__,
        "params": {name: float(model.parameter(name)) for name in names},
        "operating_point": {"x0": plain(op.x0), "u0": plain(op.u0), "y0": plain(op.y0)},
        "state_space": {"A": plain(ss.A), "B": plain(ss.B), "C": plain(ss.C)},
        "derivatives": {name: plain(model.state_space_derivative(name)) for name in names},
        "info": None if info is None else plain(info),
    }


def _content(value: Any) -> Any:
    """``value`` as :func:`plain` data for :func:`data_digest`: arrays by their bytes' SHA-256, plant models by
    :func:`model_fingerprint`, tables by their columns, dataclasses by their fields (under their type's name)."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "biuf":
            return {"array": array_digest(value), "shape": list(value.shape)}
        return plain(value.tolist())
    if callable(getattr(value, "state_space", None)) and hasattr(value, "param_names"):
        return model_fingerprint(value)
    if hasattr(value, "columns") and callable(getattr(value, "to_numpy", None)):  # a pandas table, column by column
        return {"table": [str(c) for c in value.columns],
                "values": [_content(value[c].to_numpy()) for c in value.columns]}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"type": type(value).__qualname__,
                **{f.name: _content(getattr(value, f.name)) for f in dataclasses.fields(value)}}
    if isinstance(value, dict):
        return {str(k): _content(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_content(v) for v in value]
    return plain(value)


def data_digest(value: Any) -> str:
    """The key of computed data (what a figure is drawn from): :func:`digest` of its content, with arrays entering
    by their bytes and models by their numbers (:func:`model_fingerprint`), so equal data give equal keys in every
    process."""
    return digest(_content(value))
