"""Where the networks run: eager PyTorch, ONNX Runtime or OpenVINO (``--runtime``).

The same network, the same weights: the exported graphs (:mod:`flowverify.match.onnx_export`)
are built on first use into a cache folder keyed by the manifest's ``key`` (the weights' sha256
and the defining modules' source), so a cached graph never outlives its weights or its code.
The cache is ``$FLOWVERIFY_CACHE``, else ``$XDG_CACHE_HOME/flowverify``, else
``~/.cache/flowverify``.

The runtime is chosen per call (``runtime=``), else by :func:`chosen` (a context), else by
``$FLOWVERIFY_RUNTIME``, else per network by :data:`DEFAULTS`. Without the ``runtime`` extra an
ONNX runtime falls back to torch, saying so in one line on stderr.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import os
import sys
from contextvars import ContextVar
from pathlib import Path

import numpy as np

from flowverify.errors import InputError

RUNTIMES = ("torch", "onnx", "openvino")
# Chosen by measurement, every runtime interleaved in one process on this 2-core machine at one
# thread (docs/benchmarks.md, "Runtimes"): the detector on ONNX Runtime took 0.84x torch's
# time with the same detections (OpenVINO 0.87x); FlowMatchNet's encoders 0.51x (OpenVINO
# 0.62-0.65x), its decoders 1.00-1.01x (0.96-0.99x), the verifier 0.90x (0.93x), the same
# verdicts (benchmarks/bench_flowmatch.py, bench_detect.py, bench_verify.py --runtimes).
DEFAULTS = {"detector": "onnx", "flowmatchnet": "onnx"}
ENV = "FLOWVERIFY_RUNTIME"
PACKAGES = {"onnx": "onnxruntime", "openvino": "openvino"}  # runtime -> the module it needs
INSTALL = "pip install -c constraints.txt -e '.[runtime]'"
_chosen: ContextVar[str | None] = ContextVar("flowverify_runtime", default=None)


def check(runtime: str) -> str:
    if runtime not in RUNTIMES:
        raise InputError(f"unknown runtime {runtime!r}: use {', '.join(RUNTIMES)}")
    return runtime


def available(runtime: str) -> bool:
    """Whether ``runtime`` can run here (its package and, to export, ``onnx`` installed)."""
    if runtime == "torch":
        return True
    return all(importlib.util.find_spec(m) is not None for m in (PACKAGES[runtime], "onnx"))


def resolve(runtime: str | None = None, network: str = "flowmatchnet") -> str:
    """The runtime to use for ``network`` ("flowmatchnet" or "detector"; see the module
    docstring); torch, with one line on stderr, where the chosen one is not installed."""
    name = check(runtime or _chosen.get() or os.environ.get(ENV) or DEFAULTS[network])
    if not available(name):
        _fall_back(name)
        return "torch"
    return name


@functools.cache
def _fall_back(name: str) -> None:
    print(
        f"flowverify: runtime {name!r} is not installed ({INSTALL}); running on torch",
        file=sys.stderr,
    )


@contextlib.contextmanager
def chosen(runtime: str | None):
    """Within the block, ``runtime`` (when not None) is the default of :func:`resolve`."""
    token = _chosen.set(None if runtime is None else check(runtime))
    try:
        yield
    finally:
        _chosen.reset(token)


def cache_root() -> Path:
    if os.environ.get("FLOWVERIFY_CACHE"):
        return Path(os.environ["FLOWVERIFY_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "flowverify"


def cached_export(model: str, build, weights_name: str, weights_path: str | None) -> Path:
    """The folder of ``model``'s exported graphs for these weights, exported (``build(folder)``
    writes them) on first use. Concurrent first uses each export to a folder of their own and
    one wins the rename; the others' are removed."""
    # lazy: onnx_export loads torch, and `flowverify --help` imports this module
    from flowverify.match import onnx_export

    hashes = onnx_export.weight_files(model, weights_name, weights_path)
    key = onnx_export.cache_key(model, hashes)
    folder = cache_root() / "graphs" / f"{model}-{key[:20]}"
    if (folder / onnx_export.MANIFEST).is_file():
        return folder
    scratch = folder.with_name(f"{folder.name}.{os.getpid()}")
    try:
        build(scratch)
    except OSError as exc:
        raise InputError(
            f"cannot write the exported graphs' cache ({exc.strerror or exc}): set "
            "FLOWVERIFY_CACHE to a writable folder, or use the runtime torch",
            str(folder.parent),
        ) from None
    try:
        os.replace(scratch, folder)
    except OSError:  # another process finished first: its graphs are the same
        import shutil

        shutil.rmtree(scratch, ignore_errors=True)
    return folder


class Graph:
    """One exported graph on ONNX Runtime or OpenVINO, called with tensors, giving tensors.

    A session is made on first use in each process and thread count (``torch.get_num_threads()``
    then: the runtimes use as many as torch would): an ONNX Runtime session's thread pool does
    not survive the fork of ``verify --jobs``."""

    def __init__(self, path: str | os.PathLike, runtime: str):
        self.path, self.runtime = str(path), runtime
        self._sessions: dict[tuple[int, int], object] = {}

    def __call__(self, *inputs):
        """Tensors in, tensors out (the graph's inputs and outputs in their order)."""
        import torch

        run = self._session()
        arrays = [np.ascontiguousarray(x.detach().numpy(), dtype=np.float32) for x in inputs]
        return [torch.from_numpy(o) for o in run(arrays)]

    def _session(self):
        import torch

        key = (os.getpid(), torch.get_num_threads())
        if key not in self._sessions:
            make = _ort_session if self.runtime == "onnx" else _openvino_session
            self._sessions[key] = make(self.path, key[1])
        return self._sessions[key]

    def __getstate__(self) -> dict:  # sessions are not picklable; a copy makes its own
        return {"path": self.path, "runtime": self.runtime, "_sessions": {}}


def ort_options(threads: int):
    """The ONNX Runtime session options every graph runs with (``benchmarks/profile_graphs.py``
    adds the profiler to them)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    # (the memory arena stays on: without it a match took 1.4x as long, measured interleaved)
    return options


def _ort_session(path: str, threads: int):
    import onnxruntime as ort

    options = ort_options(threads)
    session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]

    def run(arrays: list[np.ndarray]) -> list[np.ndarray]:
        return session.run(None, dict(zip(names, arrays, strict=True)))

    return run


def _openvino_session(path: str, threads: int):
    import openvino as ov

    config = {
        "INFERENCE_NUM_THREADS": threads,
        "INFERENCE_PRECISION_HINT": "f32",  # no bf16/f16 on CPUs that have them: the same numbers
        "PERFORMANCE_HINT": "LATENCY",
        "NUM_STREAMS": 1,
        "ENABLE_CPU_PINNING": False,
    }
    compiled = ov.Core().compile_model(path, "CPU", config)
    request = compiled.create_infer_request()

    def run(arrays: list[np.ndarray]) -> list[np.ndarray]:
        request.infer(arrays)
        # the request's output buffers are reused by the next call: copy
        return [request.get_output_tensor(i).data.copy() for i in range(len(compiled.outputs))]

    return run
