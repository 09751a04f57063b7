"""The Ray engine: ``detect`` and ``verify`` in Ray actors, on this machine or a cluster.

* One actor per CPU slot (``--actors``, default: the cluster's CPUs), each building its verifier
  or detector once (models, template features) from the command's recipe
  (:mod:`flowverify.engine.jobs`) and then running shard after shard.
* Images are cut into shards of ``shard_images`` consecutive images (by image id, in the order
  the local engine visits them); at most ``depth`` shards are in flight per actor, so the driver
  holds a bounded number of results however large the dataset (backpressure), and each result is
  written to the work folder (:mod:`flowverify.engine.shards`) as soon as it arrives.
* Faults: an actor whose process dies is restarted by Ray (``max_restarts``) and its pending
  shards retried (``max_task_retries``); a shard whose retries are spent is given to a fresh actor
  (up to ``MAX_RESUBMITS`` times). An image that cannot be read is skipped and reported inside
  its shard, as in the local engine. A rerun after the driver died computes only the shards the
  work folder lacks.
* The merge reads the shards back in order and restores the input's detection order, so
  ``verified.json`` and the score files are byte-identical to the local engine's
  (``verify --jobs 2`` or more: one torch thread per worker on both sides).

Ray is imported here only, and this module only when ``--engine ray`` is chosen.
"""

from __future__ import annotations

import os
import sys
import time
from collections import deque
from pathlib import Path

import ray
from tqdm import tqdm

from flowverify.engine.jobs import (
    detect_shards,
    enter,
    merge_detect,
    merge_verify,
    verify_shards,
)
from flowverify.engine.shards import ShardStore, default_work_dir, fingerprint
from flowverify.errors import InputError
from flowverify.progress import bar, is_quiet

MAX_RESTARTS = 3  # per actor, by Ray
MAX_TASK_RETRIES = 3  # per shard on a restarted actor, by Ray
MAX_RESUBMITS = 3  # per shard on a fresh actor, by this driver
LOCAL_OBJECT_STORE = 200 * 2**20  # bytes, for the instance started when no address is given
DEFAULT_SHARD_IMAGES = 4


class ShardActor:
    """What an actor holds: the runner built once from the recipe."""

    def __init__(self, spec, cwd: str):
        enter(cwd)
        self.runner = spec.build_runner()

    def where(self) -> tuple[int, str]:
        """This actor's process id and Ray node id."""
        return os.getpid(), ray.get_runtime_context().get_node_id()

    def run(self, shard: dict) -> dict:
        return self.runner.run(shard)


def blas_threads() -> int:
    """How many threads numpy's OpenBLAS uses in this process (Linux: asked of the loaded
    library; elsewhere its environment variables, else the CPU count, OpenBLAS's default).

    An actor starts with the same (Ray would set ``OMP_NUM_THREADS=1`` in its workers): a detect
    actor keeps it, as the local ``detect`` runs with the driver's BLAS, and a verify actor limits
    itself to one thread, as the local pool's workers do; numpy's matrix products (FColor's,
    among others) differ in the last bits between 1 and 2 BLAS threads."""
    import ctypes

    try:
        with open("/proc/self/maps") as fh:
            libs = {line.split()[-1] for line in fh if "openblas" in line and ".so" in line}
        for lib in sorted(libs):
            handle = ctypes.CDLL(lib)
            for name in (
                "scipy_openblas_get_num_threads64_",
                "openblas_get_num_threads64_",
                "openblas_get_num_threads",
            ):
                if hasattr(handle, name):
                    return int(getattr(handle, name)())
    except OSError:
        pass
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        if os.environ.get(var, "").isdigit():
            return int(os.environ[var])
    return os.cpu_count() or 1


def _lost_worker_errors() -> tuple:
    """The exceptions that mean a worker died (retry), not that the shard's code failed."""
    names = ("RayActorError", "ActorUnavailableError", "WorkerCrashedError", "ObjectLostError")
    return tuple(getattr(ray.exceptions, n) for n in names if hasattr(ray.exceptions, n))


class RayEngine:
    """Run shards on Ray actors; ``address`` None starts a private single-machine instance
    (``ray.init(address="local")``), "auto" or "HOST:PORT" joins a running cluster; an
    already initialised Ray (``ray.init`` by the caller) is used as it is.

    ``on_shard(engine, shard, result)`` is called on the driver after each computed shard is
    written (progress hooks, tests); ``stats`` says what the last run did."""

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        actors: int | None = None,
        work_dir: str | Path | None = None,
        shard_images: int | None = None,
        progress: bool = True,
        depth: int = 2,
        on_shard=None,
    ):
        if actors is not None and actors < 1:
            raise InputError(f"--actors must be >= 1, got {actors}")
        if shard_images is not None and shard_images < 1:
            raise InputError(f"--shard-images must be >= 1, got {shard_images}")
        self.address, self.n_actors, self.work_dir = address, actors, work_dir
        self.shard_images = shard_images or DEFAULT_SHARD_IMAGES
        self.progress, self.depth, self.on_shard = progress, depth, on_shard
        self.store: ShardStore | None = None
        self.stats: dict = {}
        self.actor_pids: list[int] = []

    # -- the commands ------------------------------------------------------------------------

    def verify(self, spec, dets, paths: dict, verifier=None, output=None):
        """Verdicts aligned with ``dets`` and the skipped images, as ``verify_detections``."""
        shards = verify_shards(dets, paths, self.shard_images)
        self._run("verify", spec, shards, output)
        return merge_verify(len(dets), self.store.results())

    def detect(self, spec, images: list[dict], root, detector=None, output=None):
        """Records, skipped images and wall seconds per detected image, as ``detect_images``."""
        shards = detect_shards(images, self.shard_images)
        t0 = time.perf_counter()
        self._run("detect", spec, shards, output)
        records, skipped = merge_detect(self.store.results())
        done = len(images) - len(skipped)
        return records, skipped, (time.perf_counter() - t0) / max(done, 1)

    def finish(self) -> None:
        """The merged outputs are written: remove the work folder."""
        if self.store is not None:
            self.store.remove()

    # -- the driver --------------------------------------------------------------------------

    def _run(self, kind: str, spec, shards: list[dict], output) -> None:
        from dataclasses import asdict

        work = Path(self.work_dir) if self.work_dir else default_work_dir(output or kind)
        key = fingerprint(kind, asdict(spec), spec_files(spec), shards)
        self.store = ShardStore(work, kind, key, len(shards))
        done = set(self.store.done())
        todo = [k for k in range(len(shards)) if k not in done]
        self.stats = {
            "shards": len(shards),
            "resumed": len(done),
            "computed": 0,
            "resubmitted": 0,
            "result_pids": set(),
        }
        if not todo:
            self._say(f"ray: all {len(shards)} shards already in {work}; merging")
            return
        owns = self._connect()
        try:
            self._compute(kind, spec, shards, todo, work)
        finally:
            if owns:
                ray.shutdown()

    def _connect(self) -> bool:
        """Initialise Ray unless the caller did; True when this engine started it. A HOST:PORT
        that does not answer is bad input (``ray.init`` would retry it for minutes)."""
        if ray.is_initialized():
            return False
        if self.address not in (None, "auto"):
            _check_reachable(self.address)
        kwargs = {"include_dashboard": False, "logging_level": "WARNING"}
        if self.address is None:
            cpus = self.n_actors or os.cpu_count() or 1
            ray.init(
                address="local", num_cpus=cpus, object_store_memory=LOCAL_OBJECT_STORE, **kwargs
            )
        else:
            ray.init(address=self.address, **kwargs)
        return True

    def _compute(self, kind: str, spec, shards: list[dict], todo: list[int], work: Path) -> None:
        t0 = time.perf_counter()
        cpus = int(ray.cluster_resources().get("CPU", 1))
        n = max(1, min(self.n_actors or cpus, len(todo)))
        env = {"OPENBLAS_NUM_THREADS": str(blas_threads())}  # the driver's (see blas_threads)
        remote = ray.remote(
            num_cpus=1,
            max_restarts=MAX_RESTARTS,
            max_task_retries=MAX_TASK_RETRIES,
            runtime_env={"env_vars": env},
        )(ShardActor)
        cwd = os.getcwd()
        actors = [remote.remote(spec, cwd) for _ in range(n)]
        try:
            self._drive(kind, spec, shards, todo, work, remote, actors, t0)
        finally:
            for actor in actors:
                ray.kill(actor, no_restart=True)

    def _drive(self, kind, spec, shards, todo, work, remote, actors, t0) -> None:
        n, cwd = len(actors), os.getcwd()
        where = ray.get([a.where.remote() for a in actors])  # the models are loaded
        self.actor_pids = [pid for pid, _ in where]
        nodes = len({node for _, node in where})
        self.stats.update(actors=n, nodes=nodes, startup_s=time.perf_counter() - t0)
        self._say(
            f"ray: {len(todo)} of {len(shards)} shards to compute ({len(shards) - len(todo)} "
            f"resumed from {work}) on {n} actors, {nodes} nodes"
        )
        lost = _lost_worker_errors()
        pending = deque(todo)
        inflight: dict = {}  # ref -> (shard, actor index)
        load = [0] * n
        resubmits = dict.fromkeys(todo, 0)
        items = 0
        t1 = time.perf_counter()
        unit = "detections verified" if kind == "verify" else "detections found"
        shards_bar = bar(total=len(todo), desc=f"{kind}[ray]", unit="shards", enabled=self.progress)

        def fill() -> None:
            for a in range(n):
                while pending and load[a] < self.depth:
                    k = pending.popleft()
                    inflight[actors[a].run.remote(shards[k])] = (k, a)
                    load[a] += 1

        fill()
        while inflight:
            ready, _ = ray.wait(list(inflight), num_returns=1)
            k, a = inflight.pop(ready[0])
            load[a] -= 1
            try:
                result = ray.get(ready[0])
            except lost:
                resubmits[k] += 1
                if resubmits[k] > MAX_RESUBMITS:
                    raise
                self.stats["resubmitted"] += 1
                self._say(f"ray: shard {k} lost its worker; again on a fresh actor")
                ray.kill(actors[a], no_restart=True)
                actors[a] = remote.remote(spec, cwd)
                pending.appendleft(k)
                fill()
                continue
            self.store.write(k, result)
            self.stats["computed"] += 1
            self.stats["result_pids"].add(result["pid"])
            items += len(result.get("indices", result.get("records", [])))
            if self.on_shard is not None:
                self.on_shard(self, k, result)
            shards_bar.set_postfix_str(f"{items} {unit}", refresh=False)
            shards_bar.update(1)
            fill()
        shards_bar.close()
        self.stats["compute_s"] = time.perf_counter() - t1
        self._say(
            f"ray: computed {self.stats['computed']} shards, resumed {self.stats['resumed']}, "
            f"resubmitted {self.stats['resubmitted']}"
        )

    def _say(self, line: str) -> None:
        if self.progress and not is_quiet():
            tqdm.write(line.strip("\n"), file=sys.stderr)


def _check_reachable(address: str, timeout: float = 10.0) -> None:
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        raise InputError(f"--ray-address must be 'auto' or HOST:PORT, got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout).close()
    except OSError as exc:
        raise InputError(
            f"no Ray cluster answers at {address} ({exc}): start one with `ray start --head` "
            "or check the address"
        ) from None


def spec_files(spec) -> list[str]:
    """The recipe's input files whose bytes the fingerprint covers (objects, config, weights)."""
    out = [spec.objects]
    for name in ("config", "weights"):
        value = getattr(spec, name, None)
        if value and Path(value).is_file():
            out.append(value)
    return out
