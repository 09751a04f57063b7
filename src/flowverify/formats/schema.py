"""The checks every reader applies at the boundary: types, ranges, ids, known keys.

Each raises :class:`flowverify.errors.InputError` naming the file, the entry and the problem.
Hand-written rather than pydantic models so that the messages say what a user needs ("'bbox'
must be [x, y, w, h]") and the readers stay importable without the serve extra; the rules:

* numbers are JSON numbers (``true`` is not 1), finite, in the stated range;
* ids are ints within int64 (what numpy arrays and pycocotools hold) or, where a format allows
  them, non-empty strings; **one id type per file** (``2823`` and ``"2823"`` in one file would be
  two objects to Python and one to the user, so a file that mixes them is refused);
* objects of a settings file (``--config``, thresholds) have known keys only.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

from flowverify.errors import InputError

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


def is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def int_value(
    value: Any,
    what: str,
    path: str | None = None,
    entry: str | None = None,
    lo: int = INT64_MIN,
    hi: int = INT64_MAX,
) -> int:
    """``value`` as an int in ``[lo, hi]`` (default: int64), or InputError."""
    if not is_int(value):
        raise InputError(f"{what} must be an integer, got {value!r:.60}", path, entry)
    if not lo <= value <= hi:
        raise InputError(f"{what} must be in [{lo}, {hi}], got {value}", path, entry)
    return int(value)


def real_value(
    value: Any,
    what: str,
    path: str | None = None,
    entry: str | None = None,
    lo: float = -math.inf,
    hi: float = math.inf,
) -> float:
    """``value`` as a finite float in ``[lo, hi]``, or InputError (NaN and inf refused)."""
    if not is_real(value) or not math.isfinite(float(value)):
        raise InputError(f"{what} must be a finite number, got {value!r:.60}", path, entry)
    if not lo <= float(value) <= hi:
        raise InputError(f"{what} must be in [{lo:g}, {hi:g}], got {value!r}", path, entry)
    return float(value)


def bool_value(value: Any, what: str, path: str | None = None, entry: str | None = None) -> bool:
    """``value`` if it is a JSON boolean (``"false"`` and ``0`` are not), or InputError."""
    if not isinstance(value, bool):
        raise InputError(f"{what} must be true or false, got {value!r:.60}", path, entry)
    return value


def str_value(
    value: Any, what: str, path: str | None = None, entry: str | None = None, empty: bool = False
) -> str:
    """``value`` if it is a string (non-empty unless ``empty``), or InputError."""
    if not isinstance(value, str) or (not empty and not value.strip()):
        raise InputError(f"{what} must be a non-empty string, got {value!r:.60}", path, entry)
    return value


def id_value(value: Any, what: str, path: str | None = None, entry: str | None = None):
    """An id: an int within int64 or a non-empty string."""
    if isinstance(value, str):
        if not value:
            raise InputError(f"{what} must not be an empty string", path, entry)
        return value
    if not is_int(value):
        raise InputError(f"{what} must be an int or a string, got {value!r:.60}", path, entry)
    return int_value(value, what, path, entry)


class IdKind:
    """Tracks the id type of one field of one file: the first id fixes int or string, a later
    one of the other type is refused."""

    def __init__(self, what: str, path: str | None):
        self.what, self.path, self.kind, self.first = what, path, None, None

    def check(self, value: Any, entry: str | None = None):
        value = id_value(value, self.what, self.path, entry)
        kind = str if isinstance(value, str) else int
        if self.kind is None:
            self.kind, self.first = kind, value
        elif kind is not self.kind:
            raise InputError(
                f"{self.what} {value!r} is a {kind.__name__} where earlier ids are "
                f"{self.kind.__name__}s (e.g. {self.first!r}): use one id type per file",
                self.path,
                entry,
            )
        return value


def known_keys(
    obj: Any,
    what: str,
    path: str | None,
    required: tuple[str, ...] = (),
    optional: tuple[str, ...] = (),
    entry: str | None = None,
) -> dict:
    """``obj`` if it is an object with all ``required`` keys and no others than ``optional``."""
    if not isinstance(obj, dict):
        raise InputError(f"{what} must be a JSON object, got {type(obj).__name__}", path, entry)
    missing = [k for k in required if k not in obj]
    if missing:
        raise InputError(f"{what} lacks {', '.join(repr(k) for k in missing)}", path, entry)
    unknown = sorted(set(obj) - set(required) - set(optional))
    if unknown:
        raise InputError(
            f"{what} has unknown keys {unknown}; known: {sorted({*required, *optional})}",
            path,
            entry,
        )
    return obj


def list_value(
    value: Any, what: str, path: str | None = None, entry: str | None = None, min_len: int = 0
) -> list:
    if not isinstance(value, list) or len(value) < min_len:
        need = f" of at least {min_len}" if min_len else ""
        raise InputError(f"{what} must be a list{need}, got {value!r:.60}", path, entry)
    return value


def settings_over(defaults, overrides, owner: str, path: str | None = None):
    """``overrides`` over ``defaults`` (a frozen mapping): the settings of ``owner`` (e.g.
    "check FRigid"); an unknown key raises InputError naming the known ones and ``path``."""
    from types import MappingProxyType

    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(defaults))
    if unknown:
        known = sorted(defaults) or "none"
        raise InputError(f"unknown settings {unknown} of {owner}; known: {known}", path)
    return MappingProxyType({**defaults, **overrides})
