"""A fed-batch bioreactor: D-optimal feed for the Monod parameters mu_max and K_s, from noisy biomass readings.

Biomass ``X`` and substrate ``S`` (g/L) in a volume ``V`` (L), fed at ``F`` (L/h) with substrate at ``S_F`` g/L::

    dX/dt = mu X - F X / V,   dS/dt = -mu X / Y + F (S_F - S) / V,   dV/dt = F,   mu = mu_max S / (K_s + S)

A batch process has no steady state: the model starts where the batch starts (``steady_state=False``), its time
is in hours (``ModelInfo(time_unit="h")``: ``dt``, the rates and the tables' time columns), and there is nothing
to track (``q_R = 0``). The design runs through an online session that sees only noisy biomass readings (an
extended Kalman filter estimates the substrate and volume) and is compared with every constant feed of the same
range in log det FIM::

    .venv/bin/python examples/fed_batch.py              # 12 h in samples of 6 min; writes fed_batch.png
"""

from __future__ import annotations

import sys

import numpy as np

import doe_mpc_cvx as dmc

THETA = {"mu_max": 0.4, "K_s": 0.5}  # 1/h, g/L
YIELD, S_FEED = 0.5, 20.0  # g biomass per g substrate; g/L substrate in the feed
START = [0.5, 2.0, 1.0]  # X (g/L), S (g/L), V (L): the inoculated batch
NOISE = 0.02  # g/L, the biomass reading's standard deviation
DT_H = 0.1  # h
LIMITS = dmc.Limits(u_min=0.0, u_max=1.0, du_dt_max=2.0)  # L/h, L/h per h


def f(x: np.ndarray, u: np.ndarray, th: np.ndarray) -> np.ndarray:
    mu = th[0] * x[1] / (th[1] + x[1])
    dilution = u[0] / x[2]
    return np.array([mu * x[0] - dilution * x[0], -mu * x[0] / YIELD + dilution * (S_FEED - x[1]), u[0]])


def g(x: np.ndarray, th: np.ndarray) -> np.ndarray:
    return x[:1]


def reactor(**theta: float) -> dmc.GreyBoxModel:
    """The batch at its start (no feed before it), with parameters ``theta`` (default THETA)."""
    info = dmc.ModelInfo(input_names=("F",), output_names=("X",), input_units=("L/h",), output_units=("g/L",),
                         limits=LIMITS, sample_time_s=DT_H, time_unit="h")
    return dmc.GreyBoxModel.nonlinear(f, g, theta={**THETA, **theta}, u0=0.0, x0=START, info=info,
                                      steady_state=False, vectorized=True)  # f, g broadcast over points


def log_det(model: dmc.GreyBoxModel, u: np.ndarray) -> float:
    """log det of the relative FIM (of log theta) of an experiment, noise NOISE."""
    fim = dmc.fisher_information(model, u, list(THETA), sigma=NOISE, relative=True)
    return float(np.linalg.slogdet(fim)[1])


def run(n_steps: int = 120, seed: int = 0) -> dict[str, object]:
    """The design through the session from noisy biomass readings, and the constant feeds of the same range."""
    model = reactor()
    ctrl = dmc.DoeMpc(model, q_R=0.0, q_I=1.0, r=1e-3, criterion="D", horizon=20, reversal_starts=2, sigma=NOISE)
    reference = np.full(n_steps, START[0])  # unused (q_R = 0): the design only gathers information
    session = ctrl.start(reference, n_steps=n_steps, measurement_noise=NOISE)
    rng = np.random.default_rng(seed)
    x = np.array(START)
    for _ in range(n_steps):  # the reactor: a biomass reading, then the feed held for one sample
        u = np.atleast_1d(session.step(model.output(x)[0] + NOISE * rng.standard_normal(1)))
        x = model.rk4_step(x, u, DT_H)[0]
    session.finish(model.output(x)[0] + NOISE * rng.standard_normal(1))
    design = session.result()
    feeds = np.linspace(LIMITS.u_min, LIMITS.u_max, 11)
    return {"design": design, "design_logdet": log_det(model, design.u),
            "constant_logdet": {float(q): log_det(model, np.full(n_steps, q)) for q in feeds}}


def main(n_steps: int = 120) -> None:
    out = run(n_steps)
    design = out["design"]
    print(f"{n_steps} samples of {DT_H:g} h; failed steps {design.solver_failures}; feed within "
          f"[{design.u.min():.3f}, {design.u.max():.3f}] L/h")
    print(f"| feed | log det FIM (mu_max, K_s) |\n|---|---|\n| D-optimal design | {out['design_logdet']:.2f} |")
    for q, value in out["constant_logdet"].items():
        print(f"| constant {q:.3f} L/h | {value:.2f} |")
    design.plot().savefig("fed_batch.png", dpi=110)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 120)
