"""``doe-mpc bench`` against the simulated OPC UA bench, on loopback only (127.0.0.1, a free port), bounded in time.

The paper's V design (fold, q_I 2.5e4) runs 80 samples at 0.1 s against a ``simulate-bench`` process: every command
and every held input keeps the amplitude and rate limits, the deadline misses are reported, and when none was missed
the commands and the information are those of ``run_closed_loop`` of the same controller (the noise-free bench
is the exact cathode, in lockstep). A killed server stops the client within about one period, one line, exit 1, the
record kept; a sensor that reports a Bad status stops it too; SIGINT stops it at the safe input (written once), over
Basic256Sha256 with a user and password; a wrong endpoint, a missing node or a bad credential is one line, exit 2,
before any command is written; ``validate`` refuses a bad ``bench:`` section in one line.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import doe_mpc_cvx as dmc
from doe_mpc_cvx.cli import main
from doe_mpc_cvx.studies.bench import run_bench
from doe_mpc_cvx.studies.experiment import Experiment
from doe_mpc_cvx.studies.registry import load

pytestmark = pytest.mark.xdist_group("launcher")  # one launcher per worker (conftest); real time: one server at a time

PERIOD = 0.1
STUDY = """
study: bench_V
n_steps: {n_steps}
controller: {{param: V, q_I: 2.5e+4, r: auto, convexify: fold}}
outputs: {{timeseries: false, figures: [runs]}}
bench:
  command: ns=2;s=Bench.Current
  outputs: [ns=2;s=Bench.Pressure]
  held: ns=2;s=Bench.CurrentHeld
  period_s: {period}
{extra}"""


def _study(tmp_path: Path, n_steps: int = 80, extra: str = "", name: str = "study.yaml") -> Path:
    path = tmp_path / name
    path.write_text(STUDY.format(n_steps=n_steps, period=PERIOD, extra=extra))
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(server, text: str, timeout: float = 60.0) -> None:
    """Until the forked ``simulate-bench`` (tests/launcher.py) has printed ``text``."""
    deadline = time.monotonic() + timeout
    while text not in server.output()[0]:
        assert time.monotonic() < deadline, f"the server did not print {text!r}: {server.output()[1][-2000:]}"
        time.sleep(0.01)


@contextmanager
def _served(launcher, study: Path, port: int):
    """A ``doe-mpc simulate-bench`` process (forked by the launcher, conftest), serving once it says so."""
    server = launcher.start(study.parent, ["simulate-bench", str(study), "--port", str(port)], module="doe_mpc_cvx",
                            name="server")
    try:
        _wait_for(server, "serving study")
        yield server
    finally:
        server.kill()
        server.wait(10)


def _within_limits(u: np.ndarray) -> bool:
    path = np.concatenate([[50.0], u])  # from the operating input
    return bool(path.min() >= 0.0 and path.max() <= 350.0 and np.all(np.abs(np.diff(path)) <= 10.0 * 0.1 + 1e-9))


def test_the_paper_design_on_the_simulated_bench_is_the_simulated_closed_loop(tmp_path, launcher):
    study = _study(tmp_path)
    port, lines = _free_port(), []
    with _served(launcher, study, port):
        report = run_bench(study, f"opc.tcp://127.0.0.1:{port}", out_root=tmp_path / "out", log=lines.append)
    res, row = report.result, report.row
    assert report.exit_code == 0 and report.stopped is None and res.n_steps == 80 and row["n_commands"] == 80
    assert _within_limits(res.u_cmd) and _within_limits(res.u), "a command or a held input broke a limit"
    folder = tmp_path / "out" / "bench_V" / "bench"
    assert {p.name for p in folder.iterdir()} == {"timeseries.csv", "summary.csv", "schedule.csv", "figure.png"}
    frame, summary = pd.read_csv(folder / "timeseries.csv"), pd.read_csv(folder / "summary.csv")
    misses = int(frame["deadline_missed"].sum())
    assert row["deadline_misses"] == summary["deadline_misses"][0] == misses
    assert sum(line.startswith("warning: sample") for line in lines) == len(lines) == min(misses, 10)
    np.testing.assert_array_equal(frame["u"], res.u)  # the held inputs booked are the record's
    assert np.all(frame["command_ms"] > 0) and np.all(np.diff(frame["t_wall_s"]) > 0)
    if misses or row["held_not_commanded"]:
        pytest.skip(f"{misses} deadline misses, {row['held_not_commanded']} held inputs not the command (a loaded "
                    "machine): the bench was not in lockstep, so it is not compared with the simulation")
    exp = Experiment.from_config(load(study)[1].runs[0])
    sim = dmc.run_closed_loop(exp.model, exp.controller(), reference=exp.reference, n_steps=80)
    np.testing.assert_allclose(res.u_cmd, sim.u_cmd, rtol=1e-9, atol=0.0)
    np.testing.assert_allclose(res.u, sim.u, rtol=1e-9, atol=0.0)
    assert res.fisher == pytest.approx(sim.fisher, rel=1e-9) and res.fisher > 0
    assert row["fisher_gain_pct"] == pytest.approx(100 * (sim.fisher / row["fisher_benchmark"] - 1), rel=1e-9)


def test_a_killed_server_stops_the_client_within_about_one_period_with_the_record_kept(tmp_path, launcher):
    study = _study(tmp_path, n_steps=300)
    port, lines, killed = _free_port(), [], {}
    with _served(launcher, study, port) as server:

        def kill() -> None:
            _wait_for(server, "the first command arrived")
            time.sleep(1.0)
            killed["t"] = time.monotonic()
            server.kill()

        threading.Thread(target=kill, daemon=True).start()
        report = run_bench(study, f"opc.tcp://127.0.0.1:{port}", out_root=tmp_path / "out",
                           log=lambda line: lines.append((time.monotonic(), line)))
    errors = [(t, line) for t, line in lines if not line.startswith("warning:")]
    assert report.exit_code == 1 and len(errors) == 1, lines
    t_stop, line = errors[0]
    assert line.startswith("error: the bench at opc.tcp://127.0.0.1:") and "\n" not in line
    assert "the connection was lost" in line or "no answer within" in line, line
    # the stop itself (not a speed target): well before the 300-sample run would have ended, whatever the load
    assert t_stop - killed["t"] < 10 * PERIOD, f"stopped {t_stop - killed['t']:.3f} s after the server was killed"
    res, row = report.result, report.row
    assert 1 <= res.n_steps < 100 and row["n_commands"] in (res.n_steps, res.n_steps + 1)
    assert _within_limits(res.u_cmd)
    folder = tmp_path / "out" / "bench_V" / "bench"
    frame, summary = pd.read_csv(folder / "timeseries.csv"), pd.read_csv(folder / "summary.csv")
    assert len(frame) == row["n_commands"] and summary["n_steps"][0] == res.n_steps
    assert summary["stopped"][0] == line.removeprefix("error: ").split("; the record of")[0]
    assert (folder / "figure.png").stat().st_size > 0 and (folder / "schedule.csv").is_file()


def test_a_sensor_reporting_a_bad_status_stops_the_experiment(tmp_path):
    study = _study(tmp_path)
    port, lines = _free_port(), []
    with dmc.SimulatedBench(study, port, fail_after=5) as sim:
        report = run_bench(study, sim.endpoint, out_root=tmp_path / "out", log=lines.append)
    assert report.exit_code == 1 and len(lines) == 1
    assert "bench.outputs[0] ns=2;s=Bench.Pressure: status BadSensorFailure" in lines[0]
    assert "holding the last command" in lines[0] and "(written again)" in lines[0]
    assert report.result.n_steps == 5 and report.row["n_commands"] == 6
    frame = pd.read_csv(tmp_path / "out" / "bench_V" / "bench" / "timeseries.csv")
    assert frame["status"].iloc[-1] == "unmeasured" and np.isnan(frame["y"].iloc[-1])
    assert sim.writes == 7 and sim.last_command.tolist() == [frame["u_cmd"].iloc[-1]]  # six commands, one again


def _certificate(folder: Path) -> tuple[Path, Path]:
    from asyncua.crypto import cert_gen
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key, cert = folder / "client_key.pem", folder / "client_cert.der"
    asyncio.run(cert_gen.setup_self_signed_certificate(key, cert, "urn:doe-mpc-cvx:test-client", socket.gethostname(),
                                                       [ExtendedKeyUsageOID.CLIENT_AUTH], {}))
    return cert, key


def test_sigint_stops_a_secured_run_at_the_safe_input_with_the_record_kept(tmp_path, monkeypatch):
    cert, key = _certificate(tmp_path)
    study = _study(tmp_path, extra=f"  security: Basic256Sha256\n  certificate: {cert.name}\n"
                   f"  private_key: {key.name}\n  username: operator\n  password_env: DOE_MPC_TEST_BENCH_PASSWORD\n"
                   "  safe_input: 50.0\n")
    monkeypatch.setenv("DOE_MPC_TEST_BENCH_PASSWORD", "s3cret")
    lines = []
    with dmc.SimulatedBench(study, _free_port()) as sim:

        def interrupt() -> None:
            if sim.started.wait(30.0):
                time.sleep(0.5)
                os.kill(os.getpid(), signal.SIGINT)

        threading.Thread(target=interrupt, daemon=True).start()
        report = run_bench(study, sim.endpoint, out_root=tmp_path / "out", log=lines.append)
        time.sleep(2 * PERIOD)
        ticks = sim.ticks
    assert report.exit_code == 130 and report.interrupted and len(lines) == 1
    assert lines[0].startswith("interrupted: stopped at sample ")
    assert "holding the safe input 50 A (written)" in lines[0]
    res = report.result
    assert 2 <= res.n_steps <= 10 and report.row["n_commands"] == res.n_steps  # the last interval booked too
    assert sim.writes == res.n_steps + 1 and sim.last_command.tolist() == [50.0] and ticks > res.n_steps
    assert _within_limits(res.u_cmd)
    assert pd.read_csv(tmp_path / "out" / "bench_V" / "bench" / "timeseries.csv").shape[0] == res.n_steps


def test_what_the_bench_cannot_use_is_one_line_and_exit_2_before_any_command(tmp_path, monkeypatch, capsys):
    creds = "  username: operator\n  password_env: DOE_MPC_TEST_BENCH_PASSWORD\n"
    study = _study(tmp_path, extra=creds)
    missing = _study(tmp_path, extra=creds, name="missing.yaml")
    missing.write_text(missing.read_text().replace("Bench.Pressure", "Bench.NoSuchNode"))
    monkeypatch.setenv("DOE_MPC_TEST_BENCH_PASSWORD", "s3cret")
    with dmc.SimulatedBench(study, _free_port()) as sim:
        cases = [(study, f"opc.tcp://127.0.0.1:{_free_port()}", "s3cret", "connection refused"),
                 (missing, sim.endpoint, "s3cret", "ns=2;s=Bench.NoSuchNode: status BadNodeIdUnknown (no such node"),
                 (study, sim.endpoint, "wrong", "BadUserAccessDenied: the bench refused the credentials")]
        for path, endpoint, password, message in cases:
            monkeypatch.setenv("DOE_MPC_TEST_BENCH_PASSWORD", password)
            code = main(["bench", str(path), "--endpoint", endpoint, "--out", str(tmp_path / "out")])
            out, err = capsys.readouterr()
            assert code == 2 and out == "" and err.count("\n") == 1 and err.startswith("error: "), err
            assert message in err, err
        assert sim.writes == 0 and not sim.started.is_set()
    assert not (tmp_path / "out" / "bench_V" / "bench").exists()


@pytest.mark.parametrize("section, message", [
    ("  command: Bench.Current\n  outputs: [ns=2;s=P]\n", "bench.command = 'Bench.Current': not an OPC UA node id"),
    ("  command: ns=2;s=C\n  outputs: [ns=2;s=P, ns=2;s=Q]\n", "bench.outputs = ['ns=2;s=P', 'ns=2;s=Q']: the model "
                                                                "has 1 output"),
    ("  command: ns=2;s=C\n  outputs: [ns=2;s=C]\n", "node ns=2;s=C is named twice"),
    ("  command: ns=2;s=C\n  outputs: [ns=2;s=P]\n  safe_input: 400.0\n", "bench.safe_input = 400.0: input 1 must "
                                                                           "lie within the input limits [0, 350]"),
    ("  command: ns=2;s=C\n  outputs: [ns=2;s=P]\n  username: op\n  password: hunter2\n", "bench.password: unknown "
                                                                                          "key; allowed: certificate"),
    ("  command: ns=2;s=C\n  outputs: [ns=2;s=P]\n  security: Basic256Sha256\n", "needs the client's certificate"),
    ("  command: ns=2;s=C\n  outputs: [ns=2;s=P]\n  period_s: 0\n", "bench.period_s = 0: must be a finite number in "
                                                                    "[0.001, 3600] s"),
])
def test_validate_refuses_a_bad_bench_section_in_one_line(tmp_path, capsys, section, message):
    path = tmp_path / "bad.yaml"
    path.write_text(f"study: bad\nn_steps: 20\nbench:\n{section}")
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {path}: ") and message in err, err
    assert "hunter2" not in err


def test_validate_accepts_a_bench_section_and_a_simulated_run_ignores_it(tmp_path, capsys):
    path = _study(tmp_path, n_steps=20)
    assert main(["validate", str(path)]) == 0
    assert "ok, study 'bench_V'" in capsys.readouterr().out
    study = load(path)[1]
    assert study.bench.outputs == ("ns=2;s=Bench.Pressure",) and study.bench.period_s == PERIOD
    plain = tmp_path / "plain.yaml"
    plain.write_text(path.read_text().split("bench:")[0])
    assert load(plain)[1].runs[0].run_id() == study.runs[0].run_id()  # the section is not in a point's digest
