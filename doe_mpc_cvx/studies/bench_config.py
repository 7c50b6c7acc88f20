"""The ``bench:`` section of a ``doe`` study file: the OPC UA nodes of a test bench (layer 6, the study kinds).

``doe-mpc bench STUDY.yaml --endpoint opc.tcp://HOST:PORT`` (:mod:`~doe_mpc_cvx.studies.bench`) runs one experiment of
the study against a bench through these nodes; everything else (model, controller, reference, ``n_steps``) is the
study's. The section is checked when the file is read, without connecting (``doe-mpc validate``): node ids, that the
outputs are as many as the model's, ``safe_input`` within every run's input limits, credentials given as the *name*
of an environment variable, certificate files that exist. Imports no controller, solver or OPC UA library (a
registered model is built to count its channels, as the ``doe`` kind's own checks do).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, Field, ValidationInfo, field_validator, model_validator

from .bounds import CrossFieldError, number
from .schema import Strict, one_line

_NODE_ID = re.compile(r"^(?:ns=\d{1,5};)?(?:i=\d{1,10}|s=[^\x00-\x1f]{1,512}|b=[A-Za-z0-9+/=]{1,1024}"
                      r"|g=[0-9A-Fa-f]{8}(?:-[0-9A-Fa-f]{4}){3}-[0-9A-Fa-f]{12})$")


def _node_id(value: Any) -> Any:
    if not isinstance(value, str) or not _NODE_ID.match(value):
        raise ValueError("not an OPC UA node id: write it as ns=<index>;s=<name> or ns=<index>;i=<number> "
                         "(g=<guid>, b=<base64> also), e.g. ns=2;s=Bench.Command")
    return value


#: An OPC UA node id in its string form (``ns=2;s=Bench.Command``; ``nsu=`` URIs are not taken).
NodeIdText = Annotated[str, BeforeValidator(_node_id)]
#: A value in the model's input or output units: any finite number (the limits are checked with the run).
_Value = number(-1e300, 1e300)
_Sigma = number(0.0, 1e300, low_open=True)
EnvName = Annotated[str, Field(strict=True, pattern=r"^[A-Za-z_][A-Za-z0-9_]{0,127}$")]
UserName = Annotated[str, Field(strict=True, min_length=1, max_length=256, pattern=r"^[^\x00-\x1f]+$")]


class BenchConfig(Strict):
    """Where the bench takes its command and reports its outputs, its period and how to log in.

    ``command``: the node the command is written to (a Double, an array of them for several inputs); ``outputs``:
    the nodes read as the measured outputs, in the model's output order; ``held``: a node reporting the input the
    bench actually holds (default: the last command written); ``period_s``: the wall-clock time of one sample
    (default the model's sample time); ``measurement_noise``: the outputs' noise, a standard deviation for every
    output or one per output in output units (then the state is Kalman-filtered); ``username`` with
    ``password_env``, the name of the environment variable holding the password (never the password itself);
    ``security``: ``None`` or ``Basic256Sha256`` (sign and encrypt) with the client's ``certificate`` and
    ``private_key`` files (relative to the study file); ``safe_input``: the input written when the experiment
    stops early or ends (default: hold the last command).
    """

    command: NodeIdText
    outputs: tuple[NodeIdText, ...] = Field(min_length=1, max_length=100)
    held: NodeIdText | None = None
    period_s: number(1e-3, 3600.0, "s", optional=True) = None
    measurement_noise: _Sigma | tuple[_Sigma, ...] | None = None
    username: UserName | None = None
    password_env: EnvName | None = None
    security: Annotated[Literal["None", "Basic256Sha256"],
                        BeforeValidator(lambda v: "None" if v is None else v)] = "None"  # YAML null: no security
    certificate: Path | None = None
    private_key: Path | None = None
    safe_input: _Value | tuple[_Value, ...] | None = None

    @field_validator("certificate", "private_key")
    @classmethod
    def _existing_file(cls, path: Path | None, info: ValidationInfo) -> Path | None:
        if path is None:
            return None
        path = (Path((info.context or {}).get("base_dir", ".")) / path.expanduser()).resolve()
        if not path.is_file():
            raise ValueError(f"no such file {path} (a PEM or DER file, relative to the study file)")
        return path

    @model_validator(mode="after")
    def _consistent(self) -> BenchConfig:
        nodes = [self.command, *self.outputs, *([self.held] if self.held else [])]
        twice = sorted({node for node in nodes if nodes.count(node) > 1})
        if twice:
            raise CrossFieldError("outputs", list(self.outputs), f"node {twice[0]} is named twice among command, "
                                  "outputs and held; give each its own node")
        if (self.username is None) != (self.password_env is None):
            raise CrossFieldError("password_env", self.password_env, "give username and password_env together "
                                  "(password_env is the NAME of the environment variable holding the password)")
        files = self.certificate is not None, self.private_key is not None
        if self.security == "None" and any(files):
            raise CrossFieldError("security", self.security, "certificate and private_key are for security: "
                                  "Basic256Sha256; remove them or set the security")
        if self.security == "Basic256Sha256" and not all(files):
            raise CrossFieldError("security", self.security, "Basic256Sha256 needs the client's certificate and "
                                  "private_key files")
        return self


def check_bench(bench: BenchConfig, n_inputs: int, n_outputs: int, u_min: Sequence[float],
                u_max: Sequence[float]) -> None:
    """The section against a model of ``n_inputs`` and ``n_outputs`` and its input limits (one per input): as many
    output nodes and noise levels as outputs, ``safe_input`` one value (or one per input) within the limits;
    :class:`~doe_mpc_cvx.studies.bounds.CrossFieldError` naming the key."""
    if len(bench.outputs) != n_outputs:
        raise CrossFieldError("outputs", list(bench.outputs), f"the model has {n_outputs} output"
                              f"{'s' * (n_outputs > 1)}: give one node per output, in the model's output order")
    noise = bench.measurement_noise
    if isinstance(noise, tuple) and len(noise) != n_outputs:
        raise CrossFieldError("measurement_noise", list(noise), f"give one standard deviation for every output, "
                              f"or one per output ({n_outputs})")
    if bench.safe_input is None:
        return
    safe = bench.safe_input if isinstance(bench.safe_input, tuple) else (bench.safe_input,) * n_inputs
    if len(safe) != n_inputs:
        raise CrossFieldError("safe_input", list(safe), f"give one value, or one per input ({n_inputs})")
    for j, (value, a, b) in enumerate(zip(safe, u_min, u_max, strict=True)):
        if not float(a) <= value <= float(b):
            raise CrossFieldError("safe_input", bench.safe_input, f"input {j + 1} must lie within the input "
                                  f"limits [{float(a):g}, {float(b):g}] of the study")


def channels(point: Any) -> tuple[int, int, tuple[float, ...], tuple[float, ...]]:
    """A ``doe`` point's numbers of inputs and outputs and its input limits ``u_min``, ``u_max`` (one per input):
    the cathode's from its ``limits``, a registered model's from the model built (no controller)."""
    if getattr(point, "cathode", True):
        return 1, 1, (point.limits.u_min,), (point.limits.u_max,)
    from .config import model_parts  # lazy: config imports this module for its field type (an import cycle)

    parts = model_parts(point)
    op = parts.model.operating_point()
    u_min, u_max, _ = parts.limits.inputs(op.u0.size)
    return op.u0.size, op.y0.size, tuple(map(float, u_min)), tuple(map(float, u_max))


def with_bench(parse: Callable[[Any, Path], Any]) -> Callable[[Any, Path], Any]:
    """The ``doe`` kind's parser ``parse(raw, path)`` taking an optional ``bench:`` section: the study without it is
    parsed as before, the section is validated (:class:`BenchConfig`, then :func:`check_bench` against the
    :func:`channels` of every run) and set as the study's ``bench``."""

    def parse_with_bench(raw: Any, path: Path | str = "<config>") -> Any:
        path = Path(path)
        section = raw.get("bench") if isinstance(raw, dict) else None
        study = parse({k: v for k, v in raw.items() if k != "bench"} if isinstance(raw, dict) else raw, path)
        if section is None:
            return study
        from .config import validated  # lazy: config imports this module for its field type (an import cycle)

        bench = validated(BenchConfig, section, path, "bench", base_dir=path.parent)
        distinct: dict[str, Any] = {}  # the points of a sweep share their model and limits: each pair built once
        for run in study.runs:
            distinct.setdefault(repr((run.model, run.limits)), run)
        for run in distinct.values():
            found = channels(run)
            with one_line(f"{path}: bench."):
                check_bench(bench, *found)
        return study.model_copy(update={"bench": bench})

    return parse_with_bench
