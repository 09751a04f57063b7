"""The application of ``flowverify serve`` (FastAPI): its routers, limits, errors and metrics.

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
import hmac
import logging
from contextlib import asynccontextmanager
from typing import Annotated

from fastapi import Depends, FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from flowverify.errors import InputError
from flowverify.serve.docs import add_docs
from flowverify.serve.errors import ApiError
from flowverify.serve.handler import RequestHandler
from flowverify.serve.metrics import BodyTooLarge, Metrics, Observe, json_response
from flowverify.serve.queue import InferenceQueue
from flowverify.serve.routes import detection_routes, health_routes, object_routes
from flowverify.serve.settings import ServeSettings

log = logging.getLogger("flowverify.serve")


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
    app.include_router(detection_routes(settings, engine, worker, metrics, secured))
    app.include_router(object_routes(settings, engine, worker, secured))
    app.include_router(health_routes(settings, engine, worker, metrics))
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
        return json_response(exc.status, exc.body(), exc.headers)

    @app.exception_handler(InputError)
    async def _input_error(request, exc: InputError):
        return json_response(422, {"error": "invalid_input", "message": str(exc)}, {})

    @app.exception_handler(BodyTooLarge)
    async def _too_large(request, exc):
        return json_response(
            413,
            ApiError(
                413, "body_too_large", f"the body limit is {settings.max_body_bytes} bytes"
            ).body(),
            {},
        )

    @app.exception_handler(ClientDisconnect)
    async def _gone(request, exc):
        return json_response(
            400, {"error": "client_disconnected", "message": "the body was cut off"}, {}
        )

    @app.exception_handler(RequestValidationError)
    async def _invalid(request, exc: RequestValidationError):
        parts = [
            f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg', 'invalid')}"
            for e in exc.errors()[:5]
        ]
        return json_response(422, {"error": "invalid_parameter", "message": "; ".join(parts)}, {})

    @app.exception_handler(StarletteHTTPException)
    async def _http(request, exc: StarletteHTTPException):
        return json_response(
            exc.status_code,
            {"error": f"http_{exc.status_code}", "message": str(exc.detail)},
            exc.headers or {},
        )

    @app.exception_handler(Exception)
    async def _internal(request, exc: Exception):
        log.exception("internal error on %s %s", request.method, request.url.path)
        return json_response(
            500, {"error": "internal", "message": f"{type(exc).__name__} (logged)"}, {}
        )
