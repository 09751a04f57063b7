"""The output policy of every command: outputs are checked before any work, and a results folder
is replaced as a whole.

Why before: a command can run for minutes (verification, grid search) and used to find out only
at the end that its ``-o`` names a folder, an unwritable place, or worse, one of its own inputs
(``simobj dets.json -o dets.json`` replaced the detections with scores). :func:`check_outputs`
is called by each command right after its arguments are parsed, before models or files are
loaded, and refuses with one line:

* an output that is one of the inputs (same path after resolving links, or the same file);
* two outputs on one path (one would silently lose);
* a file output that is an existing folder, or whose folder cannot be created (a file stands
  where a folder should be) or written (probed by creating and removing a temporary file, so
  read-only mounts and ACLs count, not only mode bits);
* a folder output that is an existing file, that contains one of the inputs (replacing the
  folder would delete it), or that holds files of something else (``--out-dir .``: only a
  folder that is empty or holds nothing but the files this command writes may be replaced).

Why whole folders: a re-run of ``verify`` into an existing ``--out-dir`` used to add its files to
the old ones (score files of another matcher stayed beside the new verdicts) and a Ctrl-C during
the writes left a mix. :func:`staged_dir` writes the new folder as a temporary sibling and
renames it into place at the end, so the folder is the old one or the new one: never a mix, never
half. (Between the two renames the folder is briefly absent; it is never mixed.)

Files: each is written atomically (:mod:`flowverify.formats.atomic`); a command with several
file outputs prepares all their bytes before writing the first (:func:`write_files`), so a
refusal never leaves some written and others not.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from flowverify.errors import InputError
from flowverify.formats.atomic import umask, write_bytes_atomic

PathLike = str | os.PathLike


def _resolve(path: PathLike) -> Path:
    return Path(os.path.abspath(os.path.realpath(os.fspath(path))))


def _same_file(a: Path, b: Path) -> bool:
    if a == b:
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _first_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _check_writable_folder(folder: Path, shown: str) -> None:
    """The folder that will hold an output: an existing ancestor must be a writable folder."""
    base = _first_existing(folder)
    if not base.is_dir():
        raise InputError(f"cannot write here: {base} is a file, not a folder", shown)
    try:
        fd, probe = tempfile.mkstemp(dir=base, prefix=".flowverify-probe-")
    except OSError as exc:
        raise InputError(f"cannot write in {base}: {exc.strerror or exc}", shown) from None
    os.close(fd)
    os.unlink(probe)


def check_outputs(
    inputs: Iterable[PathLike | None] = (),
    files: Iterable[PathLike | None] = (),
    dirs: Iterable[PathLike | None] = (),
    dir_contents: Iterable[str] | None = None,
    work_dirs: Iterable[PathLike | None] = (),
) -> None:
    """Refuse, before any work, outputs that cannot be written or would clobber something.

    ``inputs``: every file (or folder) the command reads; ``files``: its file outputs; ``dirs``:
    its folder outputs (written whole by :func:`staged_dir`); ``dir_contents``: the names of the
    files a folder output may already hold to be replaced (None: any); ``work_dirs``: folders
    that are added to, not replaced. ``None`` entries (options not given) are skipped."""
    ins = [(str(p), _resolve(p)) for p in inputs if p is not None]
    outs: list[tuple[str, Path]] = []
    for shown in (str(p) for p in files if p is not None):
        path = _resolve(shown)
        if path.is_dir():
            raise InputError("is a folder; give a file name to write", shown)
        _check_writable_folder(path.parent, shown)
        outs.append((shown, path))
    allowed = None if dir_contents is None else set(dir_contents)
    for shown in (str(p) for p in dirs if p is not None):
        path = _resolve(shown)
        if path.exists() and not path.is_dir():
            raise InputError("is a file; give a folder to write the results in", shown)
        _check_writable_folder(path.parent, shown)
        for in_shown, in_path in ins:
            if in_path == path or path in in_path.parents:
                raise InputError(
                    f"the input {in_shown} lies in this output folder, which is replaced as a "
                    "whole: write the results elsewhere",
                    shown,
                )
        if allowed is not None and path.is_dir():
            foreign = sorted(p.name for p in path.iterdir() if p.name not in allowed)
            if foreign:
                more = " ..." if len(foreign) > 3 else ""
                raise InputError(
                    f"holds files this command does not write ({', '.join(foreign[:3])}{more}); "
                    "it is replaced as a whole, so give a new or empty folder",
                    shown,
                )
        outs.append((shown, path))
    for shown in (str(p) for p in work_dirs if p is not None):
        path = _resolve(shown)
        if path.exists() and not path.is_dir():
            raise InputError("is a file; give a folder", shown)
        _check_writable_folder(path, shown)
    for i, (shown, path) in enumerate(outs):
        for in_shown, in_path in ins:
            if _same_file(path, in_path):
                raise InputError(f"this output would overwrite the input {in_shown}", shown)
        for other_shown, other in outs[:i]:
            if _same_file(path, other):
                raise InputError(f"two outputs on one path (also {other_shown})", shown)


def write_files(contents: dict[PathLike, bytes | str]) -> list[Path]:
    """Write several output files, each atomically, once all their bytes are ready (the caller
    builds every payload first, so a failure while building writes none)."""
    data = {Path(p): (v.encode("utf-8") if isinstance(v, str) else v) for p, v in contents.items()}
    return [write_bytes_atomic(p, b) for p, b in data.items()]


@contextlib.contextmanager
def staged_dir(out_dir: PathLike) -> Iterator[Path]:
    """Yield a temporary sibling of ``out_dir`` to write the results in; on success it replaces
    ``out_dir`` (the old folder, if any, is removed after the swap); on any error or Ctrl-C it is
    removed and ``out_dir`` is left as it was."""
    out = Path(os.path.abspath(os.fspath(out_dir)))
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.new-"))
    try:
        os.chmod(stage, 0o777 & ~umask())
        yield stage
        old = None
        if out.exists():
            old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old-"))
            os.rename(out, old / out.name)
        try:
            os.rename(stage, out)
        except BaseException:  # put the old folder back
            if old is not None:
                os.rename(old / out.name, out)
                old.rmdir()
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


__all__ = ["check_outputs", "staged_dir", "write_files"]
