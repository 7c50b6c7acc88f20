"""Physical ranges of the numbers in study files, and the caps on what one study may ask for.

Every number in a study file is checked by a field type made here: :func:`number` (a finite float in a stated
range) or :func:`integer`. Both are strict: ``true``/``false`` are not numbers, quoted numbers (``'2.5e4'``) are
text and refused, and an integer field refuses ``50.0``. An accepted int in a float field becomes a float, so a
configuration's digest (its cache key) does not depend on how a number was written. Every refusal names the range
and unit, e.g. ``must be a finite number in [1, 1e+06] Pa``.

Cross-field checks (the operating point inside the limits, the experiment's length, the controller's memory) raise
:class:`CrossFieldError`, which names the key it is about, so that the one-line error names that key path.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from pydantic import BeforeValidator

#: Most points (runs x sweep grid) of one study.
MAX_POINTS = 10_000
#: The largest information weight a doe study takes (``controller.q_I``, and the one ``{max_rmse: e}`` may choose).
MAX_Q_I = 1e9
#: Controller build memory refused above this estimate (bytes), see :func:`check_controller_size`.
MAX_CONTROLLER_BYTES = 1_000_000_000
#: Peak memory of building a controller per squared decision variable (horizon x inputs)^2, from its build at
#: horizons 200 and 400 (daqp backend, one input).
BYTES_PER_VARIABLE_SQUARED = 3_600


class CrossFieldError(ValueError):
    """A cross-field check failed: ``key`` (dotted, relative to the model that raised it) with ``value``."""

    def __init__(self, key: str, value: Any, message: str) -> None:
        super().__init__(f"{key} = {value!r}: {message}")
        self.key = key
        self.value = value
        self.message = message


def _is_plain_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _type_problem(value: Any, wanted: str) -> str:
    if value is None:
        return f"must be {wanted}, not empty (null)"
    if isinstance(value, bool):
        return f"must be {wanted}, not {str(value).lower()}"
    if isinstance(value, str):
        try:
            float(value)
        except ValueError:
            return f"must be {wanted}, not text"
        return f"must be {wanted}, not text: write the number without quotes"
    return f"must be {wanted}, not {type(value).__name__}"


def checked_number(value: Any, low: float, high: float, unit: str, low_open: bool, optional: bool) -> Any:
    if value is None and optional:
        return None
    allowed = f"a finite number in {'(' if low_open else '['}{low:g}, {high:g}]{' ' + unit if unit else ''}"
    if not _is_plain_number(value):
        raise ValueError(_type_problem(value, allowed))
    try:
        x = float(value)
    except OverflowError:  # an int beyond the float range
        raise ValueError(f"must be {allowed}") from None
    if not math.isfinite(x) or x < low or x > high or (low_open and x == low):
        raise ValueError(f"must be {allowed}")
    return x


def _checked_integer(value: Any, low: int, high: int, unit: str, optional: bool) -> Any:
    if value is None and optional:
        return None
    allowed = f"an integer in [{low}, {high}]{' ' + unit if unit else ''}"
    if not isinstance(value, int) or isinstance(value, bool):
        raise ValueError(_type_problem(value, allowed))
    if not low <= value <= high:
        raise ValueError(f"must be {allowed}")
    return value


def number(low: float, high: float, unit: str = "", *, low_open: bool = False, optional: bool = False) -> Any:
    """A float field: a finite number in ``[low, high]`` (``(low, high]`` if ``low_open``), ``None`` if ``optional``.

    Use as an annotation: ``V: number(1e-6, 100.0, "m^3") = 0.01``.
    """
    kind = float | None if optional else float
    return Annotated[kind, BeforeValidator(lambda v: checked_number(v, low, high, unit, low_open, optional))]


def integer(low: int, high: int, unit: str = "", *, optional: bool = False) -> Any:
    """An int field in ``[low, high]`` (``None`` if ``optional``); floats such as ``50.0`` are refused."""
    kind = int | None if optional else int
    return Annotated[kind, BeforeValidator(lambda v: _checked_integer(v, low, high, unit, optional))]


def check_controller_size(horizon: int, n_inputs: int, key: str = "controller.horizon") -> None:
    """Raise :class:`CrossFieldError` at ``key`` if the estimated peak memory of building the
    :class:`~doe_mpc_cvx.control.controller.DoeMpc` (:data:`BYTES_PER_VARIABLE_SQUARED` per squared decision
    variable) exceeds :data:`MAX_CONTROLLER_BYTES`."""
    need = BYTES_PER_VARIABLE_SQUARED * (horizon * n_inputs) ** 2
    if need > MAX_CONTROLLER_BYTES:
        largest = math.isqrt(MAX_CONTROLLER_BYTES // BYTES_PER_VARIABLE_SQUARED) // n_inputs
        raise CrossFieldError(key, horizon, (
            f"building the controller would take about {need / 1e9:.1f} GB (about "
            f"{BYTES_PER_VARIABLE_SQUARED / 1e3:.1f} kB x (horizon x {n_inputs} input{'s' * (n_inputs > 1)})^2); the "
            f"limit is {MAX_CONTROLLER_BYTES / 1e9:g} GB, i.e. horizon <= {largest}; lower the horizon (the paper "
            "uses 50)"))
