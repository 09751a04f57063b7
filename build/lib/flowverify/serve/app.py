"""The HTTP routes of ``flowverify serve`` (FastAPI), with their limits, errors and metrics.

One worker = one process = one :class:`~flowverify.serve.handler.RequestHandler` used by one inference
thread. A request is admitted only while fewer than ``queue_size`` requests are running or
waiting on that thread; beyond that it gets ``503`` with ``Retry-After`` (the queue's expected
wait), so latency stays bounded under overload. Bodies are counted as they arrive (``413`` past
``max_body_bytes``, whatever ``Content-Length`` claims), images are checked for their pixel count
before they are decoded. Every refusal is a 4xx (or 503) with ``{"error", "message"}``; an
unexpected exception is a 500 with the same shape and a logged traceback, and the worker lives on.

No ``from __future__ import annotations`` here: FastAPI reads the routes' annotations at run time.
"""

import asyncio
import functools
import hmac
import json
import logging
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from typing import Annotated

from fastapi import APIRouter, Depends, FastAPI, Path, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from flowverify.errors import InputError
from flowverify.serve.docs import add_docs
from flowverify.serve.errors import ApiError
from flowverify.serve.handler import RequestHandler
from flowverify.serve.images import encode_png
from flowverify.serve.settings import ServeSettings

log = logging.getLogger("flowverify.serve")
RAW_TYPES = ("image/", "application/octet-stream")
MAX_VIEWPOINTS = 64
ObjectId = Annotated[int, Path(ge=0, lt=2**31)]
Viewpoints = Annotated[
    int | None,
    Query(ge=1, le=MAX_VIEWPOINTS, description="verify with this many equally spaced viewpoints"),
]
MinProbability = Annotated[
    float | None,
    Query(
        ge=0.0,
        le=1.0,
        description="the operating point: passed when the verification probability is above "
        "it (default: the server's)",
    ),
]
LATENCY_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120)


# -- response models (they are the OpenAPI schema) ----------------------------------------------
class ErrorBody(BaseModel):
    error: str
    message: str


class Detection(BaseModel):
    """One detection: COCO ``bbox [x, y, w, h]`` in image pixels; see flowverify.serve.handler."""

    id: int
    category_id: int
    category_name: str
    bbox: list[float]
    score: float
    detector_score: float
    passed: bool | None
    best_viewpoint: int | None
    viewpoints: list[int]
    scores: dict[str, list[float | None]]
    failed_tests: list[str]
    probability: float | None = None  # the verification probability (null: the pass rule)


class Timings(BaseModel):
    queue_ms: float
    decode_ms: float
    detect_ms: float | None = None
    verify_ms: float
    total_ms: float


class DetectionsResponse(BaseModel):
    detections: list[Detection]
    matcher: str
    timings: Timings


class ObjectInfo(BaseModel):
    id: int
    name: str
    views: int
    source: str  # "objects" (the --objects list, read-only) or "store" (enrolled through the API)
    mask_sources: list[str] | None
    negative: bool  # a distractor, "not this one": a rival of the others, never detected
    templates: list[str]  # URLs of the template images (RGBA PNG, mask in alpha)


class ObjectList(BaseModel):
    objects: list[ObjectInfo]


class Deleted(BaseModel):
    deleted: int


ERRORS = {code: {"model": ErrorBody} for code in (400, 401, 404, 409, 413, 415, 422, 503)}
IMAGE_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image"],
                    "properties": {"image": {"type": "string", "format": "binary"}},
                }
            },
            "image/png": {"schema": {"type": "string", "format": "binary"}},
            "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}
VERIFY_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image", "detections"],
                    "properties": {
                        "image": {"type": "string", "format": "binary"},
                        "detections": {
                            "type": "string",
                            "description": 'JSON list of {"bbox": [x, y, w, h], "category_id": int, "score": float}',
                        },
                    },
                }
            }
        },
    }
}
ENROLL_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["name", "photos"],
                    "properties": {
                        "name": {"type": "string"},
                        "photos": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                        },
                        "masks": {"type": "array", "items": {"type": "string", "format": "binary"}},
                        "category_id": {"type": "integer"},
                        "negative": {"type": "boolean"},
                    },
                }
            }
        },
    }
}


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
                return await _json(err.status, err.body(), {})(scope, receive, send_observed)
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


def _json(status: int, body: dict, headers: dict) -> JSONResponse:
    return JSONResponse(body, status_code=status, headers=headers)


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


def _strict_json(text: str, what: str):
    def refuse(name):
        raise ValueError(f"{name} is not valid JSON")

    try:
        return json.loads(text, parse_constant=refuse)
    except (ValueError, RecursionError) as exc:
        raise ApiError(422, "invalid_json", f"{what}: {exc}") from None


async def _form(request: Request, files: int, fields: set[str], required: set[str]):
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith("multipart/form-data"):
        raise ApiError(415, "unsupported_media_type", "send multipart/form-data")
    form = await request.form(max_files=files, max_fields=len(fields) + 1)
    extra = sorted(set(form.keys()) - fields)
    if extra:
        raise ApiError(
            422, "unexpected_field", f"unexpected form fields {extra}; known: {sorted(fields)}"
        )
    missing = sorted(required - set(form.keys()))
    if missing:
        raise ApiError(422, "missing_field", f"missing form fields {missing}")
    return form


async def _file(form, key: str) -> list[bytes]:
    out = []
    for part in form.getlist(key):
        if isinstance(part, str):
            raise ApiError(422, "not_a_file", f"form field {key!r} must be a file upload")
        out.append(await part.read())
    return out


def _text(form, key: str) -> str | None:
    values = form.getlist(key)
    if len(values) > 1:
        raise ApiError(422, "repeated_field", f"form field {key!r} given {len(values)} times")
    if values and not isinstance(values[0], str):
        raise ApiError(422, "not_text", f"form field {key!r} must be text, not a file")
    return values[0] if values else None


async def _one_image(form) -> bytes:
    files = await _file(form, "image")
    if len(files) != 1:
        raise ApiError(422, "image_count", "send exactly one image per request")
    return files[0]


async def _image_body(request: Request) -> bytes:
    """The image of a request: the ``image`` part of a multipart form, or the raw body."""
    ctype = request.headers.get("content-type", "")
    if ctype.startswith("multipart/form-data"):
        return await _one_image(await _form(request, 1, {"image"}, {"image"}))
    if ctype.startswith(RAW_TYPES):
        return await request.body()
    raise ApiError(
        415,
        "unsupported_media_type",
        "send multipart/form-data with an 'image' part, or the image bytes with "
        "Content-Type image/png, image/jpeg or application/octet-stream",
    )


def app_from_env() -> FastAPI:
    """The uvicorn factory: settings from ``$FLOWVERIFY_SERVE_SETTINGS`` (set by the CLI)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return create_app(ServeSettings.from_env())


def create_app(settings: ServeSettings, engine: RequestHandler | None = None) -> FastAPI:
    """The application of one worker; models load in the background (``/readyz`` says when):
    the error handlers (:func:`_add_error_handlers`) and three routers, detections
    (:func:`_detection_routes`), objects (:func:`_object_routes`) and health
    (:func:`_health_routes`), the first two behind the API key (:func:`_authorisation`)."""
    engine = engine or RequestHandler(settings)
    metrics = Metrics()
    worker = InferenceQueue(engine, settings, metrics)

    @asynccontextmanager
    async def lifespan(app):
        loading = asyncio.get_running_loop().run_in_executor(worker.executor, worker.load)
        yield
        loading.cancel()
        worker.executor.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(
        title="FlowVerify",
        version="1",
        summary="Precise object instance detection: a one-shot detector and verifiers.",
        lifespan=lifespan,
        docs_url=None,  # FastAPI's /docs and /redoc load from a CDN; add_docs serves local files
        redoc_url=None,
    )
    add_docs(app)
    app.state.worker = worker
    app.add_middleware(Observe, metrics=metrics, max_body=settings.max_body_bytes)
    _add_error_handlers(app, settings)
    secured = [Depends(_authorisation(settings))]
    app.include_router(_detection_routes(settings, engine, worker, metrics, secured))
    app.include_router(_object_routes(settings, engine, worker, secured))
    app.include_router(_health_routes(settings, engine, worker, metrics))
    return app


def _authorisation(settings: ServeSettings):
    """The dependency that checks the API key (none configured: every request passes)."""
    bearer = HTTPBearer(auto_error=False)

    def authorised(creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> None:
        if not settings.api_keys:
            return
        given = (creds.credentials if creds else "").encode()
        ok = False
        for key in settings.api_keys:  # compare with every key, in constant time each
            ok |= hmac.compare_digest(given, key.encode())
        if not ok:
            raise ApiError(
                401,
                "unauthorized",
                "missing or wrong API key (Authorization: Bearer KEY)",
                {"WWW-Authenticate": "Bearer"},
            )

    return authorised


def _add_error_handlers(app: FastAPI, settings: ServeSettings) -> None:
    """Every error as the service's JSON body: ``{"error": code, "message": ...}``."""

    @app.exception_handler(ApiError)
    async def _api_error(request, exc: ApiError):
        return _json(exc.status, exc.body(), exc.headers)

    @app.exception_handler(InputError)
    async def _input_error(request, exc: InputError):
        return _json(422, {"error": "invalid_input", "message": str(exc)}, {})

    @app.exception_handler(BodyTooLarge)
    async def _too_large(request, exc):
        return _json(
            413,
            ApiError(
                413, "body_too_large", f"the body limit is {settings.max_body_bytes} bytes"
            ).body(),
            {},
        )

    @app.exception_handler(ClientDisconnect)
    async def _gone(request, exc):
        return _json(400, {"error": "client_disconnected", "message": "the body was cut off"}, {})

    @app.exception_handler(RequestValidationError)
    async def _invalid(request, exc: RequestValidationError):
        parts = [
            f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg', 'invalid')}"
            for e in exc.errors()[:5]
        ]
        return _json(422, {"error": "invalid_parameter", "message": "; ".join(parts)}, {})

    @app.exception_handler(StarletteHTTPException)
    async def _http(request, exc: StarletteHTTPException):
        return _json(
            exc.status_code,
            {"error": f"http_{exc.status_code}", "message": str(exc.detail)},
            exc.headers or {},
        )

    @app.exception_handler(Exception)
    async def _internal(request, exc: Exception):
        log.exception("internal error on %s %s", request.method, request.url.path)
        return _json(500, {"error": "internal", "message": f"{type(exc).__name__} (logged)"}, {})


def _detections_body(
    settings, metrics: Metrics, records: list[dict], ms: dict, queue_ms: float, t0: float
) -> dict:
    """A detections response, its stages and verdicts counted in ``metrics``."""
    for stage in ("decode", "detect", "verify"):
        if f"{stage}_ms" in ms:
            metrics.stage.labels(stage).observe(ms[f"{stage}_ms"] / 1e3)
    for r in records:
        if r["passed"] is not None:
            metrics.verified.labels(str(r["passed"]).lower()).inc()
    total = (time.perf_counter() - t0) * 1e3
    timings = {**ms, "queue_ms": queue_ms, "total_ms": total}
    return {"detections": records, "matcher": settings.matcher, "timings": timings}


def _detection_routes(
    settings, engine: RequestHandler, worker: InferenceQueue, metrics: Metrics, secured
):
    """``/v1/detect`` and ``/v1/verify``."""
    router = APIRouter()
    _respond = functools.partial(_detections_body, settings, metrics)
    returns_detections = {
        "response_model": DetectionsResponse,
        "responses": ERRORS,
        "dependencies": secured,
    }

    @router.post(
        "/v1/detect",
        openapi_extra=IMAGE_BODY,
        summary="Detect (and verify) the enrolled objects in an image",
        **returns_detections,
    )
    async def detect(
        request: Request,
        object_ids: Annotated[
            list[int] | None, Query(description="only these objects (repeat the parameter)")
        ] = None,
        top_k: Annotated[int, Query(ge=1, le=settings.max_top_k)] = settings.default_top_k,
        verify: Annotated[bool, Query(description="false: the detector only")] = True,
        viewpoints: Viewpoints = None,
        min_probability: MinProbability = None,
    ):
        t0 = time.perf_counter()
        worker.admit()
        data = await _image_body(request)
        (records, ms), queue_ms = await worker.run(
            engine.detect, data, object_ids, top_k, verify, viewpoints, min_probability
        )
        return _respond(records, ms, queue_ms, t0)

    @router.post(
        "/v1/verify",
        openapi_extra=VERIFY_BODY,
        summary="Verify the caller's boxes (any detector's) in an image",
        **returns_detections,
    )
    async def verify(
        request: Request, viewpoints: Viewpoints = None, min_probability: MinProbability = None
    ):
        t0 = time.perf_counter()
        worker.admit()
        form = await _form(request, 1, {"image", "detections"}, {"image", "detections"})
        image = await _one_image(form)
        detections = _strict_json(_text(form, "detections") or "", "detections")
        (records, ms), queue_ms = await worker.run(
            engine.verify, image, detections, viewpoints, min_probability
        )
        return _respond(records, ms, queue_ms, t0)

    return router


def _object_info(row: dict) -> dict:
    """An object's catalogue row with the URLs of its templates."""
    urls = [f"/v1/objects/{row['id']}/templates/{i}" for i in range(row["views"])]
    return {**row, "templates": urls}


def _enrol_fields(form) -> tuple[bool, int | None]:
    """An enrolment form's ``negative`` (true / false) and ``category_id`` (1 .. 2^31 - 1, or
    None: the next free one)."""
    negative = _text(form, "negative") or "false"
    if negative not in ("true", "false"):
        raise ApiError(
            422, "invalid_parameter", f"negative must be true or false, got {negative[:20]!r}"
        )
    cid_text = _text(form, "category_id")
    try:
        cid = None if cid_text is None else int(cid_text)
    except ValueError:
        raise ApiError(
            422, "invalid_parameter", f"category_id must be an integer, got {cid_text[:20]!r}"
        ) from None
    if cid is not None and not 0 < cid < 2**31:
        raise ApiError(422, "invalid_parameter", "category_id must be in 1 .. 2^31 - 1")
    return negative == "true", cid


def _object_routes(settings, engine: RequestHandler, worker: InferenceQueue, secured):
    """``/v1/objects``: enrol, list, get, a template's PNG, delete."""
    router = APIRouter()

    @router.post(
        "/v1/objects",
        response_model=ObjectInfo,
        status_code=201,
        responses=ERRORS,
        openapi_extra=ENROLL_BODY,
        dependencies=secured,
        summary="Enrol an object from a few photos (masks given, from alpha, or extracted)",
    )
    async def enroll(request: Request):
        worker.admit()
        fields = {"name", "photos", "masks", "category_id", "negative"}
        form = await _form(request, 2 * settings.max_photos, fields, {"name", "photos"})
        name = _text(form, "name") or ""
        negative, cid = _enrol_fields(form)
        photos, masks = await _file(form, "photos"), await _file(form, "masks")
        entry, _ = await worker.run(engine.enroll, name, photos, masks or None, cid, negative)
        row = next(r for r in engine.catalog() if r["id"] == entry["category_id"])
        return _object_info(row)

    @router.get("/v1/objects", response_model=ObjectList, responses=ERRORS, dependencies=secured)
    def list_objects():
        return {"objects": [_object_info(r) for r in engine.catalog()]}

    @router.get(
        "/v1/objects/{object_id}", response_model=ObjectInfo, responses=ERRORS, dependencies=secured
    )
    def get_object(object_id: ObjectId):
        row = next((r for r in engine.catalog() if r["id"] == object_id), None)
        if row is None:
            raise ApiError(404, "unknown_object", f"no object with id {object_id}")
        return _object_info(row)

    @router.get(
        "/v1/objects/{object_id}/templates/{view}",
        responses={200: {"content": {"image/png": {}}}, **ERRORS},
        response_class=Response,
        dependencies=secured,
        summary="A template as RGBA PNG (the mask in the alpha channel)",
    )
    def get_template(object_id: ObjectId, view: Annotated[int, Path(ge=0, lt=10_000)]):
        try:
            rgba = engine.template(object_id, view)
        except InputError:  # deleted by another request while being read
            raise ApiError(404, "unknown_object", f"no object with id {object_id}") from None
        return Response(encode_png(rgba), media_type="image/png")

    @router.delete(
        "/v1/objects/{object_id}", response_model=Deleted, responses=ERRORS, dependencies=secured
    )
    async def delete_object(object_id: ObjectId):
        await worker.run(engine.delete, object_id)
        return {"deleted": object_id}

    return router


def _health_routes(settings, engine: RequestHandler, worker: InferenceQueue, metrics: Metrics):
    """``/healthz``, ``/readyz`` and ``/metrics`` (no API key)."""
    router = APIRouter()

    @router.get("/healthz", summary="Liveness: the process answers")
    def healthz():
        return {"status": "ok"}

    @router.get(
        "/readyz", responses={503: {"model": ErrorBody}}, summary="Readiness: models loaded"
    )
    def readyz():
        if not worker.ready:
            message = worker.load_error or "the models are loading"
            return _json(503, {"error": "not_ready", "message": message}, {"Retry-After": "5"})
        return {"ready": True, "objects": len(engine.catalog()), "matcher": settings.matcher}

    @router.get("/metrics", response_class=Response, summary="Prometheus metrics (text format)")
    def prometheus():
        return Response(metrics.text(), media_type=CONTENT_TYPE_LATEST)

    return router
