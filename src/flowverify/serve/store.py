"""Objects enrolled through the service, on disk, surviving restarts and crashes.

Layout of ``--store DIR``::

    DIR/index.json                 {"format": "flowverify-store/1", "next_id": N, "objects": [...]}
    DIR/objects/<32 hex>/view_<i>.png, mask_<i>.png
    DIR/.lock                      flock, held by whichever worker writes

``objects`` entries are template-list entries (``category_id``, ``category_name``,
``image_files``, ``mask_files``, ``vp_names``, ``mask_sources``, ``negative`` when true) with
paths relative to DIR, so
:func:`flowverify.verify.verifier.load_objects` reads them as it reads any OBJECTS.json.

Why a crash leaves the old or the new state: an enrolment writes its photos into a fresh folder
named by a random token (never by the caller's name or id), then replaces ``index.json`` in one
atomic rename; a deletion rewrites the index first and removes the folder after. The index is the
only thing that says which objects exist, so a kill at any point leaves a folder that nothing
references (removed the next time the store opens) or a stale temporary file (likewise), never an
index naming missing files. Ids are never reused (``next_id``), so a worker's cached template
features can never belong to another object. All writers hold ``.lock``; readers only stat the
index to learn that it changed.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import shutil
import uuid
from pathlib import Path

import cv2
import numpy as np

from flowverify.errors import InputError
from flowverify.formats.atomic import read_json, write_bytes_atomic, write_json_atomic
from flowverify.formats.templates import TemplateObject
from flowverify.serve.images import encode_png
from flowverify.verify.objects import EnrolledObject, load_objects

FORMAT = "flowverify-store/1"
INDEX = "index.json"
_DIR = re.compile(r"^objects/[0-9a-f]{32}$")
_FILE = re.compile(r"^objects/[0-9a-f]{32}/(view|mask)_[0-9]{1,3}\.png$")


class ObjectStore:
    """The objects under one directory; every method re-reads the index under the lock."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        (self.root / "objects").mkdir(parents=True, exist_ok=True)
        with self._locked():
            if not (self.root / INDEX).exists():
                self._write(1, [])
            self._collect_garbage()

    @contextlib.contextmanager
    def _locked(self):
        with open(self.root / ".lock", "a+") as fh:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh.fileno(), fcntl.LOCK_UN)

    def stamp(self) -> tuple:
        """Changes whenever the index is replaced (a new inode per atomic write)."""
        st = os.stat(self.root / INDEX)
        return st.st_ino, st.st_mtime_ns, st.st_size

    def read(self) -> tuple[int, list[dict]]:
        """``(next_id, entries)``, validated: a tampered index cannot point outside the store."""
        path = str(self.root / INDEX)
        data = read_json(path)
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise InputError(f"not a {FORMAT} index", path)
        next_id, entries = data.get("next_id"), data.get("objects")
        if not isinstance(next_id, int) or not isinstance(entries, list):
            raise InputError("index needs an int 'next_id' and an 'objects' list", path)
        for i, e in enumerate(entries):
            ok = (
                isinstance(e, dict)
                and isinstance(e.get("category_id"), int)
                and e["category_id"] < next_id
                and isinstance(e.get("category_name"), str)
                and isinstance(e.get("dir"), str)
                and _DIR.match(e["dir"])
                and all(
                    isinstance(f, str) and _FILE.match(f) and f.startswith(e["dir"] + "/")
                    for f in [*e.get("image_files", []), *e.get("mask_files", [])]
                )
                and len(e.get("image_files", [])) == len(e.get("mask_files", [])) > 0
                and isinstance(e.get("negative", False), bool)
            )
            if not ok:
                raise InputError("malformed or unsafe object entry", path, f"entry {i}")
        return next_id, entries

    def entries(self) -> list[dict]:
        return self.read()[1]

    def load(self, entry: dict, view: int | None = None) -> EnrolledObject:
        """The entry's images and masks (all, or one ``view``), read as ``load_objects`` reads
        any object list."""
        keep = slice(None) if view is None else slice(view, view + 1)
        t = TemplateObject(
            entry["category_id"],
            entry["category_name"],
            tuple(entry["image_files"][keep]),
            tuple(entry["mask_files"][keep]),
            tuple(entry["vp_names"][keep]),
            negative=entry.get("negative", False),
        )
        return load_objects([t], self.root)[t.category_id]

    def add(
        self,
        name: str,
        images: list[np.ndarray],
        masks: list[np.ndarray],
        sources: list[str],
        taken: set[int] = frozenset(),
        category_id: int | None = None,
        negative: bool = False,
    ) -> dict:
        """Write a new object (RGB images, bool masks) and commit it; return its entry.

        ``taken``: ids used outside the store (the ``--objects`` list); ``category_id``: a wanted
        id (refused when taken or already used by the store), else the next free one;
        ``negative``: a distractor (the entry says ``"negative": true``).
        """
        rel = f"objects/{uuid.uuid4().hex}"
        with self._locked():
            next_id, entries = self.read()
            if any(e["category_name"] == name for e in entries):
                raise InputError(f"an object named {name!r} exists: delete it first")
            used = taken | {e["category_id"] for e in entries}
            if category_id is None:
                cid = max([next_id - 1, *used, 0]) + 1
            elif category_id in used or category_id < next_id:
                raise InputError(f"category id {category_id} is taken or was used before")
            else:
                cid = category_id
            files, mask_files = [], []
            for i, (img, mask) in enumerate(zip(images, masks, strict=True)):
                files.append(f"{rel}/view_{i}.png")
                mask_files.append(f"{rel}/mask_{i}.png")
                write_bytes_atomic(self.root / files[-1], encode_png(img))
                write_bytes_atomic(
                    self.root / mask_files[-1],
                    cv2.imencode(".png", mask.astype(np.uint8) * 255)[1].tobytes(),
                )
            entry = {
                "category_id": cid,
                "category_name": name,
                "dir": rel,
                "image_files": files,
                "mask_files": mask_files,
                "vp_names": [str(i) for i in range(len(files))],
                "mask_sources": list(sources),
            }
            if negative:
                entry["negative"] = True
            self._write(cid + 1, [*entries, entry])
        return entry

    def remove(self, category_id: int) -> bool:
        """Delete an object; False when the store has none with this id."""
        with self._locked():
            next_id, entries = self.read()
            gone = [e for e in entries if e["category_id"] == category_id]
            if not gone:
                return False
            self._write(next_id, [e for e in entries if e["category_id"] != category_id])
            shutil.rmtree(self.root / gone[0]["dir"], ignore_errors=True)
        return True

    def _write(self, next_id: int, entries: list[dict]) -> None:
        write_json_atomic(
            self.root / INDEX, {"format": FORMAT, "next_id": next_id, "objects": entries}, indent=1
        )
        fd = os.open(self.root, os.O_RDONLY)  # make the rename durable, not only atomic
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def _collect_garbage(self) -> None:
        """Remove folders no entry references and temporary files of interrupted writes."""
        live = {e["dir"] for e in self.read()[1]}
        for sub in (self.root / "objects").iterdir():
            if f"objects/{sub.name}" not in live:
                shutil.rmtree(sub, ignore_errors=True) if sub.is_dir() else sub.unlink()
        for tmp in self.root.glob(f".{INDEX}.*.tmp"):
            tmp.unlink()
