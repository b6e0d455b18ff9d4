"""`ghap-jax`: the command line. The only package that prints or exits.

Layout: one module per command, `ghap_jax/cli/<command>.py`, each with

    def add_parser(subparsers) -> None   # subparsers.add_parser(...), its arguments, and
                                         # parser.set_defaults(run=run)
    def run(args: argparse.Namespace) -> int   # the exit code

listed once in `COMMANDS` below (the registry; help lists the commands in its order).
Shared helpers live in `_common.py` (errors, progress bars, reading with --on-invalid,
output checks, JSON), the reduction's flag -> config table in `options.py`, and the
refine/compact/eval view options in `_views.py`. A command translates flags into library
calls, prints and picks the exit code; the library decides everything else.

Exit codes: 0 success; 1 a data or I/O problem (a missing, unreadable or invalid scene or
camera file, an output that cannot be written: permission denied, disk full); 2 a usage
problem (bad arguments, a request the scene cannot meet such as an impossible --depth or
--count, an output path that is a folder, has no folder, exists or is the input);
130 interrupted. Errors are one line on stderr; outputs are written atomically, so a failed
or interrupted run leaves none behind. `reduce --stream` has the same codes, report and
output file as the in-memory path.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from ghap_jax.cli import (compact, convert, demo, info, lod, reduce, refine, render, report,
                          train)
from ghap_jax.cli import eval as eval_command
from ghap_jax.cli._common import (
    EXIT_DATA,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
    enable_compilation_cache,
    guarded,
)
from ghap_jax.cpu_flags import use_fast_compile

COMMANDS = (info, reduce, convert, refine, compact, eval_command, render, report, demo, lod,
            train)

__all__ = ["COMMANDS", "EXIT_DATA", "EXIT_INTERRUPTED", "EXIT_OK", "EXIT_USAGE",
           "UsageError", "build_parser", "main"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line and exit code 2, as documented
        raise UsageError(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
    """The `ghap-jax` parser with every command of `COMMANDS`."""
    parser = _Parser(prog="ghap-jax", description="Compact 3D Gaussian Splatting scenes with "
                     "GHAP (optimal-transport Gaussian mixture reduction).")
    subparsers = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for command in COMMANDS:
        command.add_parser(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse `argv` (default sys.argv[1:]), run the command; returns the exit code."""
    try:
        args = build_parser().parse_args(argv)
    except UsageError as err:
        print(f"ghap-jax: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    use_fast_compile()  # before JAX starts its backend (ghap_jax/cpu_flags.py)
    enable_compilation_cache()
    return guarded(args.run, args)
