"""The verification checks, by name: the built-in ones and plugins.

A check is one module that declares a :class:`VerificationCheck` (``CHECK``): its score function,
what it needs, its cost, its paper threshold, its tuning grid, its enrolment hook and how it is
calibrated (:mod:`flowverify.verify.checks.spec`). The verifier, the experiment (grids, tables)
and the reports read this registry; nothing else names a check.

**Plugins**: a package outside this one registers a check with an entry point in the group
``flowverify.checks`` whose object is a :class:`VerificationCheck` (e.g. in its
``pyproject.toml``: ``[project.entry-points."flowverify.checks"] FMine = "mypkg.fmine:CHECK"``).
Entry points are read once per process, so worker processes and Ray actors, which import the
package afresh, see the same checks. A plugin's name must not be a built-in one's.
"""

from __future__ import annotations

import functools

from flowverify.errors import InputError
from flowverify.plugins import registry
from flowverify.verify.checks.spec import NEEDS, VerificationCheck, ViewInputs

__all__ = ["ENTRY_POINTS", "NEEDS", "VerificationCheck", "ViewInputs", "all_checks", "check"]

ENTRY_POINTS = "flowverify.checks"
# the built-in checks, in report order (plugins follow, by name)
BUILT_IN = (
    "simobj", "fcolor", "frigid", "fprec", "frec", "ffeat", "ftex", "fsame", "frival", "ffit",
    "smatches", "sprecision",
)  # fmt: skip

# Bumped whenever a built-in check's scores change (cached score files of an older revision are
# stale): 2 = the paper's FRigid RANSAC vectorised over hypotheses and viewpoints (other draws).
SCORE_REVISION = 2


@functools.cache
def all_checks() -> dict[str, VerificationCheck]:
    """``{name: check}``: the built-in checks in report order, then the plugins by name."""
    return registry(
        __name__, BUILT_IN, "CHECK", ENTRY_POINTS, lambda c: isinstance(c, VerificationCheck)
    )


def check(name: str) -> VerificationCheck:
    """The registered check ``name``; an unknown name raises InputError."""
    checks = all_checks()
    if name not in checks:
        raise InputError(f"unknown check {name!r}: known: {', '.join(checks)}")
    return checks[name]


def fed_checks(provided) -> tuple[str, ...]:
    """The checks a matcher that provides ``provided`` feeds, in report order (SimObj first)."""
    return tuple(n for n, c in all_checks().items() if c.fed_by(provided))


def paper_checks() -> tuple[str, ...]:
    """The paper's tests (its rows of Table 1 use only these)."""
    return tuple(n for n, c in all_checks().items() if c.paper)
