"""The allocator settings (flowverify.memory): applied on glibc, and switched off by the
environment; checked in fresh processes, since they are process-wide."""

import os
import platform
import subprocess
import sys

import pytest

CODE = "from flowverify.memory import tune_allocator; print(tune_allocator(), tune_allocator())"


def _run(**env) -> str:
    out = subprocess.run(
        [sys.executable, "-c", CODE],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.strip()


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_applied_once_on_glibc():
    assert _run(FLOWVERIFY_MALLOC="1") == "True True"


def test_switched_off_by_the_environment():
    assert _run(FLOWVERIFY_MALLOC="0") == "False False"
