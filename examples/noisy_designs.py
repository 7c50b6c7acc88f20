"""The paper's c and V designs with measurement noise in the loop, with and without the Kalman filter.

Every run is the full 1560-sample experiment on the exact cathode; the controller sees the pressure plus white noise
of 100 Pa or 1 kPa, and gets its state either by inverting the noisy pressure (``observer="output"``, no filter) or
from the Kalman filter with an integrated output disturbance (``observer="kalman"``). The gain is the Fisher
information of the current actually applied (exact sensitivities of the plant) over the polarization-curve
benchmark; the RMSE is of the plant's true pressure. Prints a markdown table::

    .venv/bin/python examples/noisy_designs.py
"""

from __future__ import annotations

import numpy as np

import doe_mpc_cvx as dmc

DESIGNS = {"c": 0.06, "V": 2.5e4}  # q_I of experiments/paper.yaml (sigma 1 kPa, r auto)
NOISE_PA = (100.0, 1000.0)


def limit_excess(res: dmc.ClosedLoopResult) -> float:
    """Largest excess of the commanded current over its amplitude and rate limits (A), 0 when they hold (to 1e-9 A,
    the round-off of summing the moves)."""
    lim = res.limits
    u = np.concatenate([[dmc.CathodeModel().u0], res.u_cmd])
    rate = np.max(np.abs(np.diff(u))) - lim.du_dt_max * res.dt
    excess = float(max(0.0, rate, lim.u_min - u.min(), u.max() - lim.u_max))
    return 0.0 if excess < 1e-9 else excess


def row(param: str, noise: float | None, observer: str, bench: float) -> str:
    model = dmc.CathodeModel()
    ctrl = dmc.DoeMpc(model, param=param, q_I=DESIGNS[param], sigma=1000.0)
    res = dmc.run_closed_loop(model, ctrl, noise=noise, seed=0, observer=observer)
    gain = 100.0 * (res.fisher / bench - 1.0)
    noise_label = "none (state measured)" if noise is None else f"{noise:g} Pa"
    filt = "-" if noise is None else ("Kalman" if observer == "kalman" else "none")
    return (f"| {param} | {noise_label} | {filt} | {gain:+.1f} % | {res.tracking_rmse_kpa:.2f} | "
            f"{res.y.max() / 1000:.1f} | {limit_excess(res):.1g} | {res.solver_failures} |")


def main() -> None:
    model = dmc.CathodeModel()
    u_bench = dmc.polarization_curve(model)
    print("| design | noise | filter | FI gain | RMSE (kPa) | max p_ca (kPa) | limit excess (A) | failed steps |")
    print("|---|---|---|---|---|---|---|---|")
    for param in DESIGNS:
        bench = dmc.fisher_information(model, u_bench, param)
        print(row(param, None, "auto", bench))
        for noise in NOISE_PA:
            for observer in ("output", "kalman"):
                print(row(param, noise, observer, bench))


if __name__ == "__main__":
    main()
