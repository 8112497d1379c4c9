"""The ``layup`` command: one entry point, one subcommand per job a user has.

Wires the packages together; it holds no planning or control logic of its own. Exit codes:
0 success, 2 bad input or infeasible request (one line on stderr, no traceback), 1 a bug.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from plans.errors import LayupError

# Each module exposes ``register(subparsers)``; it adds one subcommand whose parser sets
# ``func`` (called with the parsed namespace, returning an exit code).
COMMAND_MODULES: tuple[str, ...] = (
    "cell.commands.molds",
    "cell.commands.drape",
    "cell.commands.demo",
    "cell.commands.grasp",
    "cell.commands.place",
    "cell.commands.plan",
    "cell.commands.verify",
    "cell.commands.register",
    "cell.commands.run",
    "cell.commands.ctl",
    "cell.commands.capability",
    "cell.commands.bench",
    "cell.commands.cell_check",
    "cell.commands.sim",
    "cell.commands.report",
)

log = logging.getLogger("layup")


def build_parser() -> argparse.ArgumentParser:
    """Return the parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="layup",
        description="Plan, emulate and run a robotic prepreg layup cell.",
    )
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output on stderr"
    )
    parser.add_argument(
        "--debug", action="store_true", help="show tracebacks for internal errors"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``layup`` command line; return the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args.func(args) or 0)
    except LayupError as exc:
        print(f"layup {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"layup {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: say so plainly, keep the traceback behind --debug
        if args.debug:
            raise
        print(
            f"layup {args.command}: internal error: {type(exc).__name__}: {exc} "
            "(rerun with --debug for the traceback and report it)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
