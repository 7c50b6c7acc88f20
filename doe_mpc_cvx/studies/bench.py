"""A designed experiment on a test bench over OPC UA, and a simulated bench to try it on (layer 6, the study kinds).

:func:`run_bench` (``doe-mpc bench STUDY.yaml --endpoint opc.tcp://HOST:PORT``) runs one run of a ``doe`` study
against a bench through the nodes of its ``bench:`` section (:class:`~doe_mpc_cvx.studies.bench_config.BenchConfig`):
the study's model, controller, reference and ``n_steps``, stepped by an
:class:`~doe_mpc_cvx.control.session.ExperimentSession` once per period on the monotonic clock. Sample ``k`` is due
at ``t_0 + k period``: read the outputs and the input the bench holds, ``session.step(y, u_applied=held)``, write the
command. A command written later than half a period after its sample is a missed deadline: counted, logged, and
never made up by a double move, since the next command is planned and rate-limited from what the bench reports it
held (``plan_from="applied"``). What is checked before the first command (a :class:`BenchError`, one line, exit 2),
what stops a run (the safe input written once, the record kept, exit 1; SIGINT and SIGTERM: 130) and what the record
holds: docs/reliability.md, "A bench that dies or misbehaves". The record goes to ``<out>/<study>/bench/``
(:func:`write_record`), atomically.

:class:`SimulatedBench` (``doe-mpc simulate-bench STUDY.yaml --port N``) serves the study's plant on 127.0.0.1 with
the same nodes, integrated by :class:`~doe_mpc_cvx.control.simulator.ModelSimulator` once per period.

asyncua is imported when a bench is reached or served, never with this module.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..control.closed_loop import common_input_unit
from ..control.simulator import ModelSimulator
from ..errors import ConfigError, DoeMpcError, SignalError
from ..files import atomic_write, ensure_folder, prepare_study_folder
from ..maths.sensitivity import fisher_information
from .bench_config import BenchConfig, channels, check_bench
from .config import StudyConfig
from .experiment import Experiment, column

if TYPE_CHECKING:
    import pandas as pd

    from ..control.controller import DoeMpc
    from ..control.result import ClosedLoopResult
    from ..control.session import ExperimentSession

#: A command is due this fraction of a period after its sample; a later one is a missed deadline.
DEADLINE_FRACTION = 0.5
#: Seconds to connect (and, with security, to fetch the server's certificate): at least this, or ten periods.
CONNECT_TIMEOUT_S = 5.0
#: Deadline misses logged one line each; later ones are counted only.
LOGGED_MISSES = 10
#: Relative tolerance (of the input range) of "the bench holds the operating input" before the first command.
START_TOLERANCE = 1e-6
_NUMERIC = ("Double", "Float", "Int16", "Int32", "Int64", "UInt16", "UInt32", "UInt64", "Byte", "SByte")


class BenchError(DoeMpcError):
    """The bench cannot be used as the study file says (endpoint, credentials, a node); raised before any command
    is written."""


class _LostError(Exception):
    """The bench stopped answering or misbehaved during the experiment (its message says how)."""


def _quiet_asyncua() -> None:
    """asyncua logs its own view of every failure; the command reports each failure as one line instead."""
    logging.getLogger("asyncua").setLevel(logging.CRITICAL)


def _study_run(study: StudyConfig | str | Path, run: int) -> tuple[StudyConfig, BenchConfig, Experiment]:
    """The study (loaded if given by path), its ``bench:`` section checked against run ``run``'s model and input
    limits (:func:`~doe_mpc_cvx.studies.bench_config.check_bench`), and that run's experiment."""
    if not isinstance(study, StudyConfig):
        from .registry import load  # lazy: the registry imports every kind's schema; only for a study given by path

        study = load(study)[1]
    bench = getattr(study, "bench", None)
    if bench is None:
        raise ConfigError(f"{study.source}: no bench: section; add one with the command and output nodes "
                          "(README, 'On your bench')")
    if not 0 <= run < len(study.runs):
        raise ConfigError(f"--run {run}: the study has {len(study.runs)} run{'s' * (len(study.runs) > 1)} "
                          f"(0 to {len(study.runs) - 1})")
    try:
        check_bench(bench, *channels(study.runs[run]))
    except ValueError as exc:
        raise ConfigError(f"{study.source}: bench.{exc}") from None
    return study, bench, Experiment.from_config(study.runs[run])


def _describe(exc: BaseException, timeout_s: float) -> str:
    """One line for a failure of the OPC UA connection."""
    from asyncua import ua  # lazy: asyncua only when a bench is reached

    if isinstance(exc, TimeoutError):
        return f"no answer within {timeout_s:g} s"
    if isinstance(exc, ua.UaStatusCodeError):
        name = ua.StatusCode(exc.code).name
        if name in ("BadUserAccessDenied", "BadIdentityTokenInvalid", "BadIdentityTokenRejected"):
            return f"{name}: the bench refused the credentials (bench.username, the variable bench.password_env)"
        return name
    if isinstance(exc, ConnectionRefusedError):
        return "connection refused: is the bench's OPC UA server running on that host and port?"
    if isinstance(exc, ConnectionError):
        return "the connection was lost"
    if isinstance(exc, ua.UaError) and str(exc).startswith("No matching endpoints"):
        return "the server offers no endpoint with this bench.security (and the certificate it needs)"
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return f"{type(exc).__name__}: {exc}".splitlines()[0]


def _node_value(u: np.ndarray) -> float | list[float]:
    """An input as a node holds it: a Double, an array of them for several inputs."""
    return float(u[0]) if u.size == 1 else [float(v) for v in u]


def _check_endpoint(endpoint: str) -> None:
    from urllib.parse import urlparse

    url = urlparse(endpoint)
    try:
        port = url.port
    except ValueError:
        port = None
    if url.scheme != "opc.tcp" or not url.hostname or port is None:
        raise ConfigError(f"--endpoint {endpoint!r}: give the bench's server as opc.tcp://HOST:PORT")


# --- the client -------------------------------------------------------------------------------------------------
class _OpcUaBench:
    """The bench's nodes through one asyncua client; every call bounded in time."""

    def __init__(self, endpoint: str, bench: BenchConfig, n_inputs: int, period_s: float) -> None:
        from asyncua import Client, ua  # lazy: asyncua only when a bench is reached

        _quiet_asyncua()
        self.endpoint, self.bench, self.m, self.period = endpoint, bench, n_inputs, period_s
        self._ua = ua
        self._client = Client(endpoint, timeout=max(period_s, 1.0))
        self._command = ua.NodeId.from_string(bench.command)
        held = [bench.held] if bench.held is not None else []
        self._read = [ua.NodeId.from_string(node) for node in (*bench.outputs, *held)]  # the outputs, the held input
        self._names = [*(f"bench.outputs[{i}] {node}" for i, node in enumerate(bench.outputs)),
                       *(f"bench.held {node}" for node in held)]
        self._variant = ua.VariantType.Double

    async def connect(self) -> None:
        """Log in (with the section's credentials and security); :class:`BenchError` if refused or unreachable."""
        bench, client = self.bench, self._client
        timeout = max(CONNECT_TIMEOUT_S, 10 * self.period)
        if bench.username is not None:
            password = os.environ.get(bench.password_env or "")
            if password is None:
                raise BenchError(f"bench.password_env: the environment variable {bench.password_env} is not set; "
                                 "set it to the bench user's password")
            client.set_user(bench.username)
            client.set_password(password)
        try:
            if bench.security == "Basic256Sha256":
                await asyncio.wait_for(self._secure(), timeout)
            await asyncio.wait_for(client.connect(), timeout)
        except Exception as exc:
            with contextlib.suppress(Exception):
                client.disconnect_socket()
            raise BenchError(f"cannot connect to {self.endpoint}: {_describe(exc, timeout)}") from None

    async def _secure(self) -> None:
        from asyncua.crypto import security_policies, uacrypto  # lazy: asyncua only when a bench is reached
        from cryptography import x509

        cert = await uacrypto.load_certificate(str(self.bench.certificate))
        with contextlib.suppress(x509.ExtensionNotFound):  # the client's application URI is the certificate's
            names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            uris = names.get_values_for_type(x509.UniformResourceIdentifier)
            if uris:
                self._client.application_uri = uris[0]
        await self._client.set_security(security_policies.SecurityPolicyBasic256Sha256,
                                        certificate=str(self.bench.certificate),
                                        private_key=str(self.bench.private_key),
                                        mode=self._ua.MessageSecurityMode.SignAndEncrypt)

    async def check(self, u0: np.ndarray, u_range: np.ndarray) -> None:
        """Every node readable, Good and a finite number of the right size, the command node writable, and the bench
        holding the operating input ``u0`` the experiment starts from; :class:`BenchError` otherwise."""
        ua = self._ua
        try:
            _, held = await self.read()
            command = await asyncio.wait_for(self._client.uaclient.read_attributes(
                [self._command], ua.AttributeIds.Value), self.period)
            access = await asyncio.wait_for(self._client.uaclient.read_attributes(
                [self._command], ua.AttributeIds.UserAccessLevel), self.period)
            last = self._number(command[0], f"bench.command {self.bench.command}", self.m)
        except Exception as exc:
            reason = str(exc) if isinstance(exc, _LostError) else _describe(exc, self.period)
            raise BenchError(f"{self.endpoint}: {reason}") from None
        variant = command[0].Value.VariantType.name
        if variant not in ("Double", "Float"):
            raise BenchError(f"{self.endpoint}: bench.command {self.bench.command} holds a {variant}; the command is "
                             "written as a Double (or Float)")
        self._variant = command[0].Value.VariantType
        level = access[0]
        if not level.StatusCode.is_good() or not int(level.Value.Value or 0) & ua.AccessLevel.CurrentWrite.mask:
            raise BenchError(f"{self.endpoint}: bench.command {self.bench.command} is not writable for this user")
        holds = last if held is None else held
        if np.any(np.abs(holds - u0) > START_TOLERANCE * np.maximum(u_range, 1.0)):
            raise BenchError(f"{self.endpoint}: the bench holds {holds.tolist()}, the experiment starts at the "
                             f"operating input {u0.tolist()}: bring the bench there first (the first command is "
                             "rate-limited from it)")

    def _number(self, value: Any, name: str, size: int) -> np.ndarray:
        """A DataValue as ``size`` finite floats, or :class:`_LostError` naming the node."""
        status = value.StatusCode
        if status is not None and not status.is_good():
            missing = " (no such node on the server)" if status.name == "BadNodeIdUnknown" else ""
            raise _LostError(f"{name}: status {status.name}{missing}")
        variant = value.Value
        if variant is None or variant.VariantType.name not in _NUMERIC:
            kind = "nothing" if variant is None else f"a {variant.VariantType.name}"
            raise _LostError(f"{name}: holds {kind}, not a number")
        number = np.atleast_1d(np.asarray(variant.Value, dtype=float))
        if number.shape != (size,) or not np.all(np.isfinite(number)):
            raise _LostError(f"{name}: the value {variant.Value!r} is not {size} finite number{'s' * (size > 1)}")
        return number

    async def read(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The measured outputs and the held input (None without a held node), within one period."""
        p = len(self.bench.outputs)
        try:
            values = await asyncio.wait_for(self._client.uaclient.read_attributes(
                self._read, self._ua.AttributeIds.Value), self.period)
        except Exception as exc:
            raise _LostError(f"reading the outputs: {_describe(exc, self.period)}") from None
        numbers = [self._number(v, name, self.m if i == p else 1)
                   for i, (v, name) in enumerate(zip(values, self._names, strict=True))]
        return np.concatenate(numbers[:p]), (numbers[p] if len(numbers) > p else None)

    async def write(self, u: np.ndarray) -> None:
        """Write the command within one period; :class:`_LostError` if the bench does not take it."""
        ua = self._ua
        data = ua.DataValue(ua.Variant(_node_value(u), self._variant))
        try:
            status = (await asyncio.wait_for(self._client.uaclient.write_attributes(
                [self._command], [data], ua.AttributeIds.Value), self.period))[0]
        except Exception as exc:
            raise _LostError(f"writing the command: {_describe(exc, self.period)}") from None
        if not status.is_good():
            raise _LostError(f"bench.command {self.bench.command}: the bench refused the command ({status.name})")

    async def close(self) -> None:
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self._client.disconnect(), self.period)
        with contextlib.suppress(Exception):
            self._client.disconnect_socket()


# --- the experiment ---------------------------------------------------------------------------------------------
@dataclass
class _Record:
    """Per command: when its sample was read (s after the start), when the command was written (s after its sample
    instant), whether that missed the deadline, and the command itself; and how many intervals the session booked
    (each command's, once the next sample was read)."""

    t_read: list[float] = field(default_factory=list)
    command_s: list[float] = field(default_factory=list)
    missed: list[bool] = field(default_factory=list)
    commands: list[np.ndarray] = field(default_factory=list)
    booked: int = 0
    held_differs: int = 0


@dataclass(frozen=True)
class BenchReport:
    """What a bench run did: its record (None if no interval was measured), the summary row, where the files are,
    and why it stopped early (``stopped``: the line saying so; ``interrupted``: by SIGINT or SIGTERM)."""

    result: ClosedLoopResult | None
    row: dict[str, object]
    folder: Path
    stopped: str | None = None
    interrupted: bool = False

    @property
    def exit_code(self) -> int:
        """0 completed, 1 stopped by the bench, 130 interrupted."""
        return 130 if self.interrupted else 1 if self.stopped else 0

    def describe(self) -> str:
        row = self.row
        rmse = f"{row['tracking_rmse_kpa']:.3g} kPa" if "tracking_rmse_kpa" in row else f"{row['tracking_rmse']:.3g}"
        return (f"bench: {row['n_steps']} samples at {1 / float(row['period_s']):g} Hz, {row['deadline_misses']} "
                f"deadline misses, {row['solver_failures']} solver failures, FI gain {row['fisher_gain_pct']:+.1f} % "
                f"over the benchmark, tracking RMSE {rmse}; record in {self.folder}/")


class _Experiment:
    """One run of the study on the bench (see the module docstring)."""

    def __init__(self, bench: _OpcUaBench, session: ExperimentSession, ctrl: DoeMpc, period_s: float,
                 safe_input: np.ndarray | None, log: Callable[[str], None]) -> None:
        self.bench, self.session, self.ctrl, self.period = bench, session, ctrl, period_s
        self.safe_input, self.log = safe_input, log
        self.record = _Record()
        self.stop = asyncio.Event()
        u_min, u_max, _ = ctrl.limits.inputs(ctrl.n_inputs)
        self._tolerance = 1e-9 * np.where(np.isfinite(u_max - u_min), u_max - u_min, 1.0)

    async def run(self) -> tuple[str | None, bool]:
        """Run to the end or the first failure; ``(the line saying why it stopped, or None; interrupted)``."""
        session, rec, period = self.session, self.record, self.period
        t0 = time.monotonic()
        n = session.n_steps
        k = 0
        try:
            for k in range(n + 1):
                t_k = t0 + k * period
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(self.stop.wait(), max(0.0, t_k - time.monotonic()))
                if self.stop.is_set():
                    return await self._halt(k, None), True
                started = time.monotonic()
                y, held = await self.bench.read()
                if k == n:
                    self._book(y, held, finish=True)
                    break
                u = self._book(y, held, finish=False)
                rec.commands.append(u)
                rec.t_read.append(started - t0)
                await self.bench.write(u)
                written = time.monotonic() - t_k
                rec.command_s.append(written)
                rec.missed.append(written > DEADLINE_FRACTION * period)
                if rec.missed[-1]:
                    self._log_miss(k, written)
        except _LostError as exc:
            return await self._halt(k, str(exc)), False
        except Exception as exc:  # a bug must not leave the bench mid-experiment either: stop safe, keep the record
            return await self._halt(k, f"internal error: {type(exc).__name__}: {exc}".splitlines()[0]), False
        if self.safe_input is not None:
            try:
                await self.bench.write(self.safe_input)
            except _LostError as exc:
                self.log(f"warning: the safe input could not be written at the end ({exc})")
        return None, False

    def _book(self, y: np.ndarray, held: np.ndarray | None, finish: bool) -> np.ndarray:
        """Book the interval that ended (if any) with the held input; the next command unless ``finish``."""
        rec, session = self.record, self.session
        if rec.commands and held is not None and np.any(np.abs(held - rec.commands[-1]) > self._tolerance):
            rec.held_differs += 1
        try:
            if finish:
                session.finish(y, u_applied=held)
                u = rec.commands[-1]
            else:
                u = np.atleast_1d(session.step(y, u_applied=held if rec.commands else None))
        except SignalError as exc:  # a held input outside the limits: the bench is not where it should be
            raise _LostError(f"it reported {exc}") from None
        rec.booked = len(rec.commands)
        return u

    def _log_miss(self, k: int, written: float) -> None:
        count = sum(self.record.missed)
        if count <= LOGGED_MISSES:
            more = "" if count < LOGGED_MISSES else " (further misses are counted in summary.csv, not logged)"
            self.log(f"warning: sample {k}: the command was written {1e3 * written:.0f} ms after its sample, past "
                     f"its deadline of {1e3 * DEADLINE_FRACTION * self.period:.0f} ms; the next one is planned from "
                     f"the input the bench holds{more}")

    async def _halt(self, k: int, reason: str | None) -> str:
        """Stop at sample ``k``: on an interrupt, book the last interval if the bench answers; write the safe input
        once; return the line saying so (``reason``: what the bench did, None for an interrupt)."""
        rec = self.record
        if reason is None and rec.booked < len(rec.commands):
            with contextlib.suppress(_LostError):
                self._book(*await self.bench.read(), finish=True)
        target = self.safe_input if self.safe_input is not None else (rec.commands[-1] if rec.commands else None)
        if target is None:
            holding = " before any command was written"
        else:
            shown = ", ".join(f"{v:.6g}" for v in target) + f" {common_input_unit(self.ctrl.model)}".rstrip()
            what, again = ("the safe input", "") if self.safe_input is not None else ("the last command", " again")
            try:
                await self.bench.write(target)
                holding = f" holding {what} {shown} (written{again})"
            except _LostError as exc:
                why = str(exc).removeprefix("writing the command: ")
                holding = f"; {what} {shown} could not be written{again} ({why})"
        where = f"stopped at sample {k} (t = {k * self.ctrl.dt:g} s){holding}"
        return where if reason is None else f"the bench at {self.bench.endpoint}: {reason}; {where}"


def run_bench(study: StudyConfig | str | Path, endpoint: str, run: int = 0, out_root: Path | str = "results",
              force: bool = False, log: Callable[[str], None] | None = None) -> BenchReport:
    """Run one run (index ``run``) of a ``doe`` study with a ``bench:`` section on the bench at ``endpoint`` and
    write its record to ``<out_root>/<study>/bench/``.

    Raises :class:`~doe_mpc_cvx.errors.ConfigError` or :class:`BenchError` (one line) before any command is
    written; a bench lost during the experiment, or SIGINT/SIGTERM, ends it at the safe input with the record kept
    (the report's ``stopped`` and ``exit_code``).
    """
    import sys

    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    study, bench, exp = _study_run(study, run)
    _check_endpoint(endpoint)
    folder = prepare_study_folder(out_root, study.study)
    if (folder / "bench" / "summary.csv").exists() and not force:
        raise ConfigError(f"{folder / 'bench'}/ holds the record of an earlier bench run; move it away or pass "
                          "--force to overwrite it")
    ctrl = exp.controller()
    m = ctrl.n_inputs
    u_min, u_max, _ = ctrl.limits.inputs(m)
    period = bench.period_s or ctrl.dt
    noise = bench.measurement_noise
    session = ctrl.start(exp.reference, n_steps=exp.n_steps, observer="auto" if noise is None else "kalman",
                         measurement_noise=None if noise is None else np.asarray(noise, dtype=float),
                         plan_from="applied")
    safe = None if bench.safe_input is None else np.broadcast_to(np.asarray(bench.safe_input, float), (m,)).copy()
    u0 = np.atleast_1d(np.asarray(ctrl.model.operating_point().u0, dtype=float))
    stopped, interrupted, record = asyncio.run(_connect_and_run(endpoint, bench, ctrl, session, period, safe, u0,
                                                                u_max - u_min, log))
    if stopped is not None:
        log(f"{'interrupted' if interrupted else 'error'}: {stopped}; the record of {record.booked} samples is in "
            f"{folder / 'bench'}/")
    return write_record(folder, session, exp, ctrl, record, period, endpoint, stopped, interrupted)


async def _connect_and_run(endpoint: str, bench: BenchConfig, ctrl: DoeMpc, session: ExperimentSession,
                           period: float, safe: np.ndarray | None, u0: np.ndarray, u_range: np.ndarray,
                           log: Callable[[str], None]) -> tuple[str | None, bool, _Record]:
    client = _OpcUaBench(endpoint, bench, ctrl.n_inputs, period)
    try:
        await client.connect()
        await client.check(u0, u_range)
        experiment = _Experiment(client, session, ctrl, period, safe, log)
        loop, handled = asyncio.get_running_loop(), []
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, experiment.stop.set)
                handled.append(sig)
        try:
            stopped, interrupted = await experiment.run()
        finally:
            for sig in handled:
                loop.remove_signal_handler(sig)
        return stopped, interrupted, experiment.record
    finally:
        await client.close()


def write_record(folder: Path, session: ExperimentSession, exp: Experiment, ctrl: DoeMpc, record: _Record,
                 period: float, endpoint: str, stopped: str | None, interrupted: bool) -> BenchReport:
    """Write ``bench/timeseries.csv`` (one row per command: the session's record as a simulated study's
    timeseries, ``u`` the held input, and ``t_wall_s``, ``command_ms``, ``deadline_missed``; a last command whose
    interval was never measured is the last row), ``summary.csv``, ``schedule.csv`` and ``figure.png``."""
    import pandas as pd  # lazy: only to write the record

    out = ensure_folder(folder / "bench", folder)
    n = record.booked
    result = session.result() if n else None
    bench_u = np.asarray(exp.benchmark_u)[:n]
    fisher_bench = float(fisher_information(ctrl.model, bench_u, ctrl.params[0], dt=ctrl.dt)) if n else float("nan")
    fisher = float(result.fisher) if result is not None and result.fisher is not None else float("nan")
    command_ms = 1e3 * np.array(record.command_s)
    cathode = exp.config.cathode
    if result is None:
        rmse = float("nan")
    else:  # the tracking RMSE and slack columns of a simulated study of this model (kPa for the cathode)
        rmse = result.tracking_rmse_kpa if cathode else float(np.sqrt(np.mean(result.tracking_rmse_display ** 2)))
    row: dict[str, object] = {
        "run_id": exp.config.run_id(), "param": ctrl.param, "q_I": ctrl.q_I, "r": ctrl.r, "endpoint": endpoint,
        "period_s": period, "n_steps": n, "n_commands": len(record.commands),
        "fisher": fisher, "fisher_benchmark": fisher_bench,
        "fisher_gain_pct": 100.0 * (fisher / fisher_bench - 1.0) if n else float("nan"),
        column("tracking_rmse_kpa", cathode): rmse,
        column("max_slack_kpa", cathode): result.max_slack_kpa if result is not None else float("nan"),
        "deadline_misses": int(sum(record.missed)), "held_not_commanded": record.held_differs,
        "solver_failures": result.solver_failures if result is not None else 0,
        "command_ms_median": float(np.median(command_ms)) if command_ms.size else float("nan"),
        "command_ms_max": float(command_ms.max()) if command_ms.size else float("nan"),
        "stopped": stopped or "",
    }
    report = BenchReport(result, row, out, stopped, interrupted)
    atomic_write(out / "summary.csv", lambda tmp: pd.DataFrame([row]).to_csv(tmp, index=False, float_format="%.10g"),
                 root=folder)
    if result is None:
        return report
    frame = _timeseries(result, record, n, ctrl.dt)
    atomic_write(out / "timeseries.csv", lambda tmp: frame.to_csv(tmp, index=False), root=folder)  # every digit
    schedule = result.schedule()
    atomic_write(out / "schedule.csv", lambda tmp: schedule.to_csv(tmp, index=False, float_format="%.10g"),
                 root=folder)
    fig = result.plot(benchmark_u=bench_u)
    fig.set_layout_engine(None)
    atomic_write(out / "figure.png", lambda tmp: fig.savefig(tmp, dpi=120, format="png"), root=folder)
    return report


def _timeseries(result: ClosedLoopResult, record: _Record, n: int, dt: float) -> pd.DataFrame:
    import pandas as pd  # lazy: only to write the record

    frame = result.to_frame()
    frame["t_wall_s"] = record.t_read[:n]
    frame["command_ms"] = 1e3 * np.array(record.command_s[:n])
    frame["deadline_missed"] = record.missed[:n]
    if len(record.commands) > n:  # the last command was written, its interval never measured
        columns = [c for c in frame.columns if c == "u_cmd" or c.startswith("u_cmd_")]
        last = {frame.columns[0]: n * dt, **dict(zip(columns, record.commands[n], strict=True)),
                "t_wall_s": record.t_read[n], "status": "unmeasured"}
        if len(record.command_s) > n:
            last |= {"command_ms": 1e3 * record.command_s[n], "deadline_missed": record.missed[n]}
        frame = pd.concat([frame, pd.DataFrame([last])], ignore_index=True)
    return frame


# --- the simulated bench ----------------------------------------------------------------------------------------
class SimulatedBench:
    """A study's plant served as an OPC UA test bench on ``host`` (127.0.0.1), with the nodes of its ``bench:``
    section, for tests and demos.

    It starts at the model's start (outputs ``y0``, command and held input ``u0``) and integrates the plant (the
    study's ``plant`` parameters) one sample per period, holding the command clipped to the input limits. Its
    clock starts half a period after the first command arrives, so a client that writes each command within half a
    period of its sample holds it over exactly its interval; a later command is held from the next tick on, and the
    held node says so. It serves one experiment. The study's ``disturbance`` is not applied; ``noise`` adds seeded
    Gaussian noise (a standard deviation per output) to the outputs it serves; from the ``fail_after``-th sample on
    the outputs report ``BadSensorFailure``. With ``bench.username`` only that user is let in, with the password
    in the variable ``bench.password_env``; with ``security: Basic256Sha256`` the server signs and encrypts with a
    self-signed certificate (any client certificate is accepted).

    ``serve()`` runs it in the current thread until cancelled; ``with SimulatedBench(study, port) as sim:`` in a
    background thread for the block. ``started`` is set when the first command arrives, ``ticks`` counts the
    samples integrated since, ``writes`` the commands received, ``last_command`` is the latest.
    """

    def __init__(self, study: StudyConfig | str | Path, port: int, run: int = 0, noise: float | None = None,
                 seed: int = 0, host: str = "127.0.0.1", fail_after: int | None = None) -> None:
        self.study, self.bench, exp = _study_run(study, run)
        self.plant, self.limits, self.dt = exp.plant, exp.limits, exp.dt
        self.period = self.bench.period_s or self.dt
        self._sim = ModelSimulator(self.plant, (exp.config.controller.param,), self.dt)
        self.n_inputs, self.n_outputs = self._sim.u.size, self._sim.output(self._sim.x, self._sim.u).size
        self.endpoint = f"opc.tcp://{host}:{int(port)}/"
        self._password = None
        if self.bench.username is not None:
            self._password = os.environ.get(self.bench.password_env or "")
            if self._password is None:
                raise ConfigError(f"bench.password_env: the environment variable {self.bench.password_env} is not "
                                  "set; the simulated bench lets in bench.username with that password")
        self._rng = np.random.default_rng(seed)
        self._noise = noise
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Future[None] | None = None
        self._ready = threading.Event()
        self._failed: BaseException | None = None
        self._first_write = 0.0
        self._fail_after = fail_after
        self.started = threading.Event()
        self.ticks = self.writes = 0
        self.last_command: np.ndarray | None = None

    async def serve(self, ready: Callable[[], None] | None = None, started: Callable[[], None] | None = None
                    ) -> None:
        """Serve until cancelled; ``ready()`` is called once the server listens, ``started()`` when the first
        command arrives."""
        from asyncua import Server, ua  # lazy: asyncua only when a bench is served

        _quiet_asyncua()
        server = Server(user_manager=_OneUser(self.bench.username, self._password) if self._password else None)
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_server_name("doe_mpc_cvx simulated bench")
        with tempfile.TemporaryDirectory(prefix="doe-mpc-bench-") as certs:
            if self.bench.security == "Basic256Sha256":
                await self._certificate(server, Path(certs))
                server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
            else:
                server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
            server.set_identity_tokens([ua.UserNameIdentityToken if self._password else ua.AnonymousIdentityToken])
            nodes = await self._add_nodes(server)
            async with server:
                if ready is not None:
                    ready()
                await self._simulate(server, *nodes, started)

    async def _certificate(self, server: Any, folder: Path) -> None:
        import socket

        from asyncua.crypto import cert_gen  # lazy: asyncua only when a bench is served
        from cryptography.x509.oid import ExtendedKeyUsageOID

        key, cert = folder / "server_key.pem", folder / "server_cert.der"
        await cert_gen.setup_self_signed_certificate(key, cert, server.get_application_uri(), socket.gethostname(),
                                                     [ExtendedKeyUsageOID.SERVER_AUTH], {})
        await server.load_certificate(str(cert))
        await server.load_private_key(str(key))

    async def _add_nodes(self, server: Any) -> tuple[Any, list[Any], Any, asyncio.Event]:
        from asyncua import ua  # lazy: asyncua only when a bench is served

        bench = self.bench
        ids = [ua.NodeId.from_string(node) for node in (bench.command, *bench.outputs, *filter(None, [bench.held]))]
        while (count := len(await server.get_namespace_array())) <= max(node.NamespaceIndex for node in ids):
            await server.register_namespace(f"urn:doe-mpc-cvx:simulated-bench:{count}")
        sim = self._sim
        u0, y0 = sim.u.copy(), sim.output(sim.x, sim.u)

        async def variable(node_id: Any, name: str, v: np.ndarray) -> Any:
            try:
                return await server.nodes.objects.add_variable(node_id, name, _node_value(v),
                                                               varianttype=ua.VariantType.Double)
            except ua.UaStatusCodeError as exc:
                raise ConfigError(f"node {node_id.to_string()}: the simulated bench cannot serve it "
                                  f"({ua.StatusCode(exc.code).name})") from None

        command = await variable(ids[0], "Command", u0)
        await command.set_writable()
        outputs = [await variable(ids[1 + i], f"Output{i}", y0[i:i + 1]) for i in range(self.n_outputs)]
        held = await variable(ids[-1], "Held", u0) if bench.held is not None else None
        first = asyncio.Event()

        def on_write(node: Any, attr: Any, data: Any) -> None:
            node.attributes[attr].value = data
            self.writes += 1
            with contextlib.suppress(TypeError, ValueError):  # a value that is not numbers is not held (_simulate)
                self.last_command = np.atleast_1d(np.asarray(data.Value.Value, dtype=float))
            if not first.is_set():
                self._first_write = time.monotonic()
                first.set()

        server.set_attribute_value_setter(command.nodeid, on_write)
        return command, outputs, held, first

    async def _simulate(self, server: Any, command: Any, outputs: list[Any], held: Any, first: asyncio.Event,
                        started: Callable[[], None] | None) -> None:
        from asyncua import ua  # lazy: asyncua only when a bench is served

        sim = self._sim
        u_min, u_max, _ = self.limits.inputs(self.n_inputs)
        x, u = sim.x.copy(), sim.u.copy()
        await first.wait()
        self.started.set()
        if started is not None:
            started()
        tick = self._first_write + 0.5 * self.period
        failed = ua.StatusCode(ua.StatusCodes.BadSensorFailure)
        while True:
            await asyncio.sleep(max(0.0, tick - time.monotonic()))
            written = self.last_command
            if written is not None and written.shape == u.shape and np.all(np.isfinite(written)):
                u = np.clip(written, u_min, u_max)
            x, y = sim.step(x, u)
            if self._noise is not None:
                y = y + self._noise * self._rng.standard_normal(y.size)
            status = failed if self._fail_after is not None and self.ticks >= self._fail_after else None
            for i, node in enumerate(outputs):
                data = ua.DataValue(ua.Variant(float(y[i]), ua.VariantType.Double))
                await server.write_attribute_value(node.nodeid, data if status is None else ua.DataValue(
                    data.Value, StatusCode=status))
            if held is not None:
                await server.write_attribute_value(held.nodeid, ua.DataValue(ua.Variant(_node_value(u),
                                                                                        ua.VariantType.Double)))
            self.ticks += 1
            tick += self.period

    # --- in a background thread -----------------------------------------------------------------------------------
    def __enter__(self) -> SimulatedBench:
        self._thread = threading.Thread(target=self._run_thread, name="simulated-bench", daemon=True)
        self._thread.start()
        if not self._ready.wait(60.0) or self._failed is not None:
            self.__exit__()
            raise self._failed or BenchError("the simulated bench did not start within 60 s")
        return self

    def _run_thread(self) -> None:
        async def main() -> None:
            self._loop = asyncio.get_running_loop()
            self._task = asyncio.ensure_future(self.serve(self._ready.set))
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

        try:
            asyncio.run(main())
        except BaseException as exc:  # reported by __enter__ (a port in use, a node it cannot serve)
            self._failed = exc
            self._ready.set()

    def __exit__(self, *exc_info: object) -> None:
        if self._loop is not None and self._task is not None and not self._loop.is_closed():
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._task.cancel)
        if self._thread is not None:
            self._thread.join(10.0)


class _OneUser:
    """An asyncua user manager letting in one user name with one password."""

    def __init__(self, username: str | None, password: str | None) -> None:
        self._username, self._password = username, password

    def get_user(self, iserver: Any, username: str | None = None, password: str | None = None,
                 certificate: Any = None) -> Any:
        from asyncua.crypto.permission_rules import User, UserRole  # lazy: asyncua only when a bench is served

        if username == self._username and password == self._password:
            return User(role=UserRole.User)
        return None


def serve_simulated_bench(study: StudyConfig | str | Path, port: int, run: int = 0, noise: float | None = None,
                          seed: int = 0, fail_after: int | None = None, log: Callable[[str], None] = print) -> int:
    """``doe-mpc simulate-bench``: serve until SIGINT or SIGTERM; 0."""
    sim = SimulatedBench(study, port, run, noise, seed, fail_after=fail_after)
    bench = sim.bench

    def ready() -> None:
        log(f"serving study {sim.study.study!r} on {sim.endpoint}: command {bench.command}, outputs "
            f"{', '.join(bench.outputs)}{f', held {bench.held}' if bench.held else ''}, one sample every "
            f"{sim.period:g} s from the first command; Ctrl-C stops it")

    async def main() -> None:
        task = asyncio.ensure_future(sim.serve(ready, lambda: log("the first command arrived: simulating")))
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, task.cancel)
        with contextlib.suppress(asyncio.CancelledError):
            await task

    try:
        asyncio.run(main())
    except OSError as exc:
        raise BenchError(f"{sim.endpoint}: cannot serve there ({exc.strerror or exc})") from None
    return 0
