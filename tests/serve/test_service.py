"""``flowverify serve`` as a real uvicorn process on 127.0.0.1: every endpoint, the same answers
as the Python API, bad input refused with 4xx (a table, then schemathesis over the OpenAPI
schema), and 16 concurrent clients getting the verdicts of sequential calls."""

from __future__ import annotations

import json
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest

httpx = pytest.importorskip("httpx")  # the serve extra
import serve_world  # noqa: E402
from serve_world import API_KEY, object_photo, png  # noqa: E402

from flowverify.client import Client, ServiceError  # noqa: E402
from flowverify.formats.coco import Detections  # noqa: E402

pytestmark = pytest.mark.slow  # real server processes, schemathesis, 16 clients

world, sift_server = serve_world.world, serve_world.sift_server  # fixtures, for pytest
AUTH = {"Authorization": f"Bearer {API_KEY}"}
TRUE_BOX = [150.0, 90.0, 130.0, 130.0]  # where scene_0 has the astronaut (object 1)
BOXES = [
    {"bbox": TRUE_BOX, "category_id": 1, "score": 0.9},  # the object
    {"bbox": TRUE_BOX, "category_id": 2, "score": 0.5},  # another object's box on it
    {"bbox": [10.0, 10.0, 100.0, 90.0], "category_id": 1, "score": 0.7},  # gravel
]


@pytest.fixture(scope="module")
def client(sift_server):
    with Client(sift_server.url, api_key=API_KEY) as c:
        yield c


@pytest.fixture(scope="module")
def local(world):
    """The Python API on the same objects: the detector and SIFTVerify."""
    from flowverify.detect.api import Detector
    from flowverify.formats import load_templates
    from flowverify.verify.objects import load_objects
    from flowverify.verify.verifier import Verifier

    objects = load_objects(load_templates(world / "objects.json"), world)
    detector = Detector.from_pretrained()
    detector.enroll(objects)
    return detector, Verifier(objects, "sift")


def _wire(scores: dict) -> dict:
    """A verdict's scores as the service sends them: a score verdict mode skipped (NaN) is null."""
    return {t: [None if v != v else v for v in vals] for t, vals in scores.items()}


def test_health_readiness_docs_and_schema(sift_server):
    url = sift_server.url
    assert httpx.get(f"{url}/healthz").json() == {"status": "ok"}
    ready = httpx.get(f"{url}/readyz").json()
    assert ready == {"ready": True, "objects": 2, "matcher": "sift"}
    paths = httpx.get(f"{url}/openapi.json").json()["paths"]
    assert {"/v1/detect", "/v1/verify", "/v1/objects", "/v1/objects/{object_id}"} <= set(paths)
    assert "swagger-ui" in httpx.get(f"{url}/docs").text


def test_docs_load_swagger_ui_from_the_app_itself(sift_server):
    """/docs works offline: every file the page names is a path on the app, and each loads."""
    import re

    url = sift_server.url
    page = httpx.get(f"{url}/docs")
    assert page.status_code == 200
    links = re.findall(r'(?:src|href)="([^"]+)"', page.text)
    assert not [u for u in links if "//" in u], links  # no CDN, no other host
    assert "url: '/openapi.json'" in page.text
    kinds = {}
    for link in links:
        got = httpx.get(f"{url}{link}")
        assert got.status_code == 200, link
        kinds[link.rsplit(".", 1)[-1]] = (got.headers["content-type"], len(got.content))
    assert kinds["js"][0].startswith(("text/javascript", "application/javascript"))
    script = next(link for link in links if link.endswith(".js"))
    assert kinds["js"][1] > 500_000 and "SwaggerUIBundle" in httpx.get(f"{url}{script}").text
    assert kinds["css"][0].startswith("text/css") and kinds["css"][1] > 50_000
    assert httpx.get(f"{url}/redoc").status_code == 404  # FastAPI's ReDoc page loads from a CDN


def test_detect_returns_what_the_python_api_returns(client, local, world):
    import torch

    from flowverify.io import read_image
    from flowverify.rule import rerank_scores

    detector, verifier = local
    image = read_image(world / "scene_0.png")
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # as the server's --threads 2: the same float sums, the same boxes
    try:
        mine = detector.detect(image).select(np.arange(5))
    finally:
        torch.set_num_threads(threads)
    served = client.detect_result(world / "scene_0.png", top_k=5)  # the file's bytes
    remote = served.detections
    # the service's verdicts are the library's on the boxes the service detected (the detector's
    # floats may differ slightly between processes under load)
    boxes = [
        dict(r, score=r["detector_score"]) for r in sorted(remote.records, key=lambda r: r["id"])
    ]
    verdicts = verifier.verify(image, Detections.from_records(boxes))
    assert isinstance(remote, Detections) and len(remote) == len(mine) == 5
    assert served.matcher == "sift" and served.timings["detect_ms"] > 0
    by_rank = {r["id"]: r for r in remote.records}
    ranked = rerank_scores(mine.scores, np.array([v.passed for v in verdicts]))
    for i, (d, v) in enumerate(zip(mine.records, verdicts, strict=True)):
        r = by_rank[i]
        # the detector's scores differ in the 4th decimal between processes with other thread
        # counts (CPU kernels; noted in the detector's model card): compare to 1e-3
        assert r["category_id"] == d["category_id"]
        assert r["bbox"] == pytest.approx(d["bbox"], abs=1e-2)
        assert r["detector_score"] == pytest.approx(d["score"], abs=1e-3)
        assert (r["passed"], r["scores"], r["failed_tests"]) == (
            v.passed,
            _wire(v.scores),
            v.reasons,
        )
        assert r["score"] == ranked[i]
    assert list(remote.scores) == sorted(remote.scores, reverse=True)  # best first
    # a numpy array (sent as PNG) and a multipart upload give the same records
    assert client.detect(image, top_k=5).records == remote.records
    multipart = httpx.post(
        f"{client.http.base_url}/v1/detect",
        params={"top_k": 5},
        files={"image": ("s.png", (world / "scene_0.png").read_bytes(), "image/png")},
        headers=AUTH,
        timeout=120,
    ).json()
    assert [dict(r, image_id=0) for r in multipart["detections"]] == remote.records
    t = multipart["timings"]
    assert t["total_ms"] >= t["detect_ms"] + t["verify_ms"] and t["queue_ms"] >= 0
    # detector only
    plain = client.detect(image, top_k=5, verify=False)
    for r, d in zip(plain.records, mine.records, strict=True):
        assert r["bbox"] == pytest.approx(d["bbox"], abs=1e-2)
    assert all(r["passed"] is None for r in plain.records)


def test_verify_gives_the_python_apis_verdicts_on_callers_boxes(client, local, world):
    from flowverify.formats import load_templates
    from flowverify.io import read_image
    from flowverify.verify.objects import load_objects
    from flowverify.verify.verifier import Verifier

    image = read_image(world / "scene_0.png")
    dets = Detections.from_records([dict(b, image_id=0) for b in BOXES])
    mine = local[1].verify(image, dets)
    remote = sorted(client.verify(image, BOXES).records, key=lambda r: r["id"])
    assert [r["passed"] for r in remote] == [v.passed for v in mine] == [True, False, False]
    assert [r["scores"] for r in remote] == [_wire(v.scores) for v in mine]
    assert remote[1]["failed_tests"]  # says which test failed
    assert all(r["probability"] is None for r in remote)  # SIFTVerify: the pass rule
    with pytest.raises(ServiceError) as err:  # no probability to set an operating point on
        client.verify(image, BOXES, min_probability=0.5)
    assert err.value.status == 422 and err.value.code == "no_probability"
    one_view = client.verify(image, BOXES[:1], viewpoints=1).records[0]
    assert one_view["viewpoints"] == [0] and len(one_view["scores"]["SMatches"]) == 1
    # the server's subset verifier, Verifier.subset, gives what one loaded on one view gives
    one = Verifier(load_objects(load_templates(world / "objects.json"), world, 1), "sift")
    expected = one.verify(image, dets.select([0]))[0].scores
    assert (
        one_view["scores"]
        == expected
        == local[1].subset(1).verify(image, dets.select([0]))[0].scores
    )


def test_enrol_list_template_detect_and_delete(client, world):
    views = [object_photo("chelsea", a) for a in (-10, 0, 10)]
    photos, masks = [p for p, _ in views], [m for _, m in views]
    given = client.enroll("cat", photos, masks=[m.astype(np.uint8) * 255 for m in masks])
    assert (given["source"], given["views"], given["mask_sources"]) == (
        "store",
        3,
        ["mask file"] * 3,
    )
    rgba = client.template(given["id"], 1)  # the template, its mask as alpha
    assert np.array_equal(rgba[..., :3], photos[1]) and np.array_equal(rgba[..., 3] > 127, masks[1])
    alpha = client.enroll("cat, alpha", [np.dstack([p, m * np.uint8(255)]) for p, m in views[:2]])
    assert alpha["mask_sources"] == ["alpha", "alpha"]
    plain = client.enroll("cat, plain background", photos[:1])  # mask extracted (white ground)
    assert plain["mask_sources"] == ["threshold"]
    extracted = client.template(plain["id"], 0)[..., 3] > 127
    assert (extracted & masks[0]).sum() / (extracted | masks[0]).sum() > 0.9
    listed = {o["id"]: o for o in client.objects()}
    assert {1, 2, given["id"], alpha["id"], plain["id"]} <= set(listed)
    assert listed[1]["source"] == "objects" and client.object(given["id"])["name"] == "cat"
    with pytest.raises(ServiceError, match="409") as err:
        client.enroll("cat", photos[:1])  # names are unique
    client.delete(plain["id"])
    with pytest.raises(ServiceError) as err:
        client.object(plain["id"])
    assert err.value.status == 404
    with pytest.raises(ServiceError) as err:
        client.delete(1)  # from --objects: read-only
    assert err.value.status == 409


def _bomb() -> bytes:
    return cv2.imencode(".png", np.zeros((2000, 2000), np.uint8))[1].tobytes()  # 4 Mpx > 1 Mpx


def _scene(world) -> bytes:
    return (world / "scene_0.png").read_bytes()


def _boxes(*boxes) -> dict:
    return {"detections": json.dumps(list(boxes))} if boxes else {}


BOX = {"bbox": TRUE_BOX, "category_id": 1, "score": 0.5}
RAW = {"Content-Type": "image/png"}
# (method, path, request builder(world) -> httpx kwargs, status, error code)
BAD = [
    ("POST", "/v1/detect", lambda w: {"content": b"not an image", "headers": RAW}, 415, "not_an_image"),
    ("POST", "/v1/detect", lambda w: {"content": b"", "headers": RAW}, 400, "empty_image"),
    ("POST", "/v1/detect", lambda w: {"content": b"{}", "headers": {"Content-Type": "application/json"}}, 415, "unsupported_media_type"),
    ("POST", "/v1/detect", lambda w: {"content": _bomb(), "headers": RAW}, 413, "too_many_pixels"),
    ("POST", "/v1/detect", lambda w: {"content": _scene(w)[:300], "headers": RAW}, 400, "corrupt_image"),
    ("POST", "/v1/detect", lambda w: {"content": png(np.zeros((20, 20, 3), np.uint8)), "headers": RAW}, 422, "invalid_input"),
    ("POST", "/v1/detect?object_ids=1&object_ids=77", lambda w: {"content": _scene(w), "headers": RAW}, 422, "unknown_object"),
    ("POST", "/v1/detect?top_k=0", lambda w: {"content": _scene(w), "headers": RAW}, 422, "invalid_parameter"),
    ("POST", "/v1/detect?top_k=many", lambda w: {"content": _scene(w), "headers": RAW}, 422, "invalid_parameter"),
    ("POST", "/v1/detect?viewpoints=-3", lambda w: {"content": _scene(w), "headers": RAW}, 422, "invalid_parameter"),
    ("POST", "/v1/detect", lambda w: {"files": [("image", _scene(w)), ("image", _scene(w))]}, 400, "http_400"),
    ("POST", "/v1/detect", lambda w: {"files": {"image": _scene(w)}, "data": {"top_k": "3"}}, 422, "unexpected_field"),
    ("POST", "/v1/verify", lambda w: {"files": {"image": _scene(w)}, "data": {"detections": '[{"bbox": [NaN, 0, 10, 10], "category_id": 1, "score": 1}]'}}, 422, "invalid_json"),
    ("POST", "/v1/verify", lambda w: {"files": {"image": _scene(w)}, "data": {"detections": "[{"}}, 422, "invalid_json"),
    ("POST", "/v1/verify", lambda w: {"files": {"image": _scene(w)}, "data": _boxes(dict(BOX, bbox=[5, 5, 0, 10]))}, 422, "invalid_detections"),
    ("POST", "/v1/verify", lambda w: {"files": {"image": _scene(w)}, "data": _boxes(dict(BOX, bbox=[900, 5, 10, 10]))}, 422, "box_outside"),
    ("POST", "/v1/verify", lambda w: {"files": {"image": _scene(w)}, "data": _boxes(dict(BOX, bbox=[0, 0, 5e3, 5e3]))}, 422, "box_too_large"),
    ("POST", "/v1/verify", lambda w: {"files": {"image": _scene(w)}, "data": _boxes(dict(BOX, bbox=[0, 0, 1e9, 1e9]))}, 422, "invalid_detections"),
    ("POST", "/v1/verify", lambda w: {"files": {"image": _scene(w)}, "data": _boxes(dict(BOX, category_id=77))}, 422, "unknown_object"),
    ("POST", "/v1/verify", lambda w: {"files": {"image": _scene(w)}, "data": _boxes(dict(BOX, category_id=True))}, 422, "invalid_detections"),
    ("POST", "/v1/verify", lambda w: {"files": {"image": _scene(w)}, "data": _boxes(dict(BOX, category_id=10**30))}, 422, "invalid_detections"),  # was an OverflowError
    ("POST", "/v1/verify", lambda w: {"files": {"image": _scene(w)}, "data": {"detections": "[" * 100_000}}, 422, "invalid_json"),  # too deep
    ("POST", "/v1/verify", lambda w: {"files": {"image": _scene(w)}, "data": {"detections": "{}"}}, 422, "invalid_detections"),
    ("POST", "/v1/verify", lambda w: {"files": {"image": _scene(w)}, "data": _boxes(*[BOX] * 101)}, 413, "too_many_boxes"),
    ("POST", "/v1/verify", lambda w: {"files": {"image": _scene(w)}}, 422, "missing_field"),
    ("POST", "/v1/verify", lambda w: {"content": _scene(w), "headers": RAW}, 415, "unsupported_media_type"),
    ("POST", "/v1/objects", lambda w: {"files": {"photos": _scene(w)}}, 422, "missing_field"),
    ("POST", "/v1/objects", lambda w: {"files": [("photos", _scene(w))] * 5, "data": {"name": "x"}}, 422, "photo_count"),
    ("POST", "/v1/objects", lambda w: {"files": {"photos": _scene(w)}, "data": {"name": "a\x07b"}}, 422, "invalid_name"),
    ("POST", "/v1/objects", lambda w: {"files": {"photos": _scene(w)}, "data": {"name": " "}}, 422, "invalid_name"),
    ("POST", "/v1/objects", lambda w: {"files": {"photos": b"GIF89a"}, "data": {"name": "x"}}, 415, "not_an_image"),
    ("POST", "/v1/objects", lambda w: {"files": {"photos": png(np.zeros((3, 90, 3), np.uint8))}, "data": {"name": "x"}}, 422, "photo_too_small"),  # found by schemathesis: GrabCut raised
    ("POST", "/v1/objects", lambda w: {"files": {"photos": _scene(w)}, "data": {"name": "x", "category_id": "1.5"}}, 422, "invalid_parameter"),
    ("POST", "/v1/objects", lambda w: {"files": {"photos": _scene(w)}, "data": {"name": "x", "category_id": "2"}}, 409, "conflict"),
    ("POST", "/v1/objects", lambda w: {"files": {"photos": _scene(w), "masks": _bomb()}, "data": {"name": "x"}}, 413, "too_many_pixels"),
    ("GET", "/v1/objects/999", lambda w: {}, 404, "unknown_object"),
    ("GET", "/v1/objects/-1", lambda w: {}, 422, "invalid_parameter"),
    ("GET", "/v1/objects/1/templates/7", lambda w: {}, 404, "unknown_view"),
    ("GET", "/v1/nothing", lambda w: {}, 404, "http_404"),
    ("DELETE", "/v1/objects/1", lambda w: {}, 409, "read_only"),
    ("DELETE", "/v1/objects/4242", lambda w: {}, 404, "unknown_object"),
    ("PUT", "/v1/objects", lambda w: {}, 405, "http_405"),
    ("GET", "/v1/objects", lambda w: {"headers": {"Authorization": "Bearer wrong"}}, 401, "unauthorized"),
    ("GET", "/v1/objects", lambda w: {"headers": {"Authorization": ""}}, 401, "unauthorized"),
]  # fmt: skip


@pytest.mark.parametrize(
    "method, path, build, status, code", BAD, ids=[f"{b[4]}-{i}" for i, b in enumerate(BAD)]
)
def test_bad_requests_get_a_4xx_that_says_what_was_wrong(sift_server, world, method, path, build, status, code):  # fmt: skip
    kwargs = build(world)
    headers = {**AUTH, **kwargs.pop("headers", {})}
    r = httpx.request(method, sift_server.url + path, headers=headers, timeout=60, **kwargs)
    assert (r.status_code, r.json()["error"]) == (status, code), r.text
    assert r.json()["message"]
    assert httpx.get(sift_server.url + "/healthz").status_code == 200


def test_an_oversized_body_is_refused_while_it_arrives(sift_server):
    big = b"\x00" * (3 * 1024 * 1024)  # over --max-body-mb 2

    def chunks():  # no Content-Length: counted as it streams
        for i in range(0, len(big), 65536):
            yield big[i : i + 65536]

    for content in (big, chunks()):
        r = httpx.post(
            sift_server.url + "/v1/detect", content=content, headers={**AUTH, **RAW}, timeout=60
        )
        assert (r.status_code, r.json()["error"]) == (413, "body_too_large")


def _result(client: Client, world, job: tuple) -> list[dict]:
    kind, k = job
    if kind == "detect":
        return client.detect(world / f"scene_{k}.png", top_k=3).records
    box = dict(BOXES[k % 3], bbox=[TRUE_BOX[0] + 6 * k, TRUE_BOX[1], 120.0, 124.0])
    return client.verify(world / "scene_0.png", [box, BOXES[2]]).records


def test_sixteen_concurrent_clients_get_the_sequential_verdicts(sift_server, world):
    jobs = [("detect", k) for k in range(2)] + [("verify", k) for k in range(6)]
    with Client(sift_server.url, api_key=API_KEY) as c:
        sequential = {job: _result(c, world, job) for job in jobs}
    work = [jobs[i % len(jobs)] for i in range(16)]

    def one_client(job):
        with Client(sift_server.url, api_key=API_KEY) as c:
            return _result(c, world, job)

    with ThreadPoolExecutor(16) as pool:
        together = list(pool.map(one_client, work))
    for job, records in zip(work, together, strict=True):
        assert records == sequential[job], job
    assert any(r["passed"] for job in jobs for r in sequential[job])  # not all trivially failing
    metrics = httpx.get(sift_server.url + "/metrics").text
    assert "flowverify_queue_depth 0.0" in metrics
    assert 'flowverify_requests_total{endpoint="/v1/detect",method="POST",status="200"}' in metrics
    assert 'flowverify_detections_verified_total{passed="true"}' in metrics
    assert 'flowverify_request_seconds_bucket{endpoint="/v1/verify",le="+Inf"}' in metrics


FUZZ_EXAMPLES = 150  # in all, over every operation and both generation modes
FUZZ_SECONDS = 60


def test_schemathesis_over_the_openapi_schema_finds_no_server_error(sift_server):
    """Requests generated from /openapi.json, valid and invalid ones: no 5xx, every status and
    body as the schema documents. Bounded by FUZZ_EXAMPLES and FUZZ_SECONDS; runs last because
    it may delete what other tests enrolled."""
    schemathesis = pytest.importorskip("schemathesis")
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import strategies as st
    from schemathesis import checks

    schema = schemathesis.openapi.from_url(sift_server.url + "/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 9
    strategy = st.one_of(
        [op.as_strategy(mode) for op in operations for mode in schemathesis.GenerationMode]
    )
    seen: Counter = Counter()
    deadline = time.monotonic() + FUZZ_SECONDS

    @settings(
        max_examples=FUZZ_EXAMPLES,
        deadline=None,
        derandomize=True,
        database=None,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(case=strategy)
    def check(case):
        if time.monotonic() > deadline:
            return
        response = case.call(base_url=sift_server.url, headers=AUTH, timeout=60)
        seen[(case.method, case.path, response.status_code)] += 1
        assert response.status_code < 500 or response.headers.get("Retry-After"), response.text
        case.validate_response(
            response,
            checks=[
                checks.not_a_server_error,
                checks.status_code_conformance,
                checks.content_type_conformance,
                checks.response_schema_conformance,
            ],
        )

    check()
    print("schemathesis:", sum(seen.values()), "requests;", dict(sorted(seen.items())))
    assert sum(seen.values()) >= 50
    assert httpx.get(sift_server.url + "/healthz").status_code == 200
