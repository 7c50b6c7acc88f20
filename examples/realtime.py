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
    .venv/bin/python examples/realtime.py --seconds 5 --plant-dies-after 20    # the plant process crashes

The plant's end of the pipe lives in the plant process only, so its death is an end of file at once; every other
wait has a timeout (two sample periods, and the start-up time of the plant's process for its first message). A
plant that dies, falls silent or never starts stops the experiment at a safe input (the last admissible command,
the bench's to hold), with one line and exit status 1; what was measured is kept.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection

import numpy as np

import doe_mpc_cvx as dmc

DT = 0.1  # s, the cathode's sample time
Q_I = {"c": 0.06, "V": 2.5e4}  # the paper study's designs


#: Seconds the plant's process may take to start (a spawned Python importing numpy and the package).
STARTUP_TIMEOUT_S = 60.0


class PlantLostError(RuntimeError):
    """The plant process died, closed its pipe or sent nothing within the time it had."""


def plant_process(conn: Connection, n_steps: int, dt: float, deadline_s: float, noise_pa: float | None,
                  seed: int, dies_after: int | None = None) -> None:
    """The bench: the exact cathode in real time; sends ``(k, y_measured, u_applied_last)``, receives commands.
    ``dies_after``: the process exits abruptly at that sample (to try the controller's dead-peer stop)."""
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
        if k == dies_after:
            os._exit(3)  # a crash: no goodbye, no flush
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
    stopped: str | None = None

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
                 seed: int = 0, dt: float = DT, plant_dies_after: int | None = None) -> RealtimeReport:
    """Run the design for ``seconds`` of wall-clock time against the plant process; return the report (its
    ``stopped`` says why the run ended early, if it did: the record up to there is kept)."""
    n = round(seconds / dt)
    model = dmc.CathodeModel()
    ctrl = dmc.DoeMpc(model, param=param, q_I=Q_I[param], sigma=1000.0, dt=dt)
    reference = dmc.benchmark_reference(model, dt)
    session = ctrl.start(reference, n_steps=n, observer="kalman" if noise_pa else "auto",
                         measurement_noise=noise_pa)
    ours, theirs = mp.Pipe()
    plant = mp.get_context("spawn").Process(target=plant_process,
                                            args=(theirs, n, dt, deadline_s, noise_pa, seed, plant_dies_after))
    plant.start()
    theirs.close()  # the plant's end lives in the plant only: its death is an end of file here
    times: list[float] = []
    misses, plant_applied, stopped = 0, [], None
    u = float(model.u0)
    try:
        if _receive(ours, STARTUP_TIMEOUT_S, "its start") != "ready":
            raise PlantLostError("the plant process sent something else than 'ready' at its start")
        ours.send("start")
        for k_expected in range(n):
            k, y, applied = _receive(ours, 2 * dt, f"sample {k_expected}")
            start = time.perf_counter()
            u = session.step(y, u_applied=applied)
            times.append(time.perf_counter() - start)
            ours.send((k, u))
        _, y, applied = _receive(ours, 2 * dt, "the last sample")
        session.finish(y, u_applied=applied)
        misses, plant_applied = _receive(ours, 2 * dt, "its record")
    except (PlantLostError, BrokenPipeError, ConnectionResetError) as exc:
        stopped = f"{exc}; stopped at sample {session.k}, holding the last admissible command {u:.6g} A"
    finally:
        plant.join(timeout=1.0)
        if plant.is_alive():
            plant.terminate()
    if stopped is not None and session.k < 2:
        raise PlantLostError(stopped)  # nothing measured to report
    res = session.result()
    bench = dmc.fisher_information(model, dmc.polarization_curve(model, dt=dt)[: res.n_steps], param, dt=dt)
    return RealtimeReport(res, int(misses), np.array(times), np.array(plant_applied),
                          float(100.0 * (res.fisher / bench - 1.0)), stopped)


def _receive(conn: Connection, timeout_s: float, what: str) -> object:
    """The plant's next message, or :class:`PlantLostError` when none arrives within ``timeout_s`` or the pipe ended."""
    try:
        if conn.poll(timeout_s):
            return conn.recv()
    except (EOFError, OSError):
        raise PlantLostError(f"the plant process ended before {what}") from None
    raise PlantLostError(f"the plant sent nothing for {timeout_s:g} s, waiting for {what}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="wall-clock length of the run (s)")
    parser.add_argument("--param", choices=sorted(Q_I), default="V", help="designed parameter")
    parser.add_argument("--deadline-ms", type=float, default=20.0, help="command deadline after each sample (ms)")
    parser.add_argument("--noise", type=float, default=None, help="pressure-noise standard deviation (Pa)")
    parser.add_argument("--schedule", default=None, help="also write the designed current as a CSV schedule here")
    parser.add_argument("--plant-dies-after", type=int, default=None, help="the plant process crashes at this sample")
    args = parser.parse_args()
    try:
        report = run_realtime(args.seconds, args.param, args.deadline_ms / 1e3, args.noise,
                              plant_dies_after=args.plant_dies_after)
    except PlantLostError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(1)
    print(report.summary())
    if args.schedule:
        report.result.schedule(args.schedule)
        print(f"schedule written to {args.schedule}")
    if report.stopped:
        print(f"error: {report.stopped}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
