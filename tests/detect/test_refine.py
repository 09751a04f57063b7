"""The detector's box refiner: its windows, its corrections, its place in ``Detector.detect``,
its training data and its export."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flowverify.cli import main
from flowverify.detect.api import Detector
from flowverify.detect.refine import (
    DELTA_STD,
    MIN_WINDOW,
    PASSES,
    BoxRefiner,
    PartMap8,
    RefineConfig,
    apply,
    part_map8,
    refit,
    sample_windows,
    targets,
    windows,
)
from flowverify.detect.training.refine import (
    RefineTrainConfig,
    Shards,
    build_shards,
    iou,
    train,
)
from flowverify.io import load_checkpoint
from flowverify.verify.objects import load_objects

from conftest import shared_data_dir


def test_windows_sample_the_map_where_the_box_is():
    # a map whose value is the x coordinate (pixels) of each cell's centre
    h, w, stride = 20, 30, 16
    xs = (torch.arange(w) + 0.5) * stride
    ys = (torch.arange(h) + 0.5) * stride
    maps = torch.stack([xs[None].expand(h, w), ys[:, None].expand(h, w)])
    box = torch.tensor([[100.0, 60.0, 180.0, 140.0]])
    config = RefineConfig(grid=4, context=2.0)
    got = sample_windows(maps, box, config, stride)[0]
    # the window is 160 x 160 px around (140, 100): samples at its lattice's centres
    at = (torch.arange(4) + 0.5) * 40
    assert torch.allclose(got[0], (60 + at)[None].expand(4, 4), atol=1e-3)
    assert torch.allclose(got[1], (20 + at)[:, None].expand(4, 4), atol=1e-3)
    # outside the scene the samples are zeros
    far = sample_windows(maps, torch.tensor([[2000.0, 2000.0, 2100.0, 2100.0]]), config, stride)
    assert float(far.abs().max()) == 0.0
    # a tiny box still sees MIN_WINDOW px
    tiny = windows(torch.tensor([[50.0, 50.0, 52.0, 51.0]]), 2.0)[0]
    assert float(tiny[2] - tiny[0]) == MIN_WINDOW and float(tiny[3] - tiny[1]) == MIN_WINDOW


def test_corrections_take_a_box_to_its_target():
    rng = np.random.default_rng(0)
    boxes = torch.from_numpy(rng.uniform(0, 400, (50, 2))).float()
    boxes = torch.cat([boxes, boxes + torch.from_numpy(rng.uniform(10, 200, (50, 2))).float()], 1)
    size = boxes[:, 2:] - boxes[:, :2]
    moved = torch.from_numpy(rng.uniform(-0.3, 0.3, (50, 2))).float() * size
    scaled = torch.from_numpy(rng.uniform(0.5, 2.0, (50, 2))).float() * size
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2 + moved
    truth = torch.cat([centre - scaled / 2, centre + scaled / 2], 1)
    t = targets(boxes, truth)
    assert torch.allclose(apply(boxes, t), truth, atol=1e-2)
    assert torch.allclose(apply(boxes, torch.zeros_like(t)), boxes, atol=1e-4)
    # the corrections are in units of DELTA_STD: a box shifted by 10 % of its width is 1
    shift = torch.zeros_like(boxes)
    shift[:, [0, 2]] = 0.1 * size[:, :1]
    shifted = boxes + shift
    assert torch.allclose(
        targets(boxes, shifted)[:, 0], torch.full((50,), 0.1 / DELTA_STD[0]), atol=1e-4
    )


def test_iou_of_boxes():
    a = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    b = torch.tensor([[0.0, 0.0, 10.0, 10.0], [5.0, 0.0, 15.0, 10.0], [20.0, 20.0, 30.0, 30.0]])
    assert torch.allclose(iou(a, b), torch.tensor([[1.0, 1 / 3, 0.0]]))


def _objects(tiny_eth80):
    from flowverify.formats import load_templates

    listed = tiny_eth80 / "objects_test.json"
    return load_objects(load_templates(listed), listed.parent)


def _image(tiny_eth80):
    from flowverify.formats.atomic import read_json
    from flowverify.io import read_image

    gt = read_json(tiny_eth80 / "test" / "gt.json")
    return read_image(tiny_eth80 / gt["images"][0]["file_name"])


def test_an_untrained_refiner_leaves_the_detections_as_they_were(tiny_eth80):
    """Its last layer starts at zero: no correction and an IoU of 0.5 for every box, so the
    boxes are the heads' and every score is half of what it was."""
    plain = Detector.from_pretrained("detector-s2")
    refined = Detector.from_pretrained("detector-s2")
    refined.refiner = BoxRefiner(RefineConfig(c8=40, cond8=0)).eval()  # the scene-feature variant
    objects = _objects(tiny_eth80)
    plain.enroll(objects)
    refined.enroll(objects)
    image = _image(tiny_eth80)
    a, b = plain.detect(image), refined.detect(image)
    assert len(a) > 0
    assert np.allclose(a.boxes_xywh, b.boxes_xywh, atol=1e-3)
    assert np.allclose(a.scores / 2, b.scores, atol=1e-6)


def test_the_stride8_template_similarity_is_one_where_the_scene_shows_a_template_cell():
    torch.manual_seed(0)
    cells = torch.nn.functional.normalize(torch.randn(5, 40), dim=1)
    scene = torch.nn.functional.normalize(torch.randn(40, 6, 7), dim=0)
    scene[:, 2, 3] = cells[4]
    got = part_map8(scene, cells)
    assert got.shape == (1, 6, 7)
    assert float(got[0, 2, 3]) == pytest.approx(1.0, abs=1e-6)
    assert float(got.flatten()[torch.arange(42) != 2 * 7 + 3].max()) < 0.9


def test_the_map_filled_under_the_windows_gives_what_the_whole_map_gives():
    torch.manual_seed(1)
    config = RefineConfig(c8=0, cond8=1)
    refiner = BoxRefiner(config).eval()
    with torch.no_grad():  # corrections and IoU that depend on what it sees
        refiner.net[-1].weight.normal_(0, 0.05)
    cells = torch.nn.functional.normalize(torch.randn(30, 40), dim=1)
    unit8 = torch.nn.functional.normalize(torch.randn(40, 34, 60), dim=0)
    maps = torch.rand(3, 17, 30)
    xy = torch.rand(12, 2) * torch.tensor([400.0, 200.0])
    boxes = torch.cat([xy, xy + 20 + torch.rand(12, 2) * 120], 1).numpy()
    lazy = PartMap8(unit8, cells, config)
    whole = part_map8(unit8, cells)
    a = refit(refiner, lazy.for_boxes, maps, boxes, passes=2)
    b = refit(refiner, lambda _: whole, maps, boxes, passes=2)
    assert np.allclose(a[0], b[0], atol=1e-5) and np.allclose(a[1], b[1], atol=1e-6)
    assert 0 < int(lazy.done.sum()) < lazy.done.numel()  # only part of the map was computed
    # the same values, to the float rounding of products over other columns
    assert torch.allclose(lazy.map[0][lazy.done], whole[0][lazy.done], atol=1e-6)


def test_a_wide_window_computes_only_the_cells_its_samples_read():
    """A window many cells wide is sampled on a 10 x 10 lattice: only the cells around the
    lattice's points are computed, and the refit is the whole map's."""
    torch.manual_seed(2)
    config = RefineConfig(c8=0, cond8=1)
    refiner = BoxRefiner(config).eval()
    with torch.no_grad():
        refiner.net[-1].weight.normal_(0, 0.05)
    cells = torch.nn.functional.normalize(torch.randn(20, 40), dim=1)
    unit8 = torch.nn.functional.normalize(torch.randn(40, 80, 120), dim=0)
    maps = torch.rand(3, 40, 60)
    # one box 300 x 200 px: its window (twice the size) spans 75 x 50 cells; and a box whose
    # lattice points fall on stride-8 cell centres exactly (its window from -4 to 156 px: points
    # at 4 + 16 i, the centres of cells 2 i)
    boxes = np.array([[300.0, 200.0, 600.0, 400.0], [36.0, 36.0, 116.0, 116.0]], np.float32)
    lazy = PartMap8(unit8, cells, config)
    whole = part_map8(unit8, cells)
    a = refit(refiner, lazy.for_boxes, maps, boxes[:1], passes=1)
    b = refit(refiner, lambda _: whole, maps, boxes[:1], passes=1)
    assert np.allclose(a[0], b[0], atol=1e-5) and np.allclose(a[1], b[1], atol=1e-6)
    assert int(lazy.done.sum()) < 0.5 * 75 * 50
    lazy = PartMap8(unit8, cells, config)
    samples = sample_windows(
        lazy.for_boxes(torch.from_numpy(boxes[1:])), torch.from_numpy(boxes[1:]), config, 8
    )
    assert torch.allclose(
        samples, sample_windows(whole, torch.from_numpy(boxes[1:]), config, 8), atol=1e-6
    )


def test_a_refiner_matching_templates_at_stride8_enrolls_them(tiny_eth80):
    """A refiner that sees only the object's maps (no scene features) enrolls stride-8
    template cells; untrained, it leaves the detections as they were."""
    plain = Detector.from_pretrained("detector-s2")
    refined = Detector.from_pretrained("detector-s2")
    refined.refiner = BoxRefiner(RefineConfig(c8=0, cond8=1)).eval()
    objects = _objects(tiny_eth80)
    plain.enroll(objects)
    refined.enroll(objects)
    assert sorted(refined._cells8) == sorted(refined.enrolled)
    assert all(c.shape[1] == 40 for c in refined._cells8.values())
    image = _image(tiny_eth80)
    a, b = plain.detect(image), refined.detect(image)
    assert len(a) > 0 and np.allclose(a.boxes_xywh, b.boxes_xywh, atol=1e-3)


def test_a_refiner_moves_every_box_by_its_correction(tiny_eth80):
    """A refiner whose output is a constant shift of 10 % of the width to the right, applied
    ``PASSES`` times, and an IoU of 0.5 (without the re-scoring, so that a box keeps half the
    heads' score and can be found again by it)."""
    plain = Detector.from_pretrained("detector-s2", top_k=None)
    moved = Detector.from_pretrained("detector-s2", top_k=None)
    plain.rescorer = moved.rescorer = None
    moved.refiner = BoxRefiner().eval()
    with torch.no_grad():
        moved.refiner.net[-1].bias[0] = 0.1 / DELTA_STD[0]
    objects = _objects(tiny_eth80)
    plain.enroll(objects)
    moved.enroll(objects)
    image = _image(tiny_eth80)
    w = image.shape[1]
    a, b = plain.detect(image), moved.detect(image)
    # every refined box is a heads' box moved by a tenth of its width per correction (where the
    # image does not clip it); moved boxes overlap differently, so NMS may keep fewer
    # (boxes of one object may share a score: each refined box is one of its score's boxes moved)
    before: dict = {}
    for i in range(len(a)):
        key = (int(a.category_ids[i]), round(float(a.scores[i]) / 2, 6))
        before.setdefault(key, []).append(a.boxes_xywh[i])
    checked = 0
    for i in range(len(b)):
        moved_from = []
        for x, y, bw, bh in before[(int(b.category_ids[i]), round(float(b.scores[i]), 6))]:
            x1 = x + PASSES * 0.1 * bw
            if x > 0.5 and x1 + bw < w - 1:  # neither box clipped by the image
                moved_from.append(np.allclose(b.boxes_xywh[i], [x1, y, bw, bh], atol=0.05))
        if moved_from:
            assert any(moved_from)
            checked += 1
    assert checked > 0.5 * len(a)


@pytest.mark.slow
def test_training_data_learn_and_export(tmp_path, monkeypatch):
    data = shared_data_dir()
    if not (data / "eth80").exists():
        pytest.skip(f"eth80 not found under {data}")
    bench = tmp_path / "eth80-train"
    args = ["bench", "generate", "--family", "eth80", "--preset", "tiny", "--out", str(bench)]
    assert main([*args, "--data", str(data), "--splits", "train", "--scenes", "3", "-q"]) == 0
    detector = Detector.from_pretrained("detector-s2")
    paths = build_shards(bench, tmp_path / "shards", detector, progress=False)
    shards = Shards(paths)
    # every item is one query of one scene: the heads' kept boxes, the object's maps
    assert len(shards.feats8) == 3
    assert all(it["maps"].shape[0] == 3 and it["boxes"].shape[1] == 4 for it in shards.items)
    present = [it for it in shards.items if len(it["truth"])]
    absent = [it for it in shards.items if not len(it["truth"])]
    assert present and absent
    # the same call again reuses the shards (a resumed build)
    mtime = paths[0].stat().st_mtime_ns
    assert build_shards(bench, tmp_path / "shards", detector, progress=False) == paths
    assert paths[0].stat().st_mtime_ns == mtime
    # training lowers the loss on its own data; a run stopped and resumed ends where one
    # uninterrupted run ends
    config = RefineTrainConfig(steps=30, batch=4, lr=3e-3, warmup=1, threads=1, log_every=10)
    first = train(config, tmp_path / "run", shards)
    import json

    log = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert log[-1]["regression"] + log[-1]["iou_bce"] < log[0]["regression"] + log[0]["iou_bce"]
    import flowverify.detect.training.refine as loop

    real = loop.step_loss

    def stop_at_15(refiner, shards_, config_, step):
        if step == 15:
            raise KeyboardInterrupt
        return real(refiner, shards_, config_, step)

    resumed = RefineTrainConfig(**{**config.__dict__, "ckpt_every": 10})
    monkeypatch.setattr(loop, "step_loss", stop_at_15)
    with pytest.raises(KeyboardInterrupt):
        train(resumed, tmp_path / "run2", shards)
    assert load_checkpoint(tmp_path / "run2" / "last.pt")["step"] == 10
    monkeypatch.setattr(loop, "step_loss", real)
    train(resumed, tmp_path / "run2", shards)
    a = load_checkpoint(tmp_path / "run" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "run2" / "last.pt")["model"]
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    assert first
    # export: the shipped heads with the refiner added, loaded by from_pretrained
    out = tmp_path / "detector_refined.pt"
    cli = ["export-refiner", str(tmp_path / "run" / "last.pt"), "-o", str(out)]
    assert main(cli) == 0
    loaded = Detector.from_pretrained(str(out))
    assert loaded.refiner is not None
    assert all(torch.equal(loaded.refiner.state_dict()[k], a[k]) for k in a)
    base = Detector.from_pretrained("detector-s2")
    assert all(
        torch.equal(loaded.head.state_dict()[k], v) for k, v in base.head.state_dict().items()
    )


def test_the_default_detector_carries_the_refiner_on_detector_s2s_heads():
    default, base = Detector.from_pretrained(), Detector.from_pretrained("detector-s2")
    assert base.refiner is None and default.refiner is not None
    assert default.refiner.config == RefineConfig(c8=0, cond8=1)
    heads = base.head.state_dict()
    assert all(torch.equal(default.head.state_dict()[k], v) for k, v in heads.items())
    assert np.allclose(default.rescorer.weights, base.rescorer.weights)
