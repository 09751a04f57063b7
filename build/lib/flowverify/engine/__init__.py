"""Engines that run ``detect`` and ``verify`` over a whole dataset.

``local`` (the default) is the single-machine path of :mod:`flowverify.verify.batch` and
:mod:`flowverify.detect.batch`: a fork pool (``verify --jobs``) or one process. ``ray`` runs the
same per-image code in Ray actors, on one machine or a cluster (:mod:`flowverify.engine.ray_engine`):
images are cut into shards (:mod:`flowverify.engine.shards`), each shard's results are written
atomically to a work folder as it finishes, and the merge gives back exactly what the local
engine computes, in the input's detection order, so the files written from it are byte-identical.

An engine has ``verify(spec, dets, paths, verifier)``, ``detect(spec, images, root)`` and
``finish()`` (called once the merged outputs are written; the ray engine then removes its work
folder). The recipes in :mod:`flowverify.engine.jobs` say how a worker builds its verifier or
detector, so that the models are loaded once per worker, not once per task.
"""

from __future__ import annotations

from pathlib import Path

from flowverify.engine.local import LocalEngine
from flowverify.errors import InputError

ENGINES = ("local", "ray")
RAY_INSTALL = 'pip install -c constraints.txt -e ".[ray]"'


def make_engine(
    name: str,
    jobs: int | None = 1,
    address: str | None = None,
    actors: int | None = None,
    work_dir: str | Path | None = None,
    shard_images: int | None = None,
    progress: bool = True,
):
    """The engine called ``name``; Ray is imported only for ``"ray"`` (a one-line
    :class:`InputError` naming the install command when it is missing)."""
    if name == "local":
        given = {
            "--ray-address": address,
            "--actors": actors,
            "--work-dir": work_dir,
            "--shard-images": shard_images,
        }
        extra = [flag for flag, value in given.items() if value is not None]
        if extra:
            raise InputError(f"{', '.join(extra)} need --engine ray")

        return LocalEngine(jobs=jobs, progress=progress)
    if name != "ray":
        raise InputError(f"unknown engine {name!r}: use one of {ENGINES}")
    try:
        import ray  # noqa: F401
    except ImportError:
        raise InputError(f"--engine ray needs Ray, which is not installed: {RAY_INSTALL}") from None
    from flowverify.engine.ray_engine import RayEngine  # lazy: Ray is an optional extra

    return RayEngine(
        address=address,
        actors=actors,
        work_dir=work_dir,
        shard_images=shard_images,
        progress=progress,
    )
