"""Progress of the long commands: a tqdm bar on a terminal, plain lines in a log, nothing with
``flowverify --quiet``.

Every long loop (detect, verify, find, the demo's stages, ``bench generate``, the training
commands) goes through :func:`bar`. When stderr is not a terminal (a log file, a pipe, CI),
tqdm's updates, each a ``\\r`` and the bar redrawn, would pile up as one long line; there they are
written as whole lines instead, one every :data:`LOG_INTERVAL` seconds at most, and the last.
"""

from __future__ import annotations

import sys

from tqdm import tqdm

LOG_INTERVAL = 10.0  # seconds between two lines when stderr is not a terminal
_LINE_FORMAT = "{desc}: {n_fmt}/{total_fmt} {unit} [{elapsed}<{remaining}, {rate_fmt}{postfix}]"
_QUIET: list[bool] = [False]


def set_quiet(quiet: bool) -> None:
    """Silence (or restore) every progress bar and line of this process."""
    _QUIET[0] = quiet


def is_quiet() -> bool:
    return _QUIET[0]


class _Lines:
    """A stream for tqdm that writes each status update as a line of its own (tqdm starts one
    with ``\\r`` and pads it with spaces); an update whose count is the last line's (tqdm's
    monitor thread and the closing refresh redraw the same count) is dropped."""

    def __init__(self, stream):
        self.stream, self.last = stream, ""

    def write(self, text: str) -> None:
        line = text.replace("\r", "").strip()
        count = line.split(" [", 1)[0]  # "desc: n/total unit"
        if line and count != self.last:
            self.stream.write(line + "\n")
            self.last = count

    def flush(self) -> None:
        self.stream.flush()


def bar(
    iterable=None,
    total: int | None = None,
    desc: str = "",
    unit: str = "it",
    enabled: bool = True,
    **options,
) -> tqdm:
    """A tqdm bar on stderr (``iterable`` wrapped, or ``total`` steps updated by hand), lines when
    stderr is not a terminal, disabled by ``enabled=False`` or :func:`set_quiet`."""
    stream = sys.stderr
    terminal = stream.isatty()
    return tqdm(
        iterable,
        total=total,
        desc=desc,
        unit=unit,
        disable=is_quiet() or not enabled,
        file=stream if terminal else _Lines(stream),
        mininterval=0.1 if terminal else LOG_INTERVAL,
        bar_format=None if terminal else _LINE_FORMAT,
        ascii=None if terminal else True,
        dynamic_ncols=terminal,
        **options,
    )


class SplitBars:
    """The ``progress(split, k, n)`` callback of :func:`flowverify.scenes.family.generate_family`:
    one bar per split, ``desc`` before the split's name."""

    def __init__(self, desc: str):
        self.desc, self.bars = desc, {}

    def __call__(self, split: str, k: int, n: int) -> None:
        if split not in self.bars:
            self.bars[split] = bar(total=n, desc=f"{self.desc} {split}", unit="scenes")
        b = self.bars[split]
        b.update(k - b.n)
        if k == n:
            b.close()
