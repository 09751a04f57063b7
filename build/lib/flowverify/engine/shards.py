"""The work folder of a sharded run: one result file per shard, written atomically, so that a
run whose driver was killed resumes from the shards already written instead of starting over.

Layout of ``WORK/`` (``<out-dir>.shards/`` for ``verify``, ``<output>.shards/`` for ``detect``,
or ``--work-dir``)::

    manifest.json        {"fingerprint": sha256, "kind": "verify", "shards": S}
    shard-00000.json     {"fingerprint": ..., "shard": 0, "result": {...}}
    ...

The fingerprint covers the command's recipe, the bytes of its input files and the shard plan,
so shards of another run are never merged into this one: a work folder with another fingerprint
is refused (remove it, or give another ``--work-dir``). A shard file that cannot be read back is
computed again.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

from flowverify.errors import InputError
from flowverify.formats.atomic import read_json, write_json_atomic

MANIFEST = "manifest.json"


def default_work_dir(output: str | Path) -> Path:
    """``<output>.shards`` beside the output (a folder or a file)."""
    out = Path(output)
    return out.with_name(out.name + ".shards")


def fingerprint(kind: str, recipe: dict, inputs: list, plan: list) -> str:
    """sha256 of the recipe, the input files' bytes and the shard plan."""
    h = hashlib.sha256()
    h.update(json.dumps([kind, recipe], sort_keys=True, default=str).encode())
    for shard in plan:  # one at a time: a million detections make no one huge string
        h.update(json.dumps(shard, sort_keys=True, default=str).encode())
    for path in inputs:
        if path is None:
            continue
        h.update(str(path).encode())
        if Path(path).is_file():
            with open(path, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
    return h.hexdigest()


class ShardStore:
    """The shards of one run in ``work_dir``: which are written, write one, read them all."""

    def __init__(self, work_dir: str | Path, kind: str, key: str, n_shards: int):
        self.dir, self.kind, self.key, self.n = Path(work_dir), kind, key, n_shards
        manifest = self.dir / MANIFEST
        if manifest.exists():
            old = read_json(manifest)
            if not isinstance(old, dict) or old.get("fingerprint") != key:
                raise InputError(
                    "the work folder holds the shards of another run (other inputs or options): "
                    "remove it or give another --work-dir",
                    str(self.dir),
                )
        else:
            write_json_atomic(manifest, {"fingerprint": key, "kind": kind, "shards": n_shards})

    def path(self, shard: int) -> Path:
        return self.dir / f"shard-{shard:05d}.json"

    def load(self, shard: int) -> dict | None:
        """The shard's result if it was written by this run, else None."""
        path = self.path(shard)
        if not path.exists():
            return None
        try:
            data = read_json(path)
        except InputError:
            return None
        if not isinstance(data, dict) or data.get("fingerprint") != self.key:
            return None
        if data.get("shard") != shard or not isinstance(data.get("result"), dict):
            return None
        return data["result"]

    def done(self) -> list[int]:
        """The shards already written."""
        return [k for k in range(self.n) if self.load(k) is not None]

    def write(self, shard: int, result: dict) -> None:
        record = {"fingerprint": self.key, "shard": shard, "result": result}
        write_json_atomic(self.path(shard), record)

    def results(self):
        """Every shard's result, in shard order, one at a time (all must be written)."""
        for k in range(self.n):
            result = self.load(k)
            if result is None:
                raise RuntimeError(f"shard {k} of {self.n} is missing from {self.dir}")
            yield result

    def remove(self) -> None:
        """Drop the work folder (the merged outputs are written)."""
        shutil.rmtree(self.dir, ignore_errors=True)
