"""A controller re-targeted to new parameter values (``DoeMpc.retarget``) steps exactly as one built on them."""

import numpy as np
import pytest
from conftest import HEATER_DT, heater_model, heater_reference

import doe_mpc_cvx as dmc
from doe_mpc_cvx.errors import ControllerError


def _assert_same_controller(retargeted: dmc.DoeMpc, fresh: dmc.DoeMpc) -> None:
    """The model-dependent data and the compiled problem's Parameters that no step sets are equal."""
    assert retargeted.r == fresh.r and retargeted.r_min == fresh.r_min
    np.testing.assert_array_equal(retargeted.hessian, fresh.hessian)
    np.testing.assert_array_equal(retargeted.weight, fresh.weight)
    for name in ("hessian_factor", "Phi_R", "y_lo", "y_hi", "u_min", "u_max", "du_max"):  # not set per step
        np.testing.assert_array_equal(retargeted.problem.param_dict[name].value, fresh.problem.param_dict[name].value,
                                      err_msg=name)


def _retargeted_and_fresh(model, new_model, n_before, n_after, reference=None, **kwargs):
    """Closed loops on ``new_model`` of a controller built on ``model``, run for ``n_before`` steps (its fast path's
    working set is then not the empty one) and re-targeted, and of one built on ``new_model``."""
    ctrl = dmc.DoeMpc(model, **kwargs)
    dmc.run_closed_loop(model, ctrl, reference=reference, n_steps=n_before)
    assert ctrl.retarget(new_model) is ctrl
    fresh = dmc.DoeMpc(new_model, **kwargs)
    _assert_same_controller(ctrl, fresh)
    return (dmc.run_closed_loop(new_model, ctrl, reference=reference, n_steps=n_after),
            dmc.run_closed_loop(new_model, fresh, reference=reference, n_steps=n_after))


@pytest.mark.parametrize("kwargs", [
    {"param": "V", "q_I": 2.5e4, "convexify": "fold"},  # the adaptive design's: H depends on the model only
    {"q_I": 5e6, "r": "spectral", "criterion": "D", "convexify": "fold"},  # H changes with W at every step
    {"q_I": 30.0, "criterion": "D"},  # tangent: H is the tracking term
], ids=["V_fold", "D_fold", "D_tangent"])
def test_a_retargeted_cathode_controller_steps_exactly_as_one_built_on_the_new_values(model, kwargs):
    new = model.with_parameters(V=0.0112, c=5.1e-7)
    retargeted, fresh = _retargeted_and_fresh(model, new, 15, 120, horizon=50, sigma=1000.0, **kwargs)
    np.testing.assert_array_equal(retargeted.u_cmd, fresh.u_cmd)
    assert retargeted.status == fresh.status


def test_a_retargeted_user_model_controller_steps_exactly_as_one_built_on_the_new_values():
    reference = heater_reference(80)
    retargeted, fresh = _retargeted_and_fresh(heater_model(), heater_model(k=12.0, h=4.0), 10, 80, reference,
                                              q_I=1.0, horizon=20, dt=HEATER_DT, convexify="fold")
    np.testing.assert_array_equal(retargeted.u_cmd, fresh.u_cmd)


def test_a_retargeted_nonlinear_controller_steps_exactly_as_one_built_on_the_new_values():
    tank = dmc.quadruple_tank()
    new = tank.with_parameters(**{tank.param_names[0]: 1.1 * tank.theta[0]})
    reference = np.tile(tank.operating_point().y0 + np.array([1.0, -0.5]), (60, 1))
    retargeted, fresh = _retargeted_and_fresh(tank, new, 5, 30, reference, q_I=300.0, horizon=20, r="spectral",
                                              criterion="D", convexify="fold")
    np.testing.assert_array_equal(retargeted.u_cmd, fresh.u_cmd)


def test_the_cvxpy_backend_is_retargeted_too(model):
    new = model.with_parameters(V=0.009)
    retargeted, fresh = _retargeted_and_fresh(model, new, 5, 20, horizon=30, param="V", q_I=2.5e4,
                                              convexify="fold", backend="cvxpy")
    np.testing.assert_allclose(retargeted.u_cmd, fresh.u_cmd, atol=1e-9)


def test_retarget_refuses_another_model_and_leaves_the_controller_as_it_was(model):
    ctrl = dmc.DoeMpc(model, param="V", q_I=2.5e4, horizon=20, convexify="fold")
    hessian = ctrl.hessian.copy()
    with pytest.raises(ControllerError, match="retarget"):
        ctrl.retarget(heater_model())
    assert ctrl.model is model
    np.testing.assert_array_equal(ctrl.hessian, hessian)
