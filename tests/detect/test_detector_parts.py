"""The detector's parts that need no trained weights: NMS, targets, losses, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flowverify.detect.model import STRIDE, DetectorHead, best_similarity, decode, similarity_dtype
from flowverify.detect.training.targets import detection_loss, giou_loss, targets
from flowverify.errors import InputError
from flowverify.geometry import nms
from flowverify.scenes.compose import scene_items


def _iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


@pytest.mark.parametrize("seed", range(5))
def test_nms_keeps_no_overlapping_pair_and_suppresses_only_overlaps(seed):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 100, (60, 2))
    wh = rng.uniform(5, 40, (60, 2))
    boxes = np.concatenate([xy, xy + wh], 1)
    scores = rng.choice([0.2, 0.5, 0.9], 60)  # ties on purpose
    keep = nms(boxes, scores, 0.5)
    kept = set(keep.tolist())
    for i in keep:
        for j in keep:
            if i < j:
                assert _iou(boxes[i], boxes[j]) <= 0.5
    for j in set(range(60)) - kept:  # each suppressed box overlaps a kept one at least as good
        assert any(_iou(boxes[i], boxes[j]) > 0.5 and scores[i] >= scores[j] for i in kept)
    assert list(scores[keep]) == sorted(scores[keep], reverse=True)


def test_targets_positive_cells_point_at_their_box():
    box = torch.tensor([[100.0, 60.0, 260.0, 200.0]])
    t = targets(box, torch.zeros(0, 4), 20, 30)
    pos = t["label"] == 1
    assert pos.sum() > 0
    ys, xs = torch.nonzero(pos, as_tuple=True)
    cx, cy = (xs + 0.5) * STRIDE, (ys + 0.5) * STRIDE
    ltrb = t["ltrb"][pos]
    assert torch.allclose(cx - ltrb[:, 0], torch.full_like(cx, 100.0))
    assert torch.allclose(cy + ltrb[:, 3], torch.full_like(cy, 200.0))
    assert ((t["label"] == -1).sum()) > 0  # the rest of the box is ignored, not background
    assert t["label"][0, 0] == 0 and t["label"][19, 29] == 0
    assert (t["centredness"][pos] > 0).all() and (t["centredness"][~pos] == 0).all()


def test_crowd_boxes_are_ignored():
    t = targets(torch.zeros(0, 4), torch.tensor([[0.0, 0.0, 80.0, 80.0]]), 10, 10)
    assert (t["label"][:5, :5] == -1).all() and (t["label"] == 1).sum() == 0


def test_giou_loss_is_zero_only_for_identical_boxes():
    a = torch.tensor([[10.0, 10.0, 10.0, 10.0]])
    assert giou_loss(a, a).item() == pytest.approx(0.0, abs=1e-6)
    assert giou_loss(a, a * 2).item() > 0.4
    assert giou_loss(a, torch.tensor([[1.0, 1.0, 1.0, 1.0]])).item() > 0.9


def test_loss_decreases_when_the_head_is_fitted_to_one_scene():
    torch.manual_seed(0)
    head = DetectorHead()
    scene = torch.randn(1, 112, 12, 16)
    template = [torch.randn(2, 112, s, s) for s in (12, 6, 3)]
    cells = [torch.ones(2, s, s) for s in (12, 6, 3)]
    t = targets(torch.tensor([[64.0, 32.0, 160.0, 128.0]]), torch.zeros(0, 4), 12, 16)
    opt = torch.optim.Adam(head.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        unit, base = head.scene(scene)
        raw = head(unit, base, [head.query(template, cells)])[0]
        parts = detection_loss(raw, t)
        loss = (parts["focal"] + parts["box"] + parts["centredness"]) / parts["positives"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0]
    score, boxes = decode(raw.detach()[None])
    i = int(score.flatten().argmax())
    best = boxes.view(-1, 4)[i]
    assert _iou(best.tolist(), [64.0, 32.0, 160.0, 128.0]) > 0.5


def test_train_split_distractors_are_annotated():
    rng = np.random.default_rng(0)
    catalogue = [{"id": i} for i in range(8)]
    others = [{"id": i} for i in range(10, 15)]
    for _ in range(20):
        assert all(annotated for _, annotated in scene_items(rng, catalogue, catalogue))
        for o, annotated in scene_items(rng, catalogue, others):
            assert annotated == (o in catalogue)


@pytest.mark.parametrize("k", [1, 127, 128, 300])  # within one chunk, at its edge, several
def test_best_similarity_is_the_maximum_of_the_products_in_either_dtype(k):
    g = torch.Generator().manual_seed(k)
    rows = torch.nn.functional.normalize(torch.randn(k, 96, generator=g), dim=1)
    flat = torch.nn.functional.normalize(torch.randn(96, 500, generator=g), dim=0)
    exact = (rows @ flat).amax(0)
    assert torch.allclose(best_similarity(rows, flat), exact, atol=1e-6)
    fast = best_similarity(rows.bfloat16(), flat)
    assert fast.dtype == torch.float32
    # bfloat16 keeps 8 bits of each factor: a product of unit vectors within 2 * 2**-8
    assert (fast - exact).abs().max() < 2 * 2**-8
    assert (fast - exact).abs().max() > 0  # it did multiply in bfloat16


def test_similarity_dtype_names_and_refusals():
    assert similarity_dtype("float32") == torch.float32
    assert similarity_dtype("bfloat16") == torch.bfloat16
    assert similarity_dtype("auto") in (torch.float32, torch.bfloat16)
    with pytest.raises(InputError, match="precision"):
        similarity_dtype("float16")
