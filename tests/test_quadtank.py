"""The quadruple tank's steady state: solved in closed form, the model built for every parameter set in range, and a
study file's model checked without building it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from doe_mpc_cvx.errors import ConfigError
from doe_mpc_cvx.models.quadtank import GRAVITY, NOMINAL, PUMP_GAINS, quadruple_tank, steady_levels
from doe_mpc_cvx.studies.multi_config import parse_multi_study


def _rest(theta: dict[str, float], v: tuple[float, float]) -> np.ndarray:
    """Johansson's four level equations written out term by term at levels ``steady_levels``: every rate 0 (cm/s),
    relative to the largest flow (an independent check of the closed form)."""
    h1, h2, h3, h4 = steady_levels(theta, v)
    a1, a2, a3, a4, g1, g2 = (theta[k] for k in ("a1", "a2", "a3", "a4", "gamma1", "gamma2"))
    (k1, k2), q = PUMP_GAINS, lambda a, h: a * np.sqrt(2 * GRAVITY * h)
    flows = np.array([
        -q(a1, h1) + q(a3, h3) + g1 * k1 * v[0],
        -q(a2, h2) + q(a4, h4) + g2 * k2 * v[1],
        -q(a3, h3) + (1 - g2) * k2 * v[1],
        -q(a4, h4) + (1 - g1) * k1 * v[0],
    ])
    return flows / max(k1 * v[0], k2 * v[1])


@pytest.mark.parametrize("theta", [NOMINAL, {**NOMINAL, "a1": 1.0, "gamma2": 0.1}, {**NOMINAL, "a3": 1e-3}])
def test_the_closed_form_steady_state_holds_the_tanks_still(theta):
    np.testing.assert_allclose(_rest(theta, (3.0, 2.0)), 0.0, atol=1e-14)
    assert np.all(steady_levels(theta, (3.0, 2.0)) > 0)


def test_the_model_is_built_where_newton_misses_the_steady_state_from_the_fixed_guess():
    """``a1 = 1`` cm^2 drains tank 1 to 0.04 cm: Newton from (12, 12, 2, 1.5) cm does not find it (the model was
    refused); it now starts at the closed form and keeps it."""
    theta = {**NOMINAL, "a1": 1.0}
    model = quadruple_tank({"a1": 1.0})
    np.testing.assert_allclose(model.operating_point().x0, steady_levels(theta, (3.0, 3.0)), rtol=1e-12)
    nominal = quadruple_tank()
    np.testing.assert_allclose(nominal.operating_point().x0, steady_levels(NOMINAL, (3.0, 3.0)), rtol=1e-12)


def _study(values: dict[str, float], params: list[str]) -> dict[str, object]:
    return {"kind": "multi", "study": "q", "model": {"kind": "quadtank", "values": values}, "params": params,
            "dt": 1.0, "n_steps": 20, "benchmark": {"kind": "random_steps"}, "reference": "operating_point",
            "runs": [{"name": "D", "q_I": 1.0}]}


@pytest.mark.parametrize(("values", "params", "message"), [
    ({"a1": 1e-300}, ["a1"], "above the tanks' 20 cm: give larger outlet areas"),  # the levels overflow to inf
    ({"a1": 1e-152}, ["a1"], "above the tanks' 20 cm: give larger outlet areas"),  # finite, and meaningless
    ({"a1": 0.03}, ["a1"], "the steady levels would be 68.69, 12.78, 1.634, 1.409 cm"),  # a tank would spill over
    ({"a5": 0.1}, ["a1"], "model.values.a5: not a quadruple-tank parameter"),
    ({"gamma1": 1.5}, ["a1"], "must lie in (0, 1) for a valve ratio"),
    ({}, ["c"], "params: 'c' is not a parameter of model 'quadtank'; its parameters are a1, a2, a3, a4, gamma1"),
])
def test_a_quadtank_study_file_is_checked_without_building_its_model(values, params, message):
    with pytest.raises(ConfigError) as info:
        parse_multi_study(_study(values, params), Path("q.yaml"))
    assert message in str(info.value) and "\n" not in str(info.value)
    config = parse_multi_study(_study({"a1": 1.0}, ["a1", "gamma2"]), Path("q.yaml"))  # built at run time
    assert config.model.values == {"a1": 1.0}
