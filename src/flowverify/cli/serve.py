"""The service: ``serve`` (its parser and command live with it, in :mod:`flowverify.serve.cli`)."""

from __future__ import annotations


def register(sub) -> None:
    from flowverify.serve.cli import add_parser

    add_parser(sub)
