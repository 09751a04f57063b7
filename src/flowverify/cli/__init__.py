"""Find your own objects in photos, and verify every detection against the object's own
photos before it is reported.

The ``flowverify`` command: this package parses arguments and calls the library. One module per
command group; :mod:`flowverify.cli.options` holds the options they share. Bad input
(:class:`flowverify.errors.InputError`, a bad option, or an OS error on a user's file) prints one
line, ``flowverify: error: <file>: <entry>: <problem>``, and exits with 2; Ctrl-C prints
``flowverify: interrupted`` and exits with 130 (128 + SIGINT, as shells do); any other exception
is a bug and shows its traceback.

Every command checks its outputs before any work (:func:`flowverify.formats.outputs.check_outputs`)
and writes them atomically, so a refusal or an interrupt leaves no partial output.
"""

from __future__ import annotations

import argparse
import sys

from flowverify.errors import InputError

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
GROUPS = (
    "evaluate",
    "verify",
    "certify",
    "match",
    "detect",
    "find",
    "experiments",
    "bench",
    "serve",
)
# ``flowverify --help`` lists the commands in the order a user works (every command is in one)
COMMAND_GROUPS = {
    "set up": ("enroll", "bench", "demo"),
    "find": ("find", "detect"),
    "verify": ("verify", "show", "simobj", "rerank", "calibrate", "apply"),
    "evaluate": ("evaluate", "tune", "ablate", "flow-eval", "experiment"),
    "train": (
        "train-detector",
        "export-detector",
        "train-refiner",
        "export-refiner",
        "train-flow",
        "export-flow",
        "train-head",
    ),
    "serve": ("serve", "export-onnx"),
}
QUIET_HELP = "no progress bars or progress lines (results, warnings and errors are still printed)"


class _UsageError(Exception):
    """A bad command line (argparse's error), reported in one line like any bad input."""


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors raised (one line in :func:`main`) instead of printing the usage
    block and exiting; the subcommands' parsers are of this class too."""

    def error(self, message: str):
        raise _UsageError(f"{self.prog}: {message} (see {self.prog} --help)")


def build_parser() -> argparse.ArgumentParser:
    from importlib import import_module

    parser = _Parser(
        prog="flowverify",
        usage="flowverify [-h] [-q] COMMAND ...",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-q", "--quiet", action="store_true", help=QUIET_HELP)
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", help=argparse.SUPPRESS, prog="flowverify"
    )
    for group in GROUPS:
        import_module(f"flowverify.cli.{group}").register(sub)
    parser.epilog = grouped_help(sub)
    _add_quiet(sub)
    return parser


def grouped_help(sub) -> str:
    """The commands by :data:`COMMAND_GROUPS`, each with its one-line help; a registered command
    in no group (or a grouped one not registered) is a bug."""
    import textwrap

    helps = {a.dest: a.help or "" for a in sub._choices_actions}
    grouped = [c for names in COMMAND_GROUPS.values() for c in names]
    if sorted(grouped) != sorted(helps):
        raise RuntimeError(
            f"COMMAND_GROUPS and the commands differ: {sorted(set(grouped) ^ set(helps))}"
        )
    width = max(len(c) for c in helps) + 4
    lines = ["commands, in the order you work (flowverify COMMAND --help for each):"]
    for title, names in COMMAND_GROUPS.items():
        lines.append(f"\n{title}:")
        for name in names:
            wrapped = textwrap.wrap(helps[name], 96 - width) or [""]
            lines.append(f"  {name:<{width}}{wrapped[0]}")
            lines += [" " * (width + 2) + more for more in wrapped[1:]]
    return "\n".join(lines)


def _add_quiet(sub) -> None:
    """``--quiet`` after the command too (``flowverify find ... --quiet``); its default leaves
    the top-level option's value alone."""
    for p in sub.choices.values():
        p.add_argument(
            "-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help=QUIET_HELP
        )
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                _add_quiet(action)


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
        # lazy: progress loads tqdm; `import flowverify.cli` stays light
        from flowverify.progress import set_quiet

        args = build_parser().parse_args(argv)
        set_quiet(args.quiet)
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
