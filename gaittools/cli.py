"""The ``gaittools`` console script (pyproject: ``gaittools = "gaittools.cli:main"``).

Subcommands:

- ``gaittools personalize --checkpoint … --participant-dir … --out …`` — personalize a pre-trained
  model for one participant (:mod:`gaittools.personalize`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (2 on a usage or input error, printed as one line)."""
    from gaittools import personalize

    parser = argparse.ArgumentParser(prog="gaittools", description="gait-phase estimation tools")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("personalize", help="Stage 1 + Stage 2 personalization of one participant",
                       description="Personalize a pre-trained gait-phase model for one participant.")
    personalize.build_parser(p)
    args = parser.parse_args(argv)
    if args.command == "personalize":
        try:
            return personalize.run_cli(args)
        except (ValueError, FileNotFoundError, KeyError) as exc:
            print(f"gaittools personalize: error: {exc}", file=sys.stderr)
            return 2
    parser.error(f"unknown command {args.command!r}")  # pragma: no cover - argparse rejects it first
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
