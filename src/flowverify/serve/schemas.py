"""The service's request and response shapes, which are its OpenAPI schema: the response models,
the query parameters' types and the multipart request bodies (each described once, by
:func:`multipart_body`).

No ``from __future__ import annotations`` here: FastAPI reads annotations at run time.
"""

from typing import Annotated

from fastapi import Path, Query
from pydantic import BaseModel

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
    # another box of its object in the image is more probable (absolute-2026's de-duplication)
    duplicate: bool | None = None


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

BINARY = {"type": "string", "format": "binary"}


def multipart_body(required: list[str], properties: dict, raw_image: bool = False) -> dict:
    """The OpenAPI ``requestBody`` of a multipart form with ``properties`` (``required`` of them);
    ``raw_image``: the image's bytes may also come as the whole body."""
    schema = {"type": "object", "required": required, "properties": properties}
    content = {"multipart/form-data": {"schema": schema}}
    if raw_image:
        for media in ("image/png", "image/jpeg", "application/octet-stream"):
            content[media] = {"schema": BINARY}
    return {"requestBody": {"required": True, "content": content}}


IMAGE_BODY = multipart_body(["image"], {"image": BINARY}, raw_image=True)
VERIFY_BODY = multipart_body(
    ["image", "detections"],
    {
        "image": BINARY,
        "detections": {
            "type": "string",
            "description": 'JSON list of {"bbox": [x, y, w, h], "category_id": int, "score": float}',
        },
    },
)
ENROLL_BODY = multipart_body(
    ["name", "photos"],
    {
        "name": {"type": "string"},
        "photos": {"type": "array", "items": BINARY},
        "masks": {"type": "array", "items": BINARY},
        "category_id": {"type": "integer"},
        "negative": {"type": "boolean"},
    },
)
