"""A small client for ``flowverify serve``: a robot's code reads the same as local use.

>>> from flowverify.client import Client
>>> client = Client("http://127.0.0.1:8000")
>>> dets = client.detect(image_rgb)   # flowverify.formats.coco.Detections
>>> dets.boxes_xywh, dets.scores, [r["passed"] for r in dets.records]
>>> served = client.detect_result(image_rgb)   # ServiceResult: .detections, .timings (ms), .matcher

Images are sent as PNG (lossless: the server sees the same pixels as ``image_rgb``), or as the
bytes of a file when given a path or ``bytes``. A refused request raises :class:`ServiceError`
(an :class:`~flowverify.errors.InputError` for 4xx, so code that handles bad input locally
handles it here too); ``503`` raises :class:`ServiceUnavailable` with the server's
``retry_after`` in seconds.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.coco import Detections

ImageLike = np.ndarray | bytes | str | os.PathLike


@dataclass
class ServiceResult:
    """A ``/v1/detect`` or ``/v1/verify`` answer: the detections (their records carry the
    verdicts), the server's time per stage in ms (``decode_ms``, ``detect_ms``, ``verify_ms``,
    ``queue_ms``, ``total_ms``) and the matcher that verified them."""

    detections: Detections
    timings: dict[str, float]
    matcher: str


class ServiceError(InputError):
    """The service refused a request: ``status``, ``code`` and its message."""

    def __init__(self, status: int, code: str, message: str):
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code = status, code


class ServiceUnavailable(ServiceError):
    """503: the worker's queue is full or its models are loading; retry after ``retry_after`` s."""

    def __init__(self, status: int, code: str, message: str, retry_after: float):
        super().__init__(status, code, message)
        self.retry_after = retry_after


def _png(image: ImageLike) -> tuple[bytes, str]:
    if isinstance(image, bytes):
        return image, "application/octet-stream"
    if isinstance(image, str | os.PathLike):
        return Path(image).read_bytes(), "application/octet-stream"
    import cv2

    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim not in (2, 3):
        raise InputError(
            f"image must be uint8 [H x W] or [H x W x 3|4], got {arr.dtype} {arr.shape}"
        )
    if arr.ndim == 3:
        order = cv2.COLOR_RGBA2BGRA if arr.shape[2] == 4 else cv2.COLOR_RGB2BGR
        arr = cv2.cvtColor(arr, order)
    ok, buf = cv2.imencode(".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, 1])  # lossless, fast
    if not ok:
        raise InputError("the image could not be encoded as PNG")
    return buf.tobytes(), "image/png"


class Client:
    """Calls one service; ``api_key`` when the service was started with one."""

    def __init__(self, url: str, api_key: str | None = None, timeout: float = 120.0):
        import httpx

        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check(self, response):
        if response.status_code < 400:
            return response
        try:
            body = response.json()
            code, message = body.get("error", "error"), body.get("message", response.text)
        except ValueError:
            code, message = "error", response.text[:200]
        if response.status_code == 503:
            retry = float(response.headers.get("Retry-After", "1"))
            raise ServiceUnavailable(503, code, message, retry)
        raise ServiceError(response.status_code, code, message)

    @staticmethod
    def _result(body: dict, image_id) -> ServiceResult:
        records = [dict(r, image_id=image_id) for r in body["detections"]]
        dets = Detections.from_records(records, "<service>")
        return ServiceResult(dets, body["timings"], body["matcher"])

    def detect(self, image: ImageLike, *args, **options) -> Detections:
        """Detections of the enrolled objects, verified unless ``verify=False``, best first;
        each record also carries ``passed``, ``detector_score``, ``best_viewpoint``, ``scores``
        and ``failed_tests`` (see flowverify.serve.handler). The arguments (``object_ids``,
        ``top_k``, ``verify``, ``viewpoints``, ``min_probability``, ``image_id``) are
        :meth:`detect_result`'s, which
        also gives the server's timings."""
        return self.detect_result(image, *args, **options).detections

    def verify(
        self, image: ImageLike, detections: list[dict] | Detections, *args, **options
    ) -> Detections:
        """Verdicts on your own boxes (``{bbox [x, y, w, h], category_id, score}`` records, or
        Detections), in the order the service ranks them (passing first). The arguments
        (``viewpoints``, ``min_probability``, ``image_id``) are :meth:`verify_result`'s, which also gives the
        server's timings."""
        return self.verify_result(image, detections, *args, **options).detections

    def detect_result(
        self,
        image: ImageLike,
        object_ids: list[int] | None = None,
        top_k: int | None = None,
        verify: bool = True,
        viewpoints: int | None = None,
        image_id: int | str = 0,
        min_probability: float | None = None,
    ) -> ServiceResult:
        """``/v1/detect``: the detections of :meth:`detect` and the server's timings;
        ``object_ids`` (default all enrolled), ``top_k`` (the server's default 10), ``verify``,
        ``viewpoints`` (equally spaced, default all), the ``image_id`` the records get and
        ``min_probability`` (the operating point; default the server's)."""
        params: dict = {"verify": str(bool(verify)).lower()}
        if object_ids is not None:
            params["object_ids"] = [int(i) for i in object_ids]
        if top_k is not None:
            params["top_k"] = int(top_k)
        if viewpoints is not None:
            params["viewpoints"] = int(viewpoints)
        if min_probability is not None:
            params["min_probability"] = float(min_probability)
        data, ctype = _png(image)
        r = self._check(
            self.http.post(
                "/v1/detect", params=params, content=data, headers={"Content-Type": ctype}
            )
        )
        return self._result(r.json(), image_id)

    def verify_result(
        self,
        image: ImageLike,
        detections: list[dict] | Detections,
        viewpoints: int | None = None,
        image_id: int | str = 0,
        min_probability: float | None = None,
    ) -> ServiceResult:
        """``/v1/verify``: the detections of :meth:`verify` and the server's timings;
        ``viewpoints`` (equally spaced, default all), the ``image_id`` the records get and
        ``min_probability`` (the operating point; default the server's)."""
        import json

        if isinstance(detections, Detections):
            detections = [
                {"bbox": b.tolist(), "category_id": int(c), "score": float(s)}
                for b, c, s in zip(
                    detections.boxes_xywh, detections.category_ids, detections.scores, strict=True
                )
            ]
        boxes = [
            {"bbox": list(d["bbox"]), "category_id": d["category_id"], "score": d["score"]}
            for d in detections
        ]
        data, ctype = _png(image)
        params: dict = {"viewpoints": int(viewpoints)} if viewpoints else {}
        if min_probability is not None:
            params["min_probability"] = float(min_probability)
        r = self._check(
            self.http.post(
                "/v1/verify",
                params=params,
                files={"image": ("image", data, ctype)},
                data={"detections": json.dumps(boxes)},
            )
        )
        return self._result(r.json(), image_id)

    def enroll(
        self,
        name: str,
        photos: list[ImageLike],
        masks: list[ImageLike] | None = None,
        category_id: int | None = None,
        negative: bool = False,
    ) -> dict:
        """Enrol an object from photos (masks: given, else alpha channel, else extracted);
        ``negative``: a distractor, "not this one" (a rival of the others, never detected)."""
        files = [("photos", (f"photo_{i}", *_png(p))) for i, p in enumerate(photos)]
        files += [("masks", (f"mask_{i}", *_png(m))) for i, m in enumerate(masks or [])]
        data = {"name": name}
        if category_id is not None:
            data["category_id"] = str(category_id)
        if negative:
            data["negative"] = "true"
        return self._check(self.http.post("/v1/objects", files=files, data=data)).json()

    def objects(self) -> list[dict]:
        return self._check(self.http.get("/v1/objects")).json()["objects"]

    def object(self, category_id: int) -> dict:
        return self._check(self.http.get(f"/v1/objects/{int(category_id)}")).json()

    def template(self, category_id: int, view: int) -> np.ndarray:
        """A template as RGBA ``uint8`` (the mask in the alpha channel)."""
        import cv2

        r = self._check(self.http.get(f"/v1/objects/{int(category_id)}/templates/{int(view)}"))
        bgra = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
        return cv2.cvtColor(bgra, cv2.COLOR_BGRA2RGBA)

    def delete(self, category_id: int) -> None:
        self._check(self.http.delete(f"/v1/objects/{int(category_id)}"))

    def ready(self) -> bool:
        return self.http.get("/readyz").status_code == 200
