"""Deprecated: the pass rule with early exit lives in :mod:`flowverify.rule` (``Check``,
``Decision``, ``decide``) and the stage timer in :mod:`flowverify.verify.context`
(``StageTimes``); the names are kept here, with a DeprecationWarning."""

from flowverify.deprecation import moved

__getattr__ = moved(
    __name__,
    {
        "Check": "flowverify.rule",
        "Decision": "flowverify.rule",
        "decide": "flowverify.rule",
        "StageTimes": "flowverify.verify.context",
    },
)
