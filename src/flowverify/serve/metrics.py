"""The service's metrics (Prometheus) and its ASGI middleware, which counts every request and
enforces the body limit as the bytes arrive."""

import os
import time

from fastapi.responses import JSONResponse
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

from flowverify.serve.errors import ApiError

LATENCY_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120)


class BodyTooLarge(Exception):
    pass


class Metrics:
    """Prometheus metrics of one worker; across workers when ``$PROMETHEUS_MULTIPROC_DIR`` is set."""

    def __init__(self):
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "flowverify_requests", "HTTP requests", ["endpoint", "method", "status"], registry=r
        )
        self.latency = Histogram(
            "flowverify_request_seconds",
            "request latency",
            ["endpoint"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.stage = Histogram(
            "flowverify_stage_seconds",
            "time per stage",
            ["stage"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.queue = Gauge(
            "flowverify_queue_depth",
            "requests running or waiting for the inference thread",
            multiprocess_mode="livesum",
            registry=r,
        )
        self.verified = Counter(
            "flowverify_detections_verified", "detections verified", ["passed"], registry=r
        )

    def text(self) -> bytes:
        if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
            from prometheus_client import multiprocess

            registry = CollectorRegistry()
            multiprocess.MultiProcessCollector(registry)
            return generate_latest(registry)
        return generate_latest(self.registry)


class Observe:
    """ASGI middleware: body-size limit (as the bytes arrive) and request metrics per route."""

    def __init__(self, app, metrics: Metrics, max_body: int):
        self.app, self.metrics, self.max_body = app, metrics, max_body

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        status = [500]
        t0 = time.perf_counter()

        async def send_observed(message):
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            length = dict(scope["headers"]).get(b"content-length")
            if length is not None and (not length.isdigit() or int(length) > self.max_body):
                err = ApiError(413, "body_too_large", f"the body limit is {self.max_body} bytes")
                return await json_response(err.status, err.body(), {})(
                    scope, receive, send_observed
                )
            received = 0

            async def receive_limited():
                nonlocal received
                message = await receive()
                received += len(message.get("body", b""))
                if received > self.max_body:
                    raise BodyTooLarge
                return message

            await self.app(scope, receive_limited, send_observed)
        finally:
            route = scope.get("route")
            endpoint = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(endpoint, scope["method"], str(status[0])).inc()
            self.metrics.latency.labels(endpoint).observe(time.perf_counter() - t0)


def json_response(status: int, body: dict, headers: dict) -> JSONResponse:
    return JSONResponse(body, status_code=status, headers=headers)
