"""Per-step latency of the DOE MPC's solve paths over the paper's closed loop, and scaling with the horizon.

Writes ``results/bench/latency.csv``, ``results/bench/scaling.csv``, ``results/bench/latency.png`` and prints the
README table. Every variant replays the same QPs: the states, previous commands and references met by the fast
path over the paper's V experiment (q_I = 5e4, undisturbed, 1560 samples). Slow variants use the first
``steps`` samples only (column ``steps``).
"""

from __future__ import annotations

import time
import tracemalloc
from pathlib import Path

import daqp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

import doe_mpc_cvx as dmc

OUT = Path("results/bench")
STEPS = {"cvxpy + Clarabel, compiled once": 300, "cvxpy + OSQP, compiled once": 300, "cvxpy rebuilt every step": 40,
         "fast path (backend='daqp')": 1560, "raw DAQP on the extracted QP": 1560}


class Recorder:
    """Forwards to a controller and keeps every call (state, previous command, reference)."""

    def __init__(self, ctrl: dmc.DoeMpc) -> None:
        self.ctrl = ctrl
        self.calls: list[tuple[np.ndarray, float, np.ndarray]] = []

    def __getattr__(self, name: str) -> object:
        return getattr(self.ctrl, name)

    def solve(self, state: np.ndarray, u_prev: float, y_ref: np.ndarray) -> dmc.MpcStep:
        self.calls.append((state.copy(), u_prev, y_ref.copy()))
        return self.ctrl.solve(state, u_prev, y_ref)


def controller(model: dmc.CathodeModel, horizon: int = 50, **kwargs: object) -> dmc.DoeMpc:
    return dmc.DoeMpc(model, param="V", q_I=5e4, horizon=horizon, **kwargs)


def replay(ctrl: dmc.DoeMpc, calls: list, n: int) -> np.ndarray:
    return np.array([ctrl.solve(*call).solve_time_s for call in calls[:n]])


def rebuilt(model: dmc.CathodeModel, calls: list, n: int) -> np.ndarray:
    times = []
    for call in calls[:n]:
        start = time.perf_counter()
        ctrl = controller(model)  # folds the QP, builds and canonicalises the cvxpy problem anew
        step = ctrl.solve(*call)
        times.append(time.perf_counter() - start)
        assert step.ok
    return np.array(times)


def raw_daqp(model: dmc.CathodeModel, calls: list, n: int) -> np.ndarray:
    """DAQP's own update + solve on the extracted QP; the data vectors are computed outside the timer."""
    ctrl = controller(model, backend="daqp")
    qps = []
    for call in calls[:n]:
        ctrl.solve(*call)
        qps.append(ctrl._fast.dense_qp())
    solver = daqp.Model()
    solver.settings = {**solver.settings, "primal_tol": 1e-9}
    first = qps[0]
    solver.setup(first.H, first.f, first.A, first.upper, first.lower)
    times = []
    for qp in qps:
        start = time.perf_counter()
        solver.update(f=qp.f, bupper=qp.upper, blower=qp.lower)
        _, _, exitflag, _ = solver.solve()
        times.append(time.perf_counter() - start)
        assert exitflag == 1
    return np.array(times)


def scaling(model: dmc.CathodeModel, horizons: tuple[int, ...], n_steps: int) -> pd.DataFrame:
    rows = []
    for horizon in horizons:
        for backend, steps in (("daqp", n_steps), ("cvxpy", 20)):
            tracemalloc.start()
            start = time.perf_counter()
            ctrl = controller(model, horizon=horizon, backend=backend)
            build_s = time.perf_counter() - start
            res = dmc.run_closed_loop(model, ctrl, n_steps=steps)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            t = res.solve_times_s * 1e3
            rows.append({"formulation": f"condensed, backend={backend}", "N": horizon, "steps": steps,
                         "build_s": build_s, "median_ms": np.median(t), "p95_ms": np.percentile(t, 95),
                         "max_ms": t.max(), "peak_mib": peak / 2**20, "failures": res.solver_failures})
    return pd.DataFrame(rows)


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    model = dmc.CathodeModel()
    rec = Recorder(controller(model, backend="daqp"))
    dmc.run_closed_loop(model, rec)
    calls = rec.calls
    variants = {
        "cvxpy + Clarabel, compiled once": lambda n: replay(controller(model), calls, n),
        "cvxpy + OSQP, compiled once": lambda n: replay(controller(model, solver="OSQP"), calls, n),
        "cvxpy rebuilt every step": lambda n: rebuilt(model, calls, n),
        "fast path (backend='daqp')": lambda n: replay(controller(model, backend="daqp"), calls, n),
        "raw DAQP on the extracted QP": lambda n: raw_daqp(model, calls, n),
    }
    rows = []
    for name, run in variants.items():
        t = run(STEPS[name]) * 1e3
        rows.append({"variant": name, "steps": t.size, "median_ms": np.median(t), "p95_ms": np.percentile(t, 95),
                     "max_ms": t.max()})
    latency = pd.DataFrame(rows)
    fast = latency.set_index("variant")["median_ms"]
    latency["median_vs_fast"] = latency["median_ms"] / fast["fast path (backend='daqp')"]
    latency.to_csv(OUT / "latency.csv", index=False, float_format="%.6g")
    scale = scaling(model, (25, 50, 100, 200, 400), 200)
    scale.to_csv(OUT / "scaling.csv", index=False, float_format="%.6g")
    fig, (ax_l, ax_s) = plt.subplots(1, 2, figsize=(11, 4))
    ax_l.barh(latency["variant"], latency["median_ms"], xerr=None, color="tab:blue")
    ax_l.set_xscale("log")
    ax_l.set_xlabel("median solve time per step (ms)")
    for formulation, group in scale.groupby("formulation"):
        ax_s.loglog(group["N"], group["median_ms"], "o-", label=formulation)
    ax_s.set_xlabel("horizon N")
    ax_s.set_ylabel("median solve time per step (ms)")
    ax_s.legend(fontsize=8)
    ax_s.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(OUT / "latency.png", dpi=120)
    print(latency.to_markdown(index=False, floatfmt=".4g"))
    print(scale.to_markdown(index=False, floatfmt=".4g"))


if __name__ == "__main__":
    main()
