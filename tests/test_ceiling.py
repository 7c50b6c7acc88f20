"""The information ceiling against brute force on short horizons and against random admissible designs; its chain
recursion (C3) against HiGHS's solution of the same linear programs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.optimize
import scipy.sparse
from hypothesis import given, settings
from hypothesis import strategies as st

import doe_mpc_cvx as dmc
from doe_mpc_cvx.analysis.ceiling import (
    SensitivityAffine,
    best_design,
    chain_dp,
    information_ceiling,
    random_admissible,
    sensitivity_bounds,
)
from doe_mpc_cvx.maths.excitation import limit_violation

# its module fixtures are built once: the whole file runs on one xdist worker (make test: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("ceiling")

MODEL = dmc.CathodeModel()
DT = 0.1  # s, the cathode's sample time
N_SHORT = 8


def _grid_inputs(limits: dmc.Limits, n: int) -> np.ndarray:
    """Every input with increments in {-r, -r/2, 0, r/2, r} that stays within the current limits.

    With integer bounds and r = 1 A every vertex of the admissible polytope is such an input (each vertex solves
    n active constraints u_k = bound or u_k - u_{k-1} = +-r, whose solutions are integers), so the largest value
    of a convex function over this grid is its exact maximum over the polytope.
    """
    r = limits.du_dt_max * 0.1
    levels = np.array([-r, -r / 2, 0.0, r / 2, r])
    steps = np.stack(np.meshgrid(*[levels] * n, indexing="ij"), axis=-1).reshape(-1, n)  # every sequence of n levels
    u = MODEL.u0 + np.cumsum(steps, axis=1)
    keep = np.all((u >= limits.u_min - 1e-12) & (u <= limits.u_max + 1e-12), axis=1)
    return u[keep]


def _psi_all(model: dmc.CathodeModel, param: str, u: np.ndarray) -> np.ndarray:
    """Sensitivities of many inputs from the step-by-step simulation: by linearity in the input, the response
    to unit impulses (one ``simulate`` each) gives them all, independently of the package's convolution form."""
    disc = dmc.discretise(model, param)
    n = u.shape[1]
    base = disc.simulate(np.full(n, model.u0))[1][:, 0, 0]
    g = np.empty((n, n))
    for j in range(n):
        g[:, j] = disc.simulate(model.u0 + np.eye(n)[j])[1][:, 0, 0] - base
    return base + (u - model.u0) @ g.T


@pytest.mark.parametrize("limits",
                         [dmc.CATHODE_LIMITS, dataclasses.replace(dmc.CATHODE_LIMITS, u_min=48.0, u_max=52.0)],
                         ids=["rate", "rate+amp"])
@pytest.mark.parametrize("param", ["c", "V"])
def test_per_sample_bounds_equal_brute_force_and_ceiling_bounds_every_design(param, limits) -> None:
    grid = _grid_inputs(limits, N_SHORT)
    psi = _psi_all(MODEL, param, grid)
    affine = SensitivityAffine.from_model(MODEL, param, N_SHORT)
    psi_max, psi_min, window, _ = sensitivity_bounds(affine, limits)
    assert window == N_SHORT  # no truncation: the per-sample LPs are exact
    scale = np.abs(psi).max()
    np.testing.assert_allclose(psi_max, psi.max(axis=0), atol=1e-9 * scale)
    np.testing.assert_allclose(psi_min, psi.min(axis=0), atol=1e-9 * scale)
    ceil = information_ceiling(MODEL, param, N_SHORT, limits)
    fi = np.sum(psi**2, axis=1)
    true_max = fi.max()
    assert ceil.best <= true_max * (1 + 1e-9)
    assert true_max <= ceil.ceiling * (1 + 1e-9)
    assert limit_violation(ceil.best_u, MODEL.u0, limits, DT) <= 1e-9
    # a truncated window keeps the bound valid through its tail term
    t_max, t_min, _, _ = sensitivity_bounds(affine, limits, window=3)
    assert np.all(t_max >= psi.max(axis=0) - 1e-9 * scale)
    assert np.all(t_min <= psi.min(axis=0) + 1e-9 * scale)
    # ... and is exact on its window: the best of psi0 + sum_{i<3} g_i (u_{k-1-i} - u0) over every vertex (the later
    # samples' windows start anywhere in their growing reachable interval), plus the tail bound
    g = affine.g
    dx = grid - MODEL.u0  # np.convolve(g[:3], x - u0)[:N_SHORT] of every row x, as three shifted sums
    windowed = affine.psi0 + sum(g[i] * np.pad(dx, ((0, 0), (i, 0)))[:, :N_SHORT] for i in range(3))
    spread = max(limits.u_max - MODEL.u0, MODEL.u0 - limits.u_min)
    tail = spread * np.array([np.abs(g[3 : s + 1]).sum() for s in range(N_SHORT)])
    np.testing.assert_allclose(t_max, windowed.max(axis=0) + tail, atol=1e-9 * scale)
    np.testing.assert_allclose(t_min, windowed.min(axis=0) - tail, atol=1e-9 * scale)


def _highs_chain_lp(w: np.ndarray, first: tuple[float, float], limits: dmc.Limits, dt: float = 0.1) -> float:
    """``max w'v`` over ``v_0 in first``, ``u_min <= v_t <= u_max``, ``|v_t - v_{t-1}| <= du_dt_max dt`` by HiGHS.

    The feasibility tolerances are tightened from HiGHS's default 1e-7, at which it stops at vertices that are
    suboptimal by about 1e-7 of the value on the window LPs of the ceiling.
    """
    n = w.size
    diff = scipy.sparse.diags_array([-np.ones(n - 1), np.ones(n - 1)], offsets=[0, 1], shape=(n - 1, n))
    bounds = [first] + [(limits.u_min, limits.u_max)] * (n - 1)
    scale = np.abs(w).max()
    sol = scipy.optimize.linprog(-w / scale, A_ub=scipy.sparse.vstack([diff, -diff]) if n > 1 else None,
                                 b_ub=np.full(2 * (n - 1), limits.du_dt_max * dt) if n > 1 else None,
                                 bounds=bounds, method="highs",
                                 options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10})
    assert sol.status == 0, sol.message
    return float(w @ sol.x)


def test_chain_recursion_equals_highs_on_random_chains() -> None:
    rng = np.random.default_rng(11)
    for _ in range(60):
        n = int(rng.integers(1, 40))
        lo = float(rng.uniform(-100.0, 100.0))
        limits = dmc.Limits(u_min=lo, u_max=lo + float(rng.uniform(0.5, 50.0)), du_dt_max=float(rng.uniform(0.5, 50.0)))
        r = limits.du_dt_max * 0.1
        if rng.random() < 0.3:  # ties: integer weights with zeros on an integer grid
            w = rng.integers(-2, 3, n).astype(float)
        else:
            w = rng.standard_normal(n) * 10.0 ** rng.uniform(-6, 6)
        a, b = np.sort(rng.uniform(limits.u_min, limits.u_max, 2))
        first = (float(a), float(a) if rng.random() < 0.2 else float(b))
        stage = int(rng.integers(0, n))
        dp = chain_dp(w, limits, DT, stages=[0, stage])
        tol = 1e-9 * max(np.abs(w).sum() * max(abs(limits.u_min), abs(limits.u_max)), 1e-300)
        value = dp.value(0, first)
        assert value == pytest.approx(_highs_chain_lp(w, first, limits), abs=tol)
        assert dp.value(stage, first) == pytest.approx(_highs_chain_lp(w[stage:], first, limits), abs=tol)
        v = dp.argmax(first)
        assert first[0] <= v[0] <= first[1]
        assert np.all((v >= limits.u_min) & (v <= limits.u_max))
        assert np.all(np.abs(np.diff(v)) <= r * (1 + 1e-12))
        assert w @ v == pytest.approx(value, abs=tol)


def test_single_signed_sensitivity_makes_the_ceiling_exact_for_c() -> None:
    affine = SensitivityAffine.from_model(MODEL, "c", 300)
    assert np.all(affine.g < 0)  # more current, more pressure, more |dp/dc|
    ceil = information_ceiling(MODEL, "c", 300, dmc.CATHODE_LIMITS)
    assert ceil.gap == pytest.approx(1.0, rel=1e-9)
    np.testing.assert_allclose(ceil.best_u, np.minimum(MODEL.u0 + np.arange(1, 301), 350.0))


def test_affine_form_and_gradient() -> None:
    rng = np.random.default_rng(2)
    u = random_admissible(rng, 120, MODEL.u0, dmc.CATHODE_LIMITS, DT)
    for param in ("c", "V"):
        affine = SensitivityAffine.from_model(MODEL, param, 120)
        ref = _psi_all(MODEL, param, u[None])[0]
        np.testing.assert_allclose(affine.psi(u), ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
        grad = affine.gradient(u, sigma=100.0)
        for j in (0, 57, 119):
            h = np.zeros(120)
            h[j] = 1e-3
            fd = (np.sum(affine.psi(u + h) ** 2) - np.sum(affine.psi(u - h) ** 2)) / (2e-3 * 100.0**2)
            assert grad[j] == pytest.approx(fd, rel=1e-6, abs=1e-9 * np.abs(grad).max())


N_LONG = 700  # beyond the 300 samples the rate needs to cross the current range: every LP structure occurs


@pytest.fixture(scope="module")
def full_ceilings() -> dict[str, dmc.analysis.ceiling.InformationCeiling]:
    bench = dmc.polarization_curve(MODEL)[:N_LONG]
    return {p: information_ceiling(MODEL, p, N_LONG, dmc.CATHODE_LIMITS, starts=[bench],
                                  n_random_starts=0) for p in ("c", "V")}


def test_ceiling_on_a_long_horizon(full_ceilings) -> None:
    bench = dmc.polarization_curve(MODEL)[:N_LONG]
    for p, ceil in full_ceilings.items():
        fi = dmc.fisher_information(MODEL, bench, p)
        assert fi <= ceil.best <= ceil.ceiling * (1 + 1e-12)
        assert fi / ceil.ceiling < 0.6  # the benchmark is far from the best admissible experiment
    assert full_ceilings["V"].gap > 0.85  # the best design found nearly meets the bound: it is not loose


def test_best_design_does_not_depend_on_round_off() -> None:
    # from a ramp to either limit the current is then constant, psi of V cancels to round-off, and without the
    # gradient threshold the signs of that round-off steered the path: 51 % and 6 % apart under these perturbations
    lim = dmc.CATHODE_LIMITS
    affine = SensitivityAffine.from_model(MODEL, "V", N_LONG)
    ramps = [np.clip(MODEL.u0 + s * np.arange(1, N_LONG + 1), lim.u_min, lim.u_max) for s in (1.0, -1.0)]
    reference = [best_design(affine, lim, [ramp], sigma=100.0)[1] for ramp in ramps]
    for seed in (1, 2):
        noise = 1.0 + 4e-16 * np.random.default_rng(seed).standard_normal(N_LONG)
        perturbed = dataclasses.replace(affine, g=affine.g * noise)
        found = [best_design(perturbed, lim, [ramp], sigma=100.0)[1] for ramp in ramps]
        np.testing.assert_allclose(found, reference, rtol=1e-9)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(0.05, 1.0))
def test_random_admissible_designs_never_exceed_the_ceiling(full_ceilings, seed, scale) -> None:
    rng = np.random.default_rng(seed)
    lim = dmc.CATHODE_LIMITS
    u = random_admissible(rng, N_LONG, MODEL.u0, dataclasses.replace(dmc.CATHODE_LIMITS, du_dt_max=10.0 * scale), DT)
    if rng.random() < 0.5:  # bang-bang rate moves reach vertices of the polytope
        u = np.clip(MODEL.u0 + np.cumsum(rng.choice([-1.0, 1.0], N_LONG)), 0.0, 350.0)
    assert limit_violation(u, MODEL.u0, lim, DT) <= 1e-12
    for p, ceil in full_ceilings.items():
        psi = SensitivityAffine.from_model(MODEL, p, N_LONG).psi(u)
        assert np.all(psi**2 <= ceil.per_sample * (1 + 1e-9))
        assert np.sum(psi**2) <= ceil.ceiling


# --- the ceiling with the output limits -----------------------------------------------------------------------
PRESSURE_CAP = dataclasses.replace(dmc.CATHODE_LIMITS, y_max=113_000.0)  # binds after ~50 samples of the fastest ramp
N_CAP = 80  # the cap binds from sample ~50 on: 30 samples of bound outputs (the window is 53)


def _full_horizon_lp(param: str, sample: int, sign: float) -> float:
    """``max sign * psi_sample`` over the whole experiment with every output limit, by HiGHS (independent of the
    windows: the full Toeplitz matrices of the exact sensitivity model's responses)."""
    from doe_mpc_cvx.maths.responses import impulse_responses
    from doe_mpc_cvx.maths.sensitivity import discretise

    resp = impulse_responses(discretise(MODEL, param), N_CAP)
    lag = np.arange(N_CAP)[:, None] - np.arange(N_CAP)[None, :]
    h_y = np.where(lag >= 0, resp.h_y[np.maximum(lag, 0), 0, 0], 0.0)
    g = np.where(lag >= 0, resp.h_psi[np.maximum(lag, 0), 0, 0, 0], 0.0)
    u0, lim = MODEL.u0, PRESSURE_CAP
    diff = scipy.sparse.eye(N_CAP, format="csr") - scipy.sparse.eye(N_CAP, k=-1, format="csr")
    first = np.zeros(N_CAP)
    first[0] = u0
    free_y = resp.y0[0] - h_y @ np.full(N_CAP, u0)
    a_ub = scipy.sparse.vstack([scipy.sparse.csr_matrix(h_y), -scipy.sparse.csr_matrix(h_y), diff, -diff])
    b_ub = np.concatenate([lim.y_max - free_y, free_y - lim.y_min, first + 1.0, 1.0 - first])
    result = scipy.optimize.linprog(-sign * g[sample], A_ub=a_ub, b_ub=b_ub, bounds=(lim.u_min, lim.u_max),
                                    method="highs")
    assert result.status == 0
    return sign * (resp.psi0[0, 0] + g[sample] @ (result.x - u0))


@pytest.mark.parametrize("param", ["c", "V"])
def test_output_limited_bounds_contain_the_full_horizon_lp(param):
    free = information_ceiling(MODEL, param, N_CAP, PRESSURE_CAP, n_random_starts=0)
    capped = information_ceiling(MODEL, param, N_CAP, PRESSURE_CAP, n_random_starts=0, output_limits=True)
    short = information_ceiling(MODEL, param, N_CAP, PRESSURE_CAP, n_random_starts=0, window=12, output_limits=True)
    for k in (5, 40, 60, N_CAP - 1):
        top, bottom = _full_horizon_lp(param, k, 1.0), _full_horizon_lp(param, k, -1.0)
        tol = 1e-7 * max(abs(top), abs(bottom))
        for ceil in (capped, short):  # both windows are relaxations of the full LP
            assert ceil.psi_max[k] >= top - tol and ceil.psi_min[k] <= bottom + tol
        assert short.psi_max[k] >= capped.psi_max[k] - tol  # a shorter window relaxes more
    assert capped.window == N_CAP - 1 or capped.window >= 50
    assert capped.ceiling <= free.ceiling * (1 + 1e-9)
    if param == "c":  # more current, more information: the cap binds and the new ceiling sees it
        assert capped.ceiling < 0.95 * free.ceiling
    assert capped.ceiling <= short.ceiling * (1 + 1e-9)
    resp_y = dmc.output_response(MODEL, capped.best_u, 0.1)
    assert resp_y.max() <= PRESSURE_CAP.y_max + 1e-9  # the best design keeps the cap ...
    assert limit_violation(capped.best_u, MODEL.u0, PRESSURE_CAP, DT) <= 1e-9
    assert capped.best == pytest.approx(dmc.fisher_information(MODEL, capped.best_u, param), rel=1e-9)
    assert capped.best <= capped.ceiling * (1 + 1e-9)  # ... and stays below the ceiling



@pytest.mark.parametrize("amplitude", [-1.5, 3.0])
@pytest.mark.parametrize("param", ["c", "V"])
def test_the_disturbed_ceiling_bounds_every_applied_input_under_the_step(param, amplitude) -> None:
    """Every command of the grid (every vertex of the polytope), disturbed by a step at sample 4 and clipped to the
    limits as the plant applies it: its sensitivities stay within the per-sample bounds and its information below
    the disturbed ceiling."""
    limits = dataclasses.replace(dmc.CATHODE_LIMITS, u_min=48.0, u_max=52.0)
    step = dmc.InputStep(t=0.4, amplitude=amplitude)
    d = step.values(N_SHORT, DT)
    applied = np.clip(_grid_inputs(limits, N_SHORT) + d, limits.u_min, limits.u_max)
    psi = _psi_all(MODEL, param, applied)
    affine = SensitivityAffine.from_model(MODEL, param, N_SHORT)
    psi_max, psi_min, _, _ = sensitivity_bounds(affine, limits, disturbance=d)
    scale = np.abs(psi).max()
    assert np.all(psi_max >= psi.max(axis=0) - 1e-9 * scale) and np.all(psi_min <= psi.min(axis=0) + 1e-9 * scale)
    ceil = information_ceiling(MODEL, param, N_SHORT, limits, disturbance=step)
    assert np.sum(psi**2, axis=1).max() <= ceil.ceiling * (1 + 1e-9)
    assert ceil.best <= ceil.ceiling


def test_a_disturbed_design_is_compared_with_the_disturbed_ceiling() -> None:
    """The online V design under the paper's -50 A step carries more information than the undisturbed ceiling
    (the step is not rate-limited), but stays below the ceiling under that step."""
    step = dmc.InputStep(t=70.0, amplitude=-50.0)
    ctrl = dmc.DoeMpc(MODEL, param="V", q_I=1000.0, r=0.3)
    res = dmc.run_closed_loop(MODEL, ctrl, disturbance=step)
    undisturbed = information_ceiling(MODEL, "V", 1560, dmc.CATHODE_LIMITS, n_random_starts=0)
    disturbed = information_ceiling(MODEL, "V", 1560, dmc.CATHODE_LIMITS, n_random_starts=0, disturbance=step,
                                    starts=[res.u_cmd])
    assert res.fisher > undisturbed.ceiling
    assert disturbed.best >= res.fisher * (1 - 1e-12) and res.fisher <= disturbed.ceiling
