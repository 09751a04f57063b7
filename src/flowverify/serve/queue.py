"""One worker's inference thread and its bounded queue: a request is admitted only while fewer
than ``queue_size`` are running or waiting; beyond that it gets ``503`` with ``Retry-After``."""

import asyncio
import logging
import math
import time
from concurrent.futures import ThreadPoolExecutor

from flowverify.serve.errors import ApiError
from flowverify.serve.handler import RequestHandler
from flowverify.serve.metrics import Metrics
from flowverify.serve.settings import ServeSettings

log = logging.getLogger("flowverify.serve")


class InferenceQueue:
    """The inference thread and its bounded queue."""

    def __init__(self, engine: RequestHandler, settings: ServeSettings, metrics: Metrics):
        self.engine, self.settings, self.metrics = engine, settings, metrics
        self.executor = ThreadPoolExecutor(1, thread_name_prefix="flowverify-inference")
        self.pending = 0
        self.service_s = 1.0  # running mean of a job's time, for Retry-After
        self.ready = False
        self.load_error: str | None = None

    def admit(self) -> None:
        if not self.ready:
            message = self.load_error or "the models are loading"
            raise ApiError(503, "not_ready", message, {"Retry-After": "5"})
        if self.pending >= self.settings.queue_size:
            wait = max(1, math.ceil(self.service_s * self.pending))
            raise ApiError(
                503,
                "overloaded",
                f"{self.pending} requests are queued on this worker; retry in {wait} s",
                {"Retry-After": str(wait)},
            )

    async def run(self, fn, *args):
        """``(result, queue_ms)`` of ``fn(*args)`` on the inference thread."""
        self.admit()
        self.pending += 1
        self.metrics.queue.inc()
        submitted = time.perf_counter()
        started = [submitted]

        def job():
            started[0] = time.perf_counter()
            return fn(*args)

        try:
            result = await asyncio.get_running_loop().run_in_executor(self.executor, job)
        finally:
            self.pending -= 1
            self.metrics.queue.dec()
            took = time.perf_counter() - started[0]
            self.service_s = 0.8 * self.service_s + 0.2 * took
        return result, (started[0] - submitted) * 1e3

    def load(self) -> None:
        try:
            self.engine.load()
            self.ready = True
            log.info(
                "ready: %d objects, matcher %s", len(self.engine.objects), self.settings.matcher
            )
        except Exception as exc:  # a worker that cannot load says so on /readyz
            self.load_error = f"loading failed: {type(exc).__name__}: {exc}"
            log.exception("loading failed")
