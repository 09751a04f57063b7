"""The service: ``serve`` (its parser and command live with it, in :mod:`flowverify.serve.cli`)."""

from __future__ import annotations


def register(sub) -> None:
    from flowverify.cli.options import add_runtime_option
    from flowverify.serve.cli import add_parser

    add_parser(sub, add_runtime_option)
