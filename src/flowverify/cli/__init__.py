"""The ``flowverify`` command: parses arguments and calls the library. Nothing else lives here.

One module per command group; :mod:`flowverify.cli.options` holds the options they share. Bad
input (:class:`flowverify.errors.InputError`, a bad option, or an OS error on a user's file)
prints one line, ``flowverify: error: <file>: <entry>: <problem>``, and exits with 2; Ctrl-C
prints ``flowverify: interrupted`` and exits with 130 (128 + SIGINT, as shells do); any other
exception is a bug and shows its traceback.

Every command checks its outputs before any work (:func:`flowverify.formats.outputs.check_outputs`)
and writes them atomically, so a refusal or an interrupt leaves no partial output.
"""

from __future__ import annotations

import argparse
import sys

from flowverify.errors import InputError

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
GROUPS = ("evaluate", "verify", "certify", "match", "detect", "experiments", "bench", "serve")


class _UsageError(Exception):
    """A bad command line (argparse's error), reported in one line like any bad input."""


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors raised (one line in :func:`main`) instead of printing the usage
    block and exiting; the subcommands' parsers are of this class too."""

    def error(self, message: str):
        raise _UsageError(f"{self.prog}: {message} (see {self.prog} --help)")


def build_parser() -> argparse.ArgumentParser:
    from importlib import import_module

    parser = _Parser(prog="flowverify", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for group in GROUPS:
        import_module(f"flowverify.cli.{group}").register(sub)
    return parser


_FORK_HOOK: list[bool] = []


def _children_ignore_ctrl_c() -> None:
    """Forked workers (verification, grid search) ignore SIGINT: Ctrl-C reaches the whole
    process group, and each worker would print its own KeyboardInterrupt trace; the command
    reports it once and its pool terminates the workers."""
    import os
    import signal

    if not _FORK_HOOK:
        os.register_at_fork(after_in_child=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
        _FORK_HOOK.append(True)


def main(argv: list[str] | None = None) -> int:
    _children_ignore_ctrl_c()
    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except KeyboardInterrupt:
        print("flowverify: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (_UsageError, InputError) as exc:
        return _refuse(exc)
    except OSError as exc:
        if exc.filename is None:  # not about a file the user named
            raise
        return _refuse(exc)


def _refuse(exc: Exception) -> int:
    """Print the one line of a refusal (a newline in a file name or value would make two)."""
    text = " ".join(str(exc).split("\n"))
    print(f"flowverify: error: {text}", file=sys.stderr)
    return EXIT_BAD_INPUT
