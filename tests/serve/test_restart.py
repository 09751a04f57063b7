"""FlowVerify (the default matcher) behind a real server: an object enrolled through the API is
kept across a restart and a kill -9 in the middle of another enrolment, with the same answers;
a full queue answers 503 with Retry-After instead of waiting."""

from __future__ import annotations

import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import serve_world
from serve_world import object_photo, running, scene

from flowverify.client import Client, ServiceError, ServiceUnavailable
from flowverify.verify.decisions.absolute import CASCADE_BELOW

pytestmark = pytest.mark.slow  # server processes killed and restarted

world = serve_world.world  # the fixture, for pytest


def test_objects_survive_restart_and_kill_9_and_a_full_queue_says_503(world, tmp_path):
    one_view = [  # object 1 with one view: less to encode at each start
        {
            "category_id": 1,
            "category_name": "astronaut",
            "image_files": [str(world / "astronaut_1.png")],
            "mask_files": [str(world / "astronaut_1_mask.png")],
            "vp_names": ["front"],
        }
    ]
    (tmp_path / "objects.json").write_text(json.dumps(one_view))
    args = ["--objects", str(tmp_path / "objects.json"), "--store", str(tmp_path / "store")]
    args += ["--queue-size", "1", "--threads", "2"]
    views = [object_photo("chelsea", a) for a in (-10, 0, 10)]
    photos, masks = [p for p, _ in views], [m.astype(np.uint8) * 255 for _, m in views]
    image = scene("chelsea", 3, (140, 80))
    ask = {"top_k": 1, "viewpoints": 1}
    with running(args, tmp_path / "first.log") as server, Client(server.url) as client:
        cat = client.enroll("cat", photos[:2], masks=masks[:2])
        other = client.enroll("not a cat", photos[2:], masks=masks[2:], negative=True)
        assert other["negative"] and not cat["negative"]
        ids = [1, cat["id"]]
        before = client.detect(image, object_ids=ids, **ask).records
        assert {r["category_id"] for r in before} <= set(ids) and len(before) == 1
        assert all(len(r["scores"]["FColor"]) == 1 for r in before)  # FlowVerify's tests ran
        # the verification probability decides (the shipped default): the score is it, and a
        # request's operating point moves what passes, not the probability, at every point from
        # the rival cascade's level up; below it no check is skipped, so a box the cascade
        # reported at its bound ("at most") gets its exact probability, never above the bound
        (rec,) = before
        assert rec["score"] == rec["probability"] and 0 <= rec["probability"] <= 1
        assert rec["passed"] == (rec["probability"] > 0.5)
        for point in (0.0, CASCADE_BELOW, 0.2, 1.0):
            (other_point,) = client.detect(
                image, object_ids=ids, min_probability=point, **ask
            ).records
            if point >= CASCADE_BELOW:
                assert other_point["probability"] == rec["probability"]
            else:
                assert other_point["probability"] <= rec["probability"]
            assert other_point["passed"] == (other_point["probability"] > point)

        def one(_):
            with Client(server.url) as c:
                try:
                    return c.detect(image, object_ids=ids, top_k=1, verify=False).records
                except ServiceUnavailable as exc:
                    return exc

        with ThreadPoolExecutor(4) as pool:
            outcomes = list(pool.map(one, range(4)))
        refused = [o for o in outcomes if isinstance(o, ServiceUnavailable)]
        served = [o for o in outcomes if not isinstance(o, ServiceUnavailable)]
        assert refused and served, outcomes
        assert all(o.retry_after >= 1 and o.code == "overloaded" for o in refused)
        assert all(o[0]["bbox"] == before[0]["bbox"] for o in served)

        def enrol_more():
            try:
                with Client(server.url) as c:
                    c.enroll("cat 2", photos, masks=masks)
            except (ServiceError, OSError, Exception):  # the server dies under it
                pass

        thread = threading.Thread(target=enrol_more)
        thread.start()
        time.sleep(0.3)
        server.kill9()
        thread.join(60)

    with running(args, tmp_path / "second.log") as server, Client(server.url) as client:
        names = {o["name"]: o for o in client.objects()}
        assert names["cat"]["id"] == cat["id"] and names["cat"]["views"] == 2
        assert names["not a cat"]["negative"] and not names["cat"]["negative"]  # kept as it was
        with pytest.raises(ServiceError) as err:  # a negative is never searched for
            client.detect(image, object_ids=[other["id"]], **ask)
        assert err.value.status == 422 and "negative" in str(err.value)
        found = client.detect(image, top_k=20, verify=False).records
        assert found and other["id"] not in {r["category_id"] for r in found}
        if "cat 2" in names:  # the kill came after the commit: then the object is whole
            assert names["cat 2"]["views"] == 3
            assert client.template(names["cat 2"]["id"], 2).shape[2] == 4
        indexed = {o["id"] for o in client.objects() if o["source"] == "store"}
        assert len(list((tmp_path / "store" / "objects").iterdir())) == len(indexed)
        assert client.detect(image, object_ids=ids, **ask).records == before
