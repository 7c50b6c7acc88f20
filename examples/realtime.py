"""The DOE MPC against a plant in another process at wall-clock 10 Hz: the session stepping against a deadline.

The plant (the exact cathode, optionally with pressure noise) runs in its own process and keeps real time: at every
sample instant ``t_k = t_0 + k dt`` it sends the measured pressure and the current it actually held over the last
interval over a pipe, and holds the command that arrives within ``deadline_s`` of the sample; a command that comes
later is a deadline miss: the plant keeps the previous current for that interval and discards the late command
(taking it one interval late could step twice the rate limit), and says so in its next message, which the session
books as the applied input and plans the next command from. The controller process waits for each sample, calls
``session.step(y, u_applied=...)`` and sends the command. The report: deadline misses, per-step time, the Fisher
information gained over the benchmark's first samples, and whether the limits held::

    .venv/bin/python examples/realtime.py --seconds 20 --param V --noise 100
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection

import numpy as np

import doe_mpc_cvx as dmc

DT = 0.1  # s, the cathode's sample time
Q_I = {"c": 0.06, "V": 2.5e4}  # the paper study's designs


def plant_process(conn: Connection, n_steps: int, dt: float, deadline_s: float, noise_pa: float | None,
                  seed: int) -> None:
    """The bench: the exact cathode in real time; sends ``(k, y_measured, u_applied_last)``, receives commands."""
    model = dmc.CathodeModel()
    disc = dmc.discretise(model, "V", dt)
    rng = np.random.default_rng(seed)
    x, u_held = np.zeros(1), float(model.u0)
    applied, misses = [], 0
    conn.send("ready")
    conn.recv()  # "start"
    t0 = time.monotonic()
    for k in range(n_steps + 1):
        _sleep_until(t0 + k * dt)
        y = float(disc.y0[0] + disc.C[0] @ x) + (0.0 if noise_pa is None else noise_pa * rng.standard_normal())
        conn.send((k, y, applied[-1] if applied else None))
        if k == n_steps:
            break
        if conn.poll(max(0.0, t0 + k * dt + deadline_s - time.monotonic())):
            k_cmd, u_cmd = conn.recv()
            if k_cmd != k:
                raise RuntimeError(f"command for sample {k_cmd} arrived at sample {k}")
            u_held = u_cmd
        else:  # the command is late: hold the previous one and discard the late one (module docstring)
            misses += 1
            conn.recv()
        applied.append(u_held)
        x = disc.Ad @ x + disc.Bd @ (np.atleast_1d(u_held) - disc.u0)
    conn.send((misses, applied))
    conn.close()


def _sleep_until(t: float) -> None:
    while (remaining := t - time.monotonic()) > 0:
        time.sleep(min(remaining, 0.005) if remaining > 0.002 else 0.0)


@dataclass(frozen=True)
class RealtimeReport:
    """What the real-time run measured."""

    result: dmc.ClosedLoopResult
    deadline_misses: int
    step_times_s: np.ndarray
    plant_applied: np.ndarray
    fisher_gain_pct: float

    def summary(self) -> str:
        ms = self.step_times_s * 1e3
        lim = self.result.limits
        u = np.concatenate([[dmc.CathodeModel().u0], self.result.u_cmd])
        held = bool(np.all(np.abs(np.diff(u)) <= lim.du_dt_max * self.result.dt + 1e-9)
                    and u.min() >= lim.u_min and u.max() <= lim.u_max)
        return (f"{self.result.n_steps} samples at {1 / self.result.dt:g} Hz: {self.deadline_misses} deadline misses; "
                f"session.step {np.median(ms):.2f} ms median, {np.percentile(ms, 95):.2f} ms p95, "
                f"{ms.max():.2f} ms max; FI gain over the benchmark {self.fisher_gain_pct:+.1f} %; "
                f"limits held: {held}")


def run_realtime(seconds: float = 20.0, param: str = "V", deadline_s: float = 0.02, noise_pa: float | None = None,
                 seed: int = 0, dt: float = DT) -> RealtimeReport:
    """Run the design for ``seconds`` of wall-clock time against the plant process; return the report."""
    n = round(seconds / dt)
    model = dmc.CathodeModel()
    ctrl = dmc.DoeMpc(model, param=param, q_I=Q_I[param], sigma=1000.0, dt=dt)
    reference = dmc.benchmark_reference(model, dt)
    session = ctrl.start(reference, n_steps=n, observer="kalman" if noise_pa else "auto",
                         measurement_noise=noise_pa)
    ours, theirs = mp.Pipe()
    plant = mp.get_context("spawn").Process(target=plant_process, args=(theirs, n, dt, deadline_s, noise_pa, seed))
    plant.start()
    try:
        if ours.recv() != "ready":
            raise RuntimeError("the plant process did not start")
        ours.send("start")
        times = []
        for _ in range(n):
            k, y, applied = ours.recv()
            start = time.perf_counter()
            u = session.step(y, u_applied=applied)
            times.append(time.perf_counter() - start)
            ours.send((k, u))
        _, y, applied = ours.recv()
        session.finish(y, u_applied=applied)
        misses, plant_applied = ours.recv()
    finally:
        plant.join(timeout=10.0)
        if plant.is_alive():
            plant.terminate()
    res = session.result()
    bench = dmc.fisher_information(model, dmc.polarization_curve(model, dt=dt)[:n], param, dt=dt)
    return RealtimeReport(res, int(misses), np.array(times), np.array(plant_applied),
                          float(100.0 * (res.fisher / bench - 1.0)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="wall-clock length of the run (s)")
    parser.add_argument("--param", choices=sorted(Q_I), default="V", help="designed parameter")
    parser.add_argument("--deadline-ms", type=float, default=20.0, help="command deadline after each sample (ms)")
    parser.add_argument("--noise", type=float, default=None, help="pressure-noise standard deviation (Pa)")
    parser.add_argument("--schedule", default=None, help="also write the designed current as a CSV schedule here")
    args = parser.parse_args()
    report = run_realtime(args.seconds, args.param, args.deadline_ms / 1e3, args.noise)
    print(report.summary())
    if args.schedule:
        report.result.schedule(args.schedule)
        print(f"schedule written to {args.schedule}")


if __name__ == "__main__":
    main()
