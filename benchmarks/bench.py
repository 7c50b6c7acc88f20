"""Per-step latency of the DOE MPC's solve paths over the paper's closed loop, and scaling with the horizon.

Writes ``results/bench/latency.csv``, ``results/bench/scaling.csv``, ``results/bench/latency.png`` and prints the
tables. Every variant replays the same QPs: the states, previous commands and references met by the fast
path over the paper's V experiment (q_I = 5e4, undisturbed, 1560 samples). Slow variants use the first
``steps`` samples only (column ``steps``). ``results/bench/nlp.csv`` compares the Fisher information and the
per-step time of the NLP peer (CasADi + IPOPT, the DOE objective without convexification) with ours over the
first ``NLP_STEPS`` samples. The scaling with the horizon compares the condensed QP (both backends) with the sparse
formulation (states as variables, IPOPT); peak memory is measured as resident-set growth in a fresh process.

``python benchmarks/bench.py --controller`` (``make bench-controller``) runs only the controller rows
(``results/bench/controller.csv``): the paper step against raw DAQP, the D-, A-, E-optimal and nonlinear steps, and
a re-target (:meth:`DoeMpc.retarget`) against a rebuild; without casadi's slow rows.
"""

from __future__ import annotations

import importlib
import subprocess
import sys
import time
from pathlib import Path

import casadi
import daqp
import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

import doe_mpc_cvx as dmc

sys.path.insert(0, str(Path(__file__).parent))
from minimal_loop import sample_ratio

OUT = Path("results/bench")
STEPS = {"cvxpy + Clarabel, compiled once": 300, "cvxpy + OSQP, compiled once": 300, "cvxpy rebuilt every step": 40,
         "fast path (backend='daqp')": 1560, "raw DAQP on the extracted QP": 1560,
         "tangent method, fast path, iterations=1 (its own closed loop)": 1560,
         "tangent method, fast path, reversal_starts=3 (its own closed loop)": 300}
#: The NLP peer (about 10-50 ms per step, depending on the load) runs over the first NLP_STEPS samples of the
#: V experiment.
NLP_STEPS = 500


class Recorder:
    """Forwards to a controller and keeps every call (state, previous command, reference)."""

    def __init__(self, ctrl: dmc.DoeMpc) -> None:
        self.ctrl = ctrl
        self.calls: list[tuple[np.ndarray, float, np.ndarray]] = []

    def __getattr__(self, name: str) -> object:
        return getattr(self.ctrl, name)

    def solve(self, state: np.ndarray, u_prev: float, y_ref: np.ndarray, **_: object) -> dmc.MpcStep:
        """Records the call; the trace criterion of the V study needs no information or plan."""
        self.calls.append((state.copy(), u_prev, y_ref.copy()))
        return self.ctrl.solve(state, u_prev, y_ref)


class NlpPeer:
    """The DOE objective without the convexification, as a do-mpc user would write it, solved by IPOPT.

    CasADi ``Opti`` with inputs, states and sensitivities as variables (multiple shooting on the exact ZOH model
    and sensitivity model, eqs. 7a-7d), the concave ``-w psi**2`` information term as it is, the increment
    penalty ``r`` chosen freely (no ``r > r_min`` requirement), the same soft pressure limits with the L1 slack
    penalty, and the previous solution as initial guess. Written for the one-state cathode model.
    """

    def __init__(self, ctrl: dmc.DoeMpc, r: float) -> None:
        disc, n, ys = ctrl.disc, ctrl.horizon, ctrl.y_scale
        if disc.n_states != 1:
            raise ValueError("the NLP peer is written for the one-state cathode model")
        self.ctrl, self.r = ctrl, float(r)
        ad, bd, c = float(disc.Ad[0, 0]), float(disc.Bd[0, 0]), float(disc.C[0, 0])
        ad_th, bd_th, c_th = float(disc.Ad_th[0, 0, 0]), float(disc.Bd_th[0, 0, 0]), float(disc.C_th[0, 0, 0])
        theta, u0, y0, psi0 = float(disc.theta[0]), float(disc.u0[0]), float(disc.y0[0]), float(disc.psi0[0, 0])
        self._sx, self._sxi = ys / c, ys / (theta * c)  # states scaled so that c x and theta c xi are in kPa
        opti = casadi.Opti()
        u, x, xi, s = opti.variable(n), opti.variable(n + 1), opti.variable(n + 1), opti.variable(n)
        self._x0, self._xi0, self._u_prev = opti.parameter(), opti.parameter(), opti.parameter()
        self._ref = opti.parameter(n)
        sx, sxi = self._sx, self._sxi
        opti.subject_to([x[0] == self._x0, xi[0] == self._xi0])
        for k in range(n):
            u_dev = u[k] - u0
            opti.subject_to(x[k + 1] == ad * x[k] + bd / sx * u_dev)
            opti.subject_to(xi[k + 1] == ad_th * sx / sxi * x[k] + ad * xi[k] + bd_th / sxi * u_dev)
        y = x[1:]  # kPa deviation from y0
        psi = theta * psi0 / ys + c_th * sx * theta / ys * x[1:] + xi[1:]
        du = u - casadi.vertcat(self._u_prev, u[:-1])
        lim = ctrl.limits
        y_lo, y_hi = (lim.y_min - y0) / ys, (lim.y_max - y0) / ys
        opti.minimize(ctrl.q_R * casadi.sumsqr(y - self._ref) - ctrl.qp.w_I * casadi.sumsqr(psi)
                      + self.r * casadi.sumsqr(du) + ctrl.qp.rho * casadi.sum1(s))
        du_max = lim.du_dt_max * ctrl.dt
        opti.subject_to([opti.bounded(-du_max, du, du_max), opti.bounded(lim.u_min, u, lim.u_max), s >= 0,
                         y >= y_lo - s, y <= y_hi + s])
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-8})
        self._opti, self._u, self._du, self._s = opti, u, du, s
        self._guess: np.ndarray | None = None

    def __getattr__(self, name: str) -> object:
        return getattr(self.ctrl, name)

    def solve(self, state: np.ndarray, u_prev: np.ndarray, y_ref: np.ndarray, **_: object) -> dmc.MpcStep:
        """One IPOPT solve from the augmented state ``[dx, dxi, y~, psi~]`` (absolute states recovered); the
        closed loop's information and plan are for the D-, A-, E-criteria, not this trace criterion."""
        disc, opti = self.ctrl.disc, self._opti
        u_prev = float(np.ravel(u_prev)[0])
        x_dev = state[2] / disc.C[0, 0]
        xi_dev = (state[3] - disc.C_th[0, 0, 0] * x_dev) / disc.C[0, 0]
        opti.set_value(self._x0, x_dev / self._sx)
        opti.set_value(self._xi0, xi_dev / self._sxi)
        opti.set_value(self._u_prev, u_prev)
        opti.set_value(self._ref, self.ctrl.reference_deviation(y_ref))
        opti.set_initial(opti.x, self._guess if self._guess is not None else 0.0)
        if self._guess is None:
            opti.set_initial(self._u, u_prev)
        start = time.perf_counter()
        try:
            sol = opti.solve()
        except RuntimeError:  # IPOPT did not converge: a failed step, the closed loop applies its fallback
            self._guess = None
            status = str(opti.return_status())
            elapsed = time.perf_counter() - start
            return dmc.MpcStep(np.full(self.ctrl.horizon, np.nan), np.full(1, np.nan), False, status, float("nan"),
                               elapsed)
        elapsed = time.perf_counter() - start
        self._guess = np.asarray(sol.value(opti.x)).ravel()
        du = np.asarray(sol.value(self._du)).ravel()
        return dmc.MpcStep(du, u_prev + du[:1], True, "optimal", float(np.max(sol.value(self._s))), elapsed)


def controller(model: dmc.CathodeModel, horizon: int = 50, backend: str = "cvxpy", **kwargs: object) -> dmc.DoeMpc:
    return dmc.DoeMpc(model, param="V", q_I=5e4, horizon=horizon, backend=backend, **kwargs, convexify="fold")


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


def tangent_steps(model: dmc.CathodeModel, n: int, reversal_starts: int) -> np.ndarray:
    """Per-step solve times of the tangent V design (q_I 500, r 0.3: +145 % at 2.0 kPa) over its own closed loop
    (its plans differ from the fold's, so the fold's recorded QPs do not apply)."""
    ctrl = dmc.DoeMpc(model, param="V", q_I=200.0 if reversal_starts else 500.0, r=0.3, backend="daqp",
                      convexify="tangent", reversal_starts=reversal_starts)
    return dmc.run_closed_loop(model, ctrl, n_steps=n).solve_times_s


def raw_daqp(model: dmc.CathodeModel, calls: list, n: int) -> np.ndarray:
    """DAQP's own update + solve on the extracted QP; the data vectors are computed outside the timer."""
    ctrl = controller(model, backend="daqp")
    qps = []
    for call in calls[:n]:
        ctrl.solve(*call)
        qps.append(ctrl.dense_qp())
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


#: Formulations of the scaling figure: the condensed QP on both backends, and the sparse one (inputs, states and
#: sensitivities as variables, the dynamics as equalities) that IPOPT solves with a sparse KKT factorisation.
FORMULATIONS = ("condensed, backend=daqp", "condensed, backend=cvxpy", "sparse (states as variables), IPOPT")


def scaled_controller(model: dmc.CathodeModel, formulation: str, horizon: int) -> dmc.DoeMpc | NlpPeer:
    """The V controller of ``horizon`` in one formulation. The sparse one keeps our ``r > r_min``: its objective
    is then convex on the dynamics' subspace (the condensed QP is its reduction there), so IPOPT's optimum is the
    QP's, although the concave information term makes it non-DCP for cvxpy."""
    if formulation.startswith("sparse"):
        ctrl = controller(model, horizon=horizon)
        return NlpPeer(ctrl, ctrl.r)
    return controller(model, horizon=horizon, backend=formulation.split("=")[1])


def peak_rss_mib(formulation: str, horizon: int, steps: int) -> float:
    """Peak resident memory (MiB) of building a controller and running ``steps`` samples, above the resident
    memory before, in a fresh process (RSS also counts the C/C++ allocations of IPOPT, Clarabel and DAQP that
    tracemalloc misses)."""
    out = subprocess.run([sys.executable, __file__, "--peak-rss", formulation, str(horizon), str(steps)],
                         check=True, capture_output=True, text=True)
    return float(out.stdout.split()[-1])


def _status_kib(key: str) -> int:
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith(key))


def _print_peak_rss(formulation: str, horizon: int, steps: int) -> None:
    """Linux: ``VmHWM`` (peak RSS) is reset through ``/proc/self/clear_refs`` once the libraries are warm."""
    model = dmc.CathodeModel()
    dmc.run_closed_loop(model, scaled_controller(model, formulation, 5), n_steps=2)  # imports and solver set-up
    with open("/proc/self/clear_refs", "w") as clear:
        clear.write("5")
    before = _status_kib("VmRSS")
    dmc.run_closed_loop(model, scaled_controller(model, formulation, horizon), n_steps=steps)
    print((_status_kib("VmHWM") - before) / 1024)


def scaling(model: dmc.CathodeModel, horizons: tuple[int, ...], n_steps: int) -> pd.DataFrame:
    """Build time, per-step solve time and peak memory (a separate 5-step process) per formulation and horizon,
    and the largest difference of each formulation's currents from the fast path's over the same steps."""
    rows = []
    for horizon in horizons:
        reference_u = None
        for formulation in FORMULATIONS:
            steps = n_steps if "daqp" in formulation else 20 if horizon <= 100 else 5
            start = time.perf_counter()
            ctrl = scaled_controller(model, formulation, horizon)
            build_s = time.perf_counter() - start
            res = dmc.run_closed_loop(model, ctrl, n_steps=steps)
            reference_u = res.u_cmd if reference_u is None else reference_u
            t = res.solve_times_s * 1e3
            rows.append({"formulation": formulation, "N": horizon, "steps": steps, "build_s": build_s,
                         "median_ms": np.median(t), "p95_ms": np.percentile(t, 95), "max_ms": t.max(),
                         "peak_rss_mib": peak_rss_mib(formulation, horizon, 5), "failures": res.solver_failures,
                         "max_u_gap_vs_fast_a": float(np.max(np.abs(res.u_cmd - reference_u[:steps])))})
    return pd.DataFrame(rows)


def nlp_comparison(model: dmc.CathodeModel, n_steps: int) -> pd.DataFrame:
    """Fisher information, tracking and per-step time of ours and of the NLP peer over the first ``n_steps``."""
    fi_bench = dmc.fisher_information(model, dmc.polarization_curve(model)[:n_steps], "V")
    ours = controller(model, backend="daqp")
    runs = {"DOE MPC QP, fast path": ours,
            "NLP CasADi + IPOPT, r = ours (convex)": NlpPeer(controller(model), ours.r),
            "NLP CasADi + IPOPT, r = r_min / 2 (nonconvex)": NlpPeer(controller(model), 0.5 * ours.r_min)}
    rows = []
    for name, ctrl in runs.items():
        res = dmc.run_closed_loop(model, ctrl, n_steps=n_steps)
        t = res.solve_times_s * 1e3
        rows.append({"variant": name, "steps": n_steps, "median_ms": np.median(t), "p95_ms": np.percentile(t, 95),
                     "fisher": res.fisher, "fisher_gain_pct": 100 * (res.fisher / fi_bench - 1),
                     "tracking_rmse_kpa": res.tracking_rmse_kpa, "failures": res.solver_failures})
    return pd.DataFrame(rows)


def plot(latency: pd.DataFrame, scale: pd.DataFrame) -> plt.Figure:
    """Median latency per variant (left), and per-step time and peak memory against the horizon per formulation."""
    fig, (ax_l, ax_s, ax_m) = plt.subplots(1, 3, figsize=(16, 4))
    ax_l.barh(latency["variant"], latency["median_ms"], color="tab:blue")
    ax_l.set_xscale("log")
    ax_l.set_xlabel("median solve time per step (ms)")
    horizons = sorted(scale["N"].unique())
    for ax, column, label in ((ax_s, "median_ms", "median solve time per step (ms)"),
                              (ax_m, "peak_rss_mib", "peak memory growth, build + 5 steps (MiB)")):
        for formulation, group in scale.groupby("formulation"):
            ax.loglog(group["N"], group[column], "o-", label=formulation)
        ax.set_xticks(horizons, [str(n) for n in horizons])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("horizon N")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
    ax_s.legend(fontsize=8)
    fig.tight_layout()
    return fig


#: The controller rows (``--controller``): per-step solve times of the fast path on the cathode at N = 50 over
#: ``CONTROLLER_STEPS`` samples of each design's own closed loop (the nonlinear quadruple tank at its studies'
#: N = 20), and the adaptive design's re-target against a rebuild.
FOLD_D = "D-optimal (c, V), fold, r spectral (cathode_joint)"
CONTROLLER_DESIGNS = {
    FOLD_D: {"q_I": 5e6, "r": "spectral", "criterion": "D", "convexify": "fold"},
    "A-optimal (c, V), fold, r spectral (cathode_joint)": {"q_I": 5e6, "r": "spectral", "criterion": "A",
                                                          "convexify": "fold"},
    "E-optimal (c, V), fold, r spectral (cathode_joint)": {"q_I": 5e6, "r": "spectral", "criterion": "E",
                                                          "convexify": "fold"},
    "D-optimal (c, V), tangent": {"q_I": 30.0, "criterion": "D"},
}
CONTROLLER_STEPS = 300
#: Re-targets (and rebuilds) timed for the adaptive design's controller (the validation study's V design).
RETARGETS = 16


def paper_ratio(model: dmc.CathodeModel, calls: list, rounds: int = 5) -> dict[str, float]:
    """The paper step on the fast path against raw DAQP on the same QPs: each step's time is the smallest over
    ``rounds`` alternating replays (a loaded machine slows single steps, not the minimum)."""
    fast, raw = [], []
    for _ in range(rounds):
        fast.append(replay(controller(model, backend="daqp"), calls, len(calls)))
        raw.append(raw_daqp(model, calls, len(calls)))
    fast_ms, raw_ms = np.median(np.min(fast, axis=0)) * 1e3, np.median(np.min(raw, axis=0)) * 1e3
    return {"fast_ms": fast_ms, "raw_daqp_ms": raw_ms, "ratio": fast_ms / raw_ms}


def design_steps(model: dmc.LinearGreyBoxModel, n: int, reference: np.ndarray | None = None, horizon: int = 50,
                 **kwargs: object) -> np.ndarray:
    ctrl = dmc.DoeMpc(model, horizon=horizon, sigma=1000.0 if reference is None else None, **kwargs)
    return dmc.run_closed_loop(model, ctrl, reference=reference, n_steps=n).solve_times_s


def retarget_times(model: dmc.CathodeModel) -> tuple[np.ndarray, np.ndarray]:
    """Seconds per re-target and per rebuild of the validation study's V controller, to the same new values."""
    kwargs = {"param": "V", "q_I": 2.5e4, "horizon": 50, "sigma": 1000.0, "convexify": "fold"}
    ctrl = dmc.DoeMpc(model, **kwargs)
    values = np.linspace(0.008, 0.012, RETARGETS)
    retarget, rebuild = [], []
    for v in values:
        guess = model.with_parameters(V=float(v))
        start = time.perf_counter()
        ctrl.retarget(guess)
        retarget.append(time.perf_counter() - start)
        start = time.perf_counter()
        dmc.DoeMpc(guess, **kwargs)
        rebuild.append(time.perf_counter() - start)
    return np.array(retarget), np.array(rebuild)


#: The parts of a fold D-optimal step timed by :func:`fold_step_parts` (module, function, what it is).
FOLD_STEP_PARTS = (
    ("fastqp", "confirmed_optimum", "KKT check of the guessed working set (every step after the first)"),
    ("fastqp", "FastQp._update_matrices",
     "DAQP update with the new H, where the check failed (factorisation, products with the rows)"),
    ("penalty", "penalised_hessian",
     "H from the folded matrix (r spectral: the eigenvectors of its concave or convex side, the smaller)"),
    ("penalty", "r_min", "r_min (the folded matrix's eigenvalues)"),
    ("qp", "PredictionRows.weighted", "information rows weighted by W^(1/2)"),
    ("fastqp", "_Varying.apply", "reduced H and f from the Hessian factor"),
)


def fold_step_parts(model: dmc.CathodeModel) -> list[dict]:
    """Median time of each part of the D-optimal (c, V) fold step (cathode_joint's settings), timed at its real
    calls over a 300-step closed loop (the functions wrapped by a timer for the run)."""
    controller = importlib.import_module("doe_mpc_cvx.control.controller")
    timed: dict[str, list[float]] = {}
    originals = []
    for module_name, qualname, _ in FOLD_STEP_PARTS:
        module = importlib.import_module(f"doe_mpc_cvx.control.{module_name}")
        owner_name, _, name = qualname.rpartition(".")
        owner = getattr(module, owner_name) if owner_name else module
        original = getattr(owner, name)
        times = timed.setdefault(qualname, [])

        def timer(*args: object, _f: object = original, _t: list = times, **kwargs: object) -> object:
            start = time.perf_counter()
            try:
                return _f(*args, **kwargs)
            finally:
                _t.append(time.perf_counter() - start)

        originals.append((owner, name, original))
        setattr(owner, name, timer)
        if module_name == "penalty":  # the controller calls them by the names it imported
            originals.append((controller, name, getattr(controller, name)))
            setattr(controller, name, timer)
    try:
        design_steps(model, CONTROLLER_STEPS, **CONTROLLER_DESIGNS[FOLD_D])
    finally:
        for owner, name, original in originals:
            setattr(owner, name, original)
    return [{"variant": f"D fold step, part: {what} ({qualname})", "steps": len(timed[qualname]),
             "median_ms": np.median(timed[qualname]) * 1e3} for _, qualname, what in FOLD_STEP_PARTS]


def controller_rows(model: dmc.CathodeModel, calls: list) -> pd.DataFrame:
    """The controller's own figures (``--controller``): the paper step against raw DAQP, the several-parameter
    and nonlinear steps, and re-target against rebuild."""
    ratio = paper_ratio(model, calls)
    sample = sample_ratio()
    rows = [{"variant": "paper step, fast path (min of 5 replays per step)", "steps": len(calls),
             "median_ms": ratio["fast_ms"], "vs_raw_daqp": ratio["ratio"]},
            {"variant": "paper step, raw DAQP on the QP the fast path solved (min of 5 replays per step)",
             "steps": len(calls), "median_ms": ratio["raw_daqp_ms"], "vs_raw_daqp": 1.0},
            {"variant": "closed-loop sample, run_closed_loop (paper V design, best of 5 runs)", "steps": len(calls),
             "median_ms": sample["package_ms"], "vs_minimal_loop": sample["ratio"]},
            {"variant": "closed-loop sample, minimal Python + DAQP loop of the paper's QP, soft output limits included "
                        "(benchmarks/minimal_loop.py)",
             "steps": len(calls), "median_ms": sample["minimal_ms"], "vs_minimal_loop": 1.0}]
    assert sample["max_command_gap"] < 1e-6, sample  # the two loops must solve the same QPs
    for name, kwargs in CONTROLLER_DESIGNS.items():
        t = design_steps(model, CONTROLLER_STEPS, **kwargs) * 1e3
        rows.append({"variant": name, "steps": t.size, "median_ms": np.median(t), "p95_ms": np.percentile(t, 95)})
    rows += fold_step_parts(model)
    tank = dmc.quadruple_tank()
    reference = np.tile(tank.operating_point().y0 + np.array([1.0, -0.5]), (CONTROLLER_STEPS, 1))
    t = design_steps(tank, CONTROLLER_STEPS, reference, horizon=20, q_I=300.0, r="spectral", criterion="D",
                     convexify="fold") * 1e3
    rows.append({"variant": "D-optimal quadruple tank (nonlinear), fold, N = 20 (quadtank)", "steps": t.size,
                 "median_ms": np.median(t), "p95_ms": np.percentile(t, 95)})
    retarget, rebuild = retarget_times(model)
    rows += [{"variant": "adaptive design: ctrl.retarget(model)", "steps": retarget.size,
              "median_ms": np.median(retarget) * 1e3},
             {"variant": "adaptive design: DoeMpc(model, ...) rebuilt", "steps": rebuild.size,
              "median_ms": np.median(rebuild) * 1e3}]
    return pd.DataFrame(rows)


def recorded_calls(model: dmc.CathodeModel) -> list:
    """The (state, previous command, reference) of every step of the paper's V experiment on the fast path."""
    rec = Recorder(controller(model, backend="daqp"))
    dmc.run_closed_loop(model, rec)
    return rec.calls


def main_controller() -> None:
    """``--controller``: the controller rows only (a minute or two), written to ``results/bench/controller.csv``."""
    OUT.mkdir(parents=True, exist_ok=True)
    model = dmc.CathodeModel()
    table = controller_rows(model, recorded_calls(model))
    table.to_csv(OUT / "controller.csv", index=False, float_format="%.6g")
    print(table.to_markdown(index=False, floatfmt=".4g"))


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    model = dmc.CathodeModel()
    calls = recorded_calls(model)
    variants = {
        "cvxpy + Clarabel, compiled once": lambda n: replay(controller(model), calls, n),
        "cvxpy + OSQP, compiled once": lambda n: replay(controller(model, solver="OSQP"), calls, n),
        "cvxpy rebuilt every step": lambda n: rebuilt(model, calls, n),
        "fast path (backend='daqp')": lambda n: replay(controller(model, backend="daqp"), calls, n),
        "raw DAQP on the extracted QP": lambda n: raw_daqp(model, calls, n),
        "tangent method, fast path, iterations=1 (its own closed loop)": lambda n: tangent_steps(model, n, 0),
        "tangent method, fast path, reversal_starts=3 (its own closed loop)": lambda n: tangent_steps(model, n, 3),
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
    nlp = nlp_comparison(model, NLP_STEPS)
    nlp.to_csv(OUT / "nlp.csv", index=False, float_format="%.6g")
    plot(latency, scale).savefig(OUT / "latency.png", dpi=120)
    controller_table = controller_rows(model, calls)
    controller_table.to_csv(OUT / "controller.csv", index=False, float_format="%.6g")
    print(latency.to_markdown(index=False, floatfmt=".4g"))
    print(scale.to_markdown(index=False, floatfmt=".4g"))
    print(nlp.to_markdown(index=False, floatfmt=".4g"))
    print(controller_table.to_markdown(index=False, floatfmt=".4g"))


if __name__ == "__main__":
    if sys.argv[1:2] == ["--peak-rss"]:
        _print_peak_rss(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
    elif sys.argv[1:2] == ["--controller"]:
        main_controller()
    else:
        main()
