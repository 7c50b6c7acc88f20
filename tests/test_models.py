import numpy as np
import pytest

import doe_mpc_cvx as dmc


def test_defaults_match_design_operating_point(model):
    op = model.operating_point()
    assert op.y0[0] == pytest.approx(108805.0, abs=1.0)  # the documented default: y0 = 108.805 kPa at u0 = 50 A
    assert model.time_constant_s == pytest.approx(0.22, abs=0.005)
    assert op.x0[0] * model.g == pytest.approx(op.y0[0])


def test_operating_point_is_steady(model):
    op = model.operating_point()
    ss = model.state_space()
    # dm/dt = k I - c (p - p_atm) = 0 at the operating point
    assert model.k * op.u0[0] - model.c * (op.y0[0] - model.p_atm) == pytest.approx(0.0, abs=1e-15)
    assert ss.A[0, 0] == pytest.approx(-model.c * model.g)


@pytest.mark.parametrize("name", ["c", "V"])
def test_partial_derivatives_match_finite_differences(model, name):
    h = model.parameter(name) * 1e-6
    plus = model.with_parameters(**{name: model.parameter(name) + h})
    minus = model.with_parameters(**{name: model.parameter(name) - h})
    d = model.state_space_derivative(name)
    for attr in ("A", "B", "C"):
        fd = (getattr(plus.state_space(), attr) - getattr(minus.state_space(), attr)) / (2 * h)
        np.testing.assert_allclose(getattr(d, attr), fd, rtol=1e-7, atol=1e-30)
    fd_y0 = (plus.operating_point().y0 - minus.operating_point().y0) / (2 * h)
    np.testing.assert_allclose(model.operating_point_sensitivity(name), fd_y0, rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("field,value", [("V", -0.01), ("c", 0.0), ("T", float("nan")), ("u0", -1.0)])
def test_unphysical_values_are_refused_with_the_field_named(field, value):
    with pytest.raises(dmc.ModelError, match=field):
        dmc.CathodeModel(**{field: value})


def test_unknown_parameter_is_refused(model):
    with pytest.raises(dmc.ModelError, match="c and V"):
        model.state_space_derivative("T")
    with pytest.raises(dmc.ModelError, match="no field"):
        model.with_parameters(volume=1.0)


def test_cathode_satisfies_the_model_protocol(model):
    assert isinstance(model, dmc.LinearGreyBoxModel)


@pytest.mark.parametrize("keywords", [{"T": 1e4}, {"c": 1e-300}, {"T": "300"}, {"V": float("nan")},
                                      {"n_cells": 96.5}, {"stoichiometry": True}])
def test_cathode_keywords_outside_their_physical_range_are_refused_by_the_api(keywords):
    name = next(iter(keywords))
    with pytest.raises(dmc.ModelError, match=rf"CathodeModel\.{name} = .* must be a (whole )?number from"):
        dmc.CathodeModel(**keywords)
