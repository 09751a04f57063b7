"""Exceptions raised where data enters the library.

Every reader raises :class:`InputError` naming the file, the entry and what is wrong, so that a
command can print one line and exit with status 2 without a traceback.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input: names the file, the entry (index and id when known) and the problem."""

    def __init__(self, message: str, path: str | None = None, entry: str | None = None):
        self.path = path
        self.entry = entry
        self.problem = message
        where = ": ".join(part for part in (path, entry) if part)
        super().__init__(f"{where}: {message}" if where else message)


def entry_label(index: int, record: object = None) -> str:
    """Return 'entry 12 (id=34)' for error messages; the id part only when the record has one."""
    if isinstance(record, dict) and "id" in record:
        return f"entry {index} (id={record['id']!r})"
    return f"entry {index}"
