"""Command line: ``doe-mpc run|validate|show|bench|simulate-bench`` (also ``python -m doe_mpc_cvx ...``).

``run CONFIG...`` validates every file, then runs each study (cached points are reused); ``validate CONFIG...``
checks files and every point's controller without running; ``show STUDY_OR_PATH`` prints a study's summary table;
``bench CONFIG --endpoint opc.tcp://HOST:PORT`` runs one run of a ``doe`` study on a test bench over OPC UA through
the nodes of its ``bench:`` section, and ``simulate-bench CONFIG --port N`` serves the study's model as such a
bench on 127.0.0.1 (:mod:`~doe_mpc_cvx.studies.bench`).
``--models PATH.py`` (each command, repeatable: a Python file or an importable module) loads the code that registers
the model kinds a study file names (:func:`~doe_mpc_cvx.models.registry.load_models`); the person running the
command names it, a study file never names code to import.

Exit status: 0 when everything ran; 1 when some points failed or were refused (everything computed is written,
and each distinct reason is printed once, ``error: <study>: <n> point(s): <reason>``); 2 for a user's mistake
(a config file, ``--out``, a study folder), printed as one line ``error: ...`` before anything runs, never a
traceback; 130 when interrupted. ``bench`` exits 1 when the bench stopped answering or misbehaved during the
experiment (it stops at the safe input, one line, the record kept) and 2 for a bench it cannot use before any
command is written (endpoint, credentials, a node). Warnings (a discarded cache entry, an ill-conditioned
Hessian) are one line each, ``warning: ...``.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path
from typing import TextIO

from .errors import CacheEntryWarning, ConfigError, DoeMpcError, OutputPathError
from .files import check_study_name, prepare_out_root, prepare_study_folder
from .models.registry import load_models
from .studies.registry import STUDY_KINDS, load, show_table
from .workers import pool_on_demand, remembered_interrupts


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="doe-mpc", description="Optimal design of experiments MPC studies.")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run study files and write results/<study>/")
    validate = sub.add_parser("validate", help="check study files and every point's controller without running")
    show = sub.add_parser("show", help="print a study's summary table")
    bench = sub.add_parser("bench", help="run one experiment of a doe study on a test bench over OPC UA")
    simulate = sub.add_parser("simulate-bench", help="serve a study's model as an OPC UA bench on 127.0.0.1")
    for command in (run, validate):
        command.add_argument("configs", nargs="+", type=Path, help="study YAML files")
    show.add_argument("target", help="a study name, its results folder, its summary.csv or its YAML file")
    for command in (bench, simulate):
        command.add_argument("config", type=Path, help="a doe study YAML file with a bench: section")
    bench.add_argument("--endpoint", required=True, help="the bench's OPC UA server, opc.tcp://HOST:PORT")
    bench.add_argument("--run", type=int, default=0, help="index of the study's run to run (default 0, the first)")
    for command in (run, show, bench):
        command.add_argument("--out", type=Path, default=Path("results"), help="results root (default: results)")
    run.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                     help="local worker processes (default: number of cores)")
    run.add_argument("--force", action="store_true", help="recompute every point, ignoring the cache")
    run.add_argument("--executor", choices=("local", "dask"), default="local",
                     help="local cores (default) or a Dask distributed cluster")
    run.add_argument("--scheduler", help="Dask scheduler address for --executor dask, e.g. tcp://host:8786")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    bench.add_argument("--force", action="store_true", help="overwrite the record of an earlier bench run")
    simulate.add_argument("--port", type=int, required=True, help="TCP port to serve on")
    simulate.add_argument("--run", type=int, default=0, help="index of the study's run whose plant to serve")
    simulate.add_argument("--noise", type=float, default=None, help="output noise standard deviation (output units)")
    simulate.add_argument("--seed", type=int, default=0, help="seed of the output noise")
    simulate.add_argument("--fail-after", type=int, default=None, metavar="N",
                          help="from the N-th sample on the outputs report BadSensorFailure (to try the stop)")
    for command in sub.choices.values():
        command.add_argument("--models", action="append", default=[], metavar="PATH.py",
                             help="a Python file or importable module registering model kinds (repeatable)")
    return parser


def _run(args: argparse.Namespace) -> int:
    loaded = [load(path) for path in args.configs]  # validate every file before running any
    from .studies.runner import RunOptions  # lazy: the runner loads the controller, after the files passed
    check_output_folders(args.out, [(path, study.study) for path, (_, study) in zip(args.configs, loaded,
                                                                                    strict=True)])
    options = RunOptions(out_root=args.out, jobs=args.jobs, executor=args.executor, scheduler=args.scheduler,
                         force=args.force, progress=not args.quiet)
    reasons: list[str] = []
    with ExitStack() as stack:
        if args.executor == "local" and args.jobs > 1:  # one pool for every study, started at its first task
            options = replace(options, pool=stack.enter_context(pool_on_demand(args.jobs)))
        for kind, study in loaded:
            report = kind.run(study, options)
            print(report.describe(study.study))
            for note, count in report.reasons(report.warnings):  # a point that ran and says more than its numbers
                print(f"warning: {study.study}: {count} point{'s' * (count > 1)}: {note}", file=sys.stderr)
            reasons += [f"{study.study}: {count} point{'s' * (count > 1)}: {error}"
                        for error, count in report.reasons()]
    for line in reasons:
        print(f"error: {line}", file=sys.stderr)
    return 1 if reasons else 0


def check_output_folders(out_root: Path, studies: list[tuple[Path, str]]) -> None:
    """Before anything runs: ``--out`` usable, no study name twice, every study folder usable
    (:func:`~doe_mpc_cvx.files.prepare_study_folder`); one-line errors."""
    for path, name in studies:
        try:
            check_study_name(name)
        except OutputPathError as exc:
            raise OutputPathError(f"{path}: {exc}") from None
    prepare_out_root(out_root)
    seen: dict[str, Path] = {}
    for path, name in studies:
        if name in seen:
            twice = "is given twice" if seen[name] == path else f"and {seen[name]} both have study: {name!r}"
            raise ConfigError(f"{path} {twice}: their results would overwrite each other in {out_root / name}/; "
                              "give each study file its own study name")
        seen[name] = path
    for _, name in studies:
        prepare_study_folder(out_root, name)


def _validate(args: argparse.Namespace) -> int:
    problems = []
    for path in args.configs:
        kind, study = load(path)
        found = [line if line.startswith(f"{path}: ") else f"{path}: {line}" for line in kind.check(study)]
        problems += found
        if not found:
            points = getattr(study, 'runs', None) or getattr(study, 'designs', ())
            print(f"{path}: ok, study {study.study!r}, {len(points)} points")
    for line in problems:
        print(f"error: {line}", file=sys.stderr)
    return 2 if problems else 0


def _show(args: argparse.Namespace) -> int:
    """The ``summary.csv`` of a study given by name, results folder, the CSV itself or the study's YAML file (which
    also gives its kind's table layout)."""
    path, kind = Path(args.target), None
    if path.suffix in (".yaml", ".yml"):
        kind, study = load(path)
        path = args.out / study.study / "summary.csv"
    elif path.suffix != ".csv":
        path = (path if path.is_dir() else args.out / args.target) / "summary.csv"
    if not path.is_file():
        raise ConfigError(f"{path}: no summary table; run the study first (doe-mpc run <study>.yaml)")
    import pandas as pd  # lazy: half a second of import, only for `show`

    table = pd.read_csv(path, keep_default_na=False, na_values=[""])
    print(show_table(table, path, kind))
    return 0


def _doe_study(path: Path) -> object:
    kind, study = load(path)
    if kind.parse is not STUDY_KINDS["doe"].parse:
        raise ConfigError(f"{path}: kind = {study.kind!r}: a bench runs a doe study (kind: doe)")
    return study


def _bench(args: argparse.Namespace) -> int:
    study = _doe_study(args.config)
    from .studies.bench import run_bench  # lazy: the controller, pandas and asyncua, only for this command

    report = run_bench(study, args.endpoint, run=args.run, out_root=args.out, force=args.force)
    if report.stopped is None:
        print(report.describe())
    return report.exit_code


def _simulate_bench(args: argparse.Namespace) -> int:
    study = _doe_study(args.config)
    from .studies.bench import serve_simulated_bench  # lazy: the model, pandas and asyncua, only for this command

    return serve_simulated_bench(study, args.port, run=args.run, noise=args.noise, seed=args.seed,
                                 fail_after=args.fail_after, log=lambda line: print(line, flush=True))


COMMANDS = {"run": _run, "validate": _validate, "show": _show, "bench": _bench, "simulate-bench": _simulate_bench}


def _one_line_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                      file: TextIO | None = None, line: str | None = None) -> None:
    """Show a warning as one line ``warning: ...`` (no source location: a user has nothing to do with it)."""
    print(f"warning: {str(message).splitlines()[0] if str(message) else category.__name__}",
          file=file or sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point; a user's mistake prints one line ``error: ...`` and returns 2, never a traceback."""
    args = _parser().parse_args(argv)
    try:
        with warnings.catch_warnings(), remembered_interrupts():
            warnings.showwarning = _one_line_warning
            warnings.simplefilter("always", CacheEntryWarning)  # every discarded entry is reported
            for spec in args.models:  # before any study file is read: they name the kinds these register
                load_models(spec)
            return COMMANDS[args.command](args)
    except DoeMpcError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the file system refused a read or write (full disk, permissions, a folder in the way)
        path = exc.filename2 or exc.filename  # os.replace(tmp, target): the target is filename2
        where = f"{path}: " if path else ""
        print(f"error: {where}{exc.strerror or type(exc).__name__}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished points are cached; run the same command again to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
