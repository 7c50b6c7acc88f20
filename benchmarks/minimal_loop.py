"""The floor of one closed-loop sample: the paper's V design written as a minimal Python + warm-started DAQP loop.

It shares nothing with the package's controller but the model's sampled matrices and the controller's resolved
numbers (``r``, ``sigma``, ``y_scale``, the slack cost, the limits): the predictions are built by brute force from
unit responses of the position form (not the velocity form of eq. 18), the QP is stated directly in DAQP's form
(``[dU, s]`` with simple bounds, then the amplitude and the two soft output rows), and nothing is checked. Its
commands must equal the package's (``run_closed_loop`` of the same controller) to the solvers' tolerance; the ratio of
the two per-sample times is the package's overhead (``results/bench/controller.csv``).
"""

from __future__ import annotations

import time

import daqp
import numpy as np

import doe_mpc_cvx as dmc
from doe_mpc_cvx.control.qp import SLACK_CURVATURE


def _augmented(disc: dmc.DiscreteSensitivityModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``w = [x; xi]`` (one parameter): ``w+ = Phi w + Gamma (u - u0)``, ``[y; psi] = C_w w`` (no feedthrough)."""
    n = disc.n_states
    phi = np.kron(np.eye(2), disc.Ad)
    phi[n:, :n] = disc.Ad_th[0]
    gamma = np.vstack([disc.Bd, disc.Bd_th[0]])
    c_w = np.block([[disc.C, np.zeros_like(disc.C)], [disc.C_th[0], disc.C]])
    return phi, gamma, c_w


def _predictions(disc: dmc.DiscreteSensitivityModel, horizon: int) -> tuple[np.ndarray, ...]:
    """``[y; psi]`` deviations over the horizon as ``O w + K (u_prev - u0) + G dU``, from unit responses."""
    phi, gamma, c_w = _augmented(disc)

    def future(w: np.ndarray, v: float, du: np.ndarray) -> np.ndarray:
        out = []
        for j in range(horizon):
            v = v + du[j]
            w = phi @ w + gamma[:, 0] * v
            out.append(c_w @ w)
        return np.array(out)  # (N, 2): y and psi deviations

    zero = np.zeros(horizon)
    o = np.stack([future(e, 0.0, zero) for e in np.eye(phi.shape[0])], axis=-1)
    k = future(np.zeros(phi.shape[0]), 1.0, zero)
    g = np.stack([future(np.zeros(phi.shape[0]), 0.0, e) for e in np.eye(horizon)], axis=-1)
    return o, k, g


def minimal_loop(model: dmc.CathodeModel, ctrl: dmc.DoeMpc, n_steps: int) -> tuple[float, np.ndarray]:
    """Run the fold V design of ``ctrl`` (one input, one output, one parameter) for ``n_steps`` samples from the
    steady start; returns the wall time per sample and the commands."""
    disc, n = ctrl.disc, ctrl.horizon
    phi, gamma, c_w = _augmented(disc)
    o, k, g = _predictions(disc, n)
    scale, theta = float(ctrl.y_scale[0]), float(disc.theta[0])
    info = theta / float(np.asarray(ctrl.sigma).ravel()[0])
    phi_y, phi_psi = g[:, 0] / scale, g[:, 1] * info
    tracking = ctrl.q_R * phi_y.T @ phi_y
    hessian = tracking - ctrl.q_I * phi_psi.T @ phi_psi + ctrl.r * np.eye(n)
    rho = ctrl.slack_penalty
    zero, tri = np.zeros((n, n)), np.tril(np.ones((n, n)))
    H = np.block([[2 * hessian, zero], [zero, 2 * rho * SLACK_CURVATURE * np.eye(n)]])
    A = np.block([[tri, zero], [phi_y, np.eye(n)], [phi_y, -np.eye(n)]])
    grad_y, grad_psi = 2 * ctrl.q_R * phi_y.T, 2 * ctrl.q_I * phi_psi.T
    lim = ctrl.limits
    du_max = lim.du_dt_max * ctrl.dt
    y_lo, y_hi = (lim.y_min - disc.y0[0]) / scale, (lim.y_max - disc.y0[0]) / scale
    reference = (dmc.benchmark_reference(model, ctrl.dt) - disc.y0[0]) / scale
    reference = np.concatenate([reference, np.full(n, reference[-1])])
    f = np.concatenate([np.zeros(n), rho * np.ones(n)])
    upper = np.concatenate([np.full(n, du_max), np.full(n, 1e30), np.zeros(n), np.full(n, 1e30), np.zeros(n)])
    lower = np.concatenate([np.full(n, -du_max), np.zeros(n), np.zeros(n), np.zeros(n), np.full(n, -1e30)])
    solver = daqp.Model()
    solver.settings = {**solver.settings, "primal_tol": 1e-9}
    solver.setup(H, f, A, upper, lower)
    x, w = np.zeros(disc.n_states), np.zeros(phi.shape[0])
    v = 0.0  # u_prev - u0
    fisher, u_cmd, flags = 0.0, np.empty(n_steps), np.empty(n_steps)
    start = time.perf_counter()
    for step in range(n_steps):
        free = o @ w + k * v  # (N, 2)
        y_free, psi_free = free[:, 0] / scale, (free[:, 1] + disc.psi0[0, 0]) * info
        f[:n] = grad_y @ (y_free - reference[step : step + n]) - grad_psi @ psi_free
        upper[2 * n : 3 * n] = lim.u_max - disc.u0[0] - v
        lower[2 * n : 3 * n] = lim.u_min - disc.u0[0] - v
        lower[3 * n : 4 * n] = y_lo - y_free
        upper[4 * n :] = y_hi - y_free
        solver.update(f=f, bupper=upper, blower=lower)
        z, _, flags[step], _ = solver.solve()
        v = min(max(v + min(max(z[0], -du_max), du_max), lim.u_min - disc.u0[0]), lim.u_max - disc.u0[0])
        u_cmd[step] = disc.u0[0] + v
        w = phi @ w + gamma[:, 0] * v  # the plant and the sensitivity copy: the same exact model
        x = w[: disc.n_states]
        psi = c_w[1] @ w + disc.psi0[0, 0]
        fisher += psi * psi
    elapsed = time.perf_counter() - start
    assert np.all(flags == 1) and np.isfinite(fisher) and x.shape == (disc.n_states,)
    return elapsed / n_steps, u_cmd


def sample_ratio(rounds: int = 5) -> dict[str, float]:
    """One closed-loop sample of ``run_closed_loop`` (the paper's V design, the whole run over its samples) against
    the minimal loop, alternating ``rounds`` times in this process (the smallest of each); the largest difference of
    the two command sequences checks that they solve the same QPs."""
    model = dmc.CathodeModel()
    ctrl = dmc.DoeMpc(model, param="V", q_I=5e4, convexify="fold", backend="daqp")
    n_steps = dmc.polarization_curve(model).size
    package, minimal = [], []
    for _ in range(rounds):
        start = time.perf_counter()
        result = dmc.run_closed_loop(model, ctrl)
        package.append((time.perf_counter() - start) / n_steps)
        per_sample, u_cmd = minimal_loop(model, ctrl, n_steps)
        minimal.append(per_sample)
    gap = float(np.max(np.abs(result.u_cmd - u_cmd)))
    return {"package_ms": min(package) * 1e3, "minimal_ms": min(minimal) * 1e3,
            "ratio": min(package) / min(minimal), "max_command_gap": gap}


if __name__ == "__main__":
    print(sample_ratio())
