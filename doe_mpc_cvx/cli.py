"""Command line: ``doe-mpc run experiments/<study>.yaml`` (also ``python -m doe_mpc_cvx run ...``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import DoeMpcError


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="doe-mpc", description="Optimal design of experiments MPC studies.")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run one or more study files and write results/<study>/")
    run.add_argument("configs", nargs="+", type=Path, help="study YAML files")
    run.add_argument("--out", type=Path, default=Path("results"), help="results root (default: results)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point; a user's mistake prints one line ``error: ...`` and returns 2, never a traceback."""
    args = _parser().parse_args(argv)
    from .config import load_study
    from .runner import run_study
    from .validation import declares_validation, load_validation_config, run_validation_study

    try:
        validations = [path for path in args.configs if declares_validation(path)]  # kind: validation
        for path in validations:
            load_validation_config(path)
        # validate every file before running any
        studies = [load_study(path) for path in args.configs if path not in validations]
        for path in validations:
            print(f"{path}: results in {run_validation_study(path, args.out)}/ (summary.csv, summary.md, figures)")
        for study in studies:
            folder = run_study(study, args.out, progress=not args.quiet)
            print(f"{study.study}: results in {folder}/ (summary.csv, summary.md, figures)")
    except DoeMpcError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished files are kept; run the same command again to continue", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
