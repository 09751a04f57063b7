"""Atomic writes and strict JSON reading.

Every file a command writes goes through :func:`write_bytes_atomic`: a temporary file in the
same folder, fsynced, then ``os.replace`` — a reader sees the old file or the whole new one, and
an interrupted write leaves neither a partial file nor a temporary one. The new file gets the
mode an ordinary ``open()`` would give it (``0o666`` less the umask; ``mkstemp`` alone gives
``0600``). Whole result folders are written by :func:`flowverify.formats.outputs.staged_dir`.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from pathlib import Path
from typing import Any

from flowverify.errors import InputError

MAX_JSON_BYTES = 2 * 1024**3  # a larger JSON file is refused before it is read
MAX_JSON_DEPTH = 64  # nesting deeper than any of our formats needs (they need 3)


def umask() -> int:
    """The process's umask (read by setting it and setting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode ``open(path, "w")`` gives a new file: ``0o666`` less the umask."""
    return 0o666 & ~umask()


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` so that readers see the old file or the whole new one; the
    file's mode honours the umask."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, file_mode())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def torch_save_atomic(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` through a temporary file and a rename (a checkpoint is never half written)."""
    import io

    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return write_bytes_atomic(path, buf.getvalue())


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def _reject_nonfinite(obj: Any, where: str = "") -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"refusing to write non-finite number {obj!r} at {where or 'top level'}")
    if isinstance(obj, dict):
        for k, v in obj.items():
            _reject_nonfinite(v, f"{where}.{k}")
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            _reject_nonfinite(v, f"{where}[{i}]")


def json_bytes(obj: Any, indent: int | None = None) -> bytes:
    """``obj`` as UTF-8 JSON text with a final newline (NaN/inf refused: they are not JSON)."""
    _reject_nonfinite(obj)
    return (json.dumps(obj, indent=indent, allow_nan=False) + "\n").encode("utf-8")


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int | None = None) -> Path:
    """Serialise ``obj`` to JSON (NaN/inf refused: they are not JSON) and write it atomically."""
    return write_bytes_atomic(path, json_bytes(obj, indent))


def _no_constants(name: str) -> float:
    raise ValueError(f"{name} is not valid JSON")


_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')


def _depth_limited(text: str, path: str) -> None:
    """Refuse JSON nested deeper than MAX_JSON_DEPTH before parsing it: a file of ``[[[[...``
    would otherwise make the parser (and anything that walks the result) recurse into a
    RecursionError. Strings are blanked first (a bracket inside a string is not nesting)."""
    if text.count("[") + text.count("{") <= MAX_JSON_DEPTH:  # cannot be deeper
        return
    import numpy as np

    code = np.frombuffer(_STRING.sub('""', text).encode("utf-8", "replace"), dtype=np.uint8)
    step = np.isin(code, (91, 123)).astype(np.int32) - np.isin(code, (93, 125))
    if len(step) and int(np.cumsum(step).max()) > MAX_JSON_DEPTH:
        raise InputError(f"JSON nested deeper than {MAX_JSON_DEPTH} levels", path)


def read_json(path: str | os.PathLike) -> Any:
    """Parse a JSON file; a missing, unreadable, oversized, too deeply nested or malformed file
    raises InputError naming it. NaN and Infinity are refused (they are not JSON)."""
    path = str(path)
    try:
        if os.path.getsize(path) > MAX_JSON_BYTES:
            raise InputError(f"larger than {MAX_JSON_BYTES >> 30} GiB: not one of our files", path)
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
        _depth_limited(text, path)
        return json.loads(text, parse_constant=_no_constants)
    except RecursionError:
        raise InputError("JSON nested too deeply", path) from None
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except json.JSONDecodeError as exc:
        raise InputError(
            f"malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}", path
        ) from None
    except InputError:
        raise
    except (ValueError, UnicodeDecodeError, OSError) as exc:
        raise InputError(f"cannot read JSON: {exc}", path) from None
