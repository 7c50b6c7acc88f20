"""The one finiteness test of the per-step checks (the QP data, the solution, the measured signals)."""

from __future__ import annotations

import math

import numpy as np


def all_finite(values: np.ndarray) -> bool:
    """No inf or NaN in ``values``: one sum where it is finite (the usual case: any inf or NaN makes the sum inf or
    NaN), else the elementwise test (a sum of finite values may overflow)."""
    return math.isfinite(np.add.reduce(values, axis=None)) or bool(np.isfinite(values).all())
