"""The ``flowverify`` command: parses arguments and calls the library. Nothing else lives here.

One module per command group; :mod:`flowverify.cli.options` holds the options they share. Bad
input (:class:`flowverify.errors.InputError`, or an OS error on a user's file) prints one line,
``flowverify: error: <file>: <entry>: <problem>``, and exits with 2; any other exception is a
bug and shows its traceback.
"""

from __future__ import annotations

import argparse
import sys

from flowverify.errors import InputError

EXIT_BAD_INPUT = 2
GROUPS = ("evaluate", "verify", "certify", "match", "detect", "experiments", "bench", "serve")


def build_parser() -> argparse.ArgumentParser:
    from importlib import import_module

    parser = argparse.ArgumentParser(prog="flowverify", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for group in GROUPS:
        import_module(f"flowverify.cli.{group}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except InputError as exc:
        print(f"flowverify: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        if exc.filename is None:  # not about a file the user named
            raise
        print(f"flowverify: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
