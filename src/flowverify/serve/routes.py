"""The service's routers: detections (``/v1/detect``, ``/v1/verify``), objects (``/v1/objects``)
and health (``/healthz``, ``/readyz``, ``/metrics``).

No ``from __future__ import annotations`` here: FastAPI reads annotations at run time.
"""

import functools
import time
from typing import Annotated

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST

from flowverify.errors import InputError
from flowverify.serve.errors import ApiError
from flowverify.serve.forms import (
    enrol_fields,
    files_of,
    image_body,
    one_image,
    read_form,
    strict_json,
    text_of,
)
from flowverify.serve.handler import RequestHandler
from flowverify.serve.images import encode_png
from flowverify.serve.metrics import Metrics, json_response
from flowverify.serve.queue import InferenceQueue
from flowverify.serve.schemas import (
    ENROLL_BODY,
    ERRORS,
    IMAGE_BODY,
    VERIFY_BODY,
    Deleted,
    DetectionsResponse,
    ErrorBody,
    MinProbability,
    ObjectId,
    ObjectInfo,
    ObjectList,
    Viewpoints,
)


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


def detection_routes(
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
        data = await image_body(request)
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
        form = await read_form(request, 1, {"image", "detections"}, {"image", "detections"})
        image = await one_image(form)
        detections = strict_json(text_of(form, "detections") or "", "detections")
        (records, ms), queue_ms = await worker.run(
            engine.verify, image, detections, viewpoints, min_probability
        )
        return _respond(records, ms, queue_ms, t0)

    return router


def _object_info(row: dict) -> dict:
    """An object's catalogue row with the URLs of its templates."""
    urls = [f"/v1/objects/{row['id']}/templates/{i}" for i in range(row["views"])]
    return {**row, "templates": urls}


def object_routes(settings, engine: RequestHandler, worker: InferenceQueue, secured):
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
        form = await read_form(request, 2 * settings.max_photos, fields, {"name", "photos"})
        name = text_of(form, "name") or ""
        negative, cid = enrol_fields(form)
        photos, masks = await files_of(form, "photos"), await files_of(form, "masks")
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


def health_routes(settings, engine: RequestHandler, worker: InferenceQueue, metrics: Metrics):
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
            return json_response(
                503, {"error": "not_ready", "message": message}, {"Retry-After": "5"}
            )
        return {"ready": True, "objects": len(engine.catalog()), "matcher": settings.matcher}

    @router.get("/metrics", response_class=Response, summary="Prometheus metrics (text format)")
    def prometheus():
        return Response(metrics.text(), media_type=CONTENT_TYPE_LATEST)

    return router
