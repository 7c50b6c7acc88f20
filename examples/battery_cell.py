"""A lithium-ion cell on a cycler: D-optimal current for its 1-RC equivalent circuit, from noisy voltages only.

The cell (state of charge ``soc``, RC-branch voltage ``v_rc``; current ``I`` in A, discharge positive)::

    dsoc/dt = -I / (3600 Q),   dv_rc/dt = -v_rc / (R1 C1) + I / C1,   V = OCV(soc) - v_rc - R0 I

has a feedthrough (``R0 I``: the output function takes the input) and an integrator (the state of charge has no
steady state), so the model starts where the cell rests (``steady_state=False``). The design runs through an online
session that sees only the noisy terminal voltage (an extended Kalman filter estimates both states), then R0, R1 and
C1 are identified from the noisy record with their standard errors, and everything is compared with a pulse test
of the same current range and length::

    .venv/bin/python examples/battery_cell.py            # 900 samples of 1 s; writes battery_cell.png
"""

from __future__ import annotations

import sys

import numpy as np

import doe_mpc_cvx as dmc

CAPACITY_AH = 2.5
THETA = {"R0": 0.010, "R1": 0.015, "C1": 2000.0}  # ohm, ohm, F (an RC time constant of 30 s)
NOISE_V = 1e-3  # the cycler's voltage noise (standard deviation)
LIMITS = dmc.Limits(u_min=-5.0, u_max=5.0, du_dt_max=2.0, y_min=3.0, y_max=4.2)


def ocv(soc: np.ndarray) -> np.ndarray:
    """Open-circuit voltage (V) of the state of charge: smooth and increasing."""
    return 3.0 + 0.9 * soc - 0.3 * soc**2 + 0.6 * soc**3


def f(x: np.ndarray, u: np.ndarray, th: np.ndarray) -> np.ndarray:
    return np.array([-u[0] / (3600.0 * CAPACITY_AH), -x[1] / (th[1] * th[2]) + u[0] / th[2]])


def g(x: np.ndarray, u: np.ndarray, th: np.ndarray) -> np.ndarray:
    return np.array([ocv(x[0]) - x[1] - th[0] * u[0]])


def cell(soc: float = 0.6, **theta: float) -> dmc.GreyBoxModel:
    """The cell at rest at ``soc`` (no current before the start), with parameters ``theta`` (default THETA)."""
    info = dmc.ModelInfo(input_names=("I",), output_names=("V",), input_units=("A",), output_units=("mV",),
                         output_scale=(1e-3,), limits=LIMITS, sample_time_s=1.0)
    return dmc.GreyBoxModel.nonlinear(f, g, theta={**THETA, **theta}, u0=0.0, x0=[soc, 0.0], info=info,
                                      steady_state=False, vectorized=True)  # f, g broadcast over points


def pulse_test(n: int) -> np.ndarray:
    """The usual characterisation: +-5 A pulses of 10 s with 40 s rests, alternating, ``n`` samples of 1 s."""
    period = np.concatenate([np.full(10, 5.0), np.zeros(40), np.full(10, -5.0), np.zeros(40)])
    return np.resize(period, n)


def log_det(fim: np.ndarray, theta: np.ndarray) -> float:
    """log det of the relative FIM (of log theta), noise NOISE_V."""
    return float(np.linalg.slogdet(fim * np.outer(theta, theta) / NOISE_V**2)[1])


def run(n_steps: int = 900, q_I: float = 1.0, seed: int = 0) -> dict[str, object]:
    """The design through the session from noisy voltages, its identification and the pulse test's."""
    model = cell()
    params = tuple(THETA)
    theta = np.array([THETA[p] for p in params])
    ctrl = dmc.DoeMpc(model, q_R=0.0, q_I=q_I, r=1e-3, criterion="D", horizon=20, sigma=NOISE_V,
                      reversal_starts=2)  # at rest every sensitivity is 0: start the tangent off that saddle
    reference = np.full(n_steps, model.operating_point().y0[0])  # nothing to track: the limits bound the voltage
    session = ctrl.start(reference, n_steps=n_steps, measurement_noise=NOISE_V)
    rng = np.random.default_rng(seed)
    x, u_held = model.operating_point().x0, np.zeros(1)
    for _ in range(n_steps):  # the cycler: it measures the voltage, holds the current for one sample
        v = model.output(x, u=u_held)[0] + NOISE_V * rng.standard_normal(1)
        u_held = np.atleast_1d(session.step(v))
        x = model.rk4_step(x, u_held, 1.0)[0]
    session.finish(model.output(x, u=u_held)[0] + NOISE_V * rng.standard_normal(1))
    design = session.result()
    pulses = pulse_test(n_steps)
    out: dict[str, object] = {"design": design, "pulses": pulses}
    for name, u in (("design", design.u), ("pulses", pulses)):
        y, _ = dmc.output_sensitivities(model, u, params)
        y_meas = y[:, 0] + NOISE_V * rng.standard_normal(n_steps)
        fit = dmc.fit_output_error(model, u, y_meas, theta * 1.2, params, sigma=NOISE_V)
        out[f"{name}_fit"] = fit
        out[f"{name}_logdet"] = log_det(dmc.fisher_information(model, u, list(params)), theta)
    out["fi_R0"] = dmc.fisher_information(model, design.u, "R0")
    return out


def main(n_steps: int = 900) -> None:
    out = run(n_steps)
    design = out["design"]
    print(f"{n_steps} samples; failed steps {design.solver_failures}; current within "
          f"[{design.u.min():.2f}, {design.u.max():.2f}] A, voltage within [{design.y.min():.3f}, "
          f"{design.y.max():.3f}] V")
    print(f"FI of R0 {out['fi_R0']:.6g} = sum I^2 {np.sum(design.u**2):.6g} (pure feedthrough, sigma = 1 V)")
    print("| experiment | log det FIM | " + " | ".join(f"{p} (+- 1 std)" for p in THETA) + " |")
    print("|---|---|" + "---|" * len(THETA))
    for name in ("design", "pulses"):
        fit = out[f"{name}_fit"]
        cells = " | ".join(f"{v:.5g} +- {s:.2g}" for v, s in zip(fit.theta, fit.std_errors, strict=True))
        print(f"| {name} | {out[f'{name}_logdet']:.2f} | {cells} |")
    fig = design.plot(benchmark_u=out["pulses"])
    fig.savefig("battery_cell.png", dpi=110)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 900)
