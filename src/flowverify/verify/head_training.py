"""Training the FSame head (:mod:`flowverify.verify.head`) with negative pairs.

Probes of a benchmark split with known labels (:func:`flowverify.scenes.probes.make_probes`: the
true object, a look-alike, another object, background) plus shifted / partial boxes of the true
object (IoU 0.2-0.45 with its box: a detection the evaluation counts as false). Each probe is
matched against every template viewpoint of its label's object; the point features of all
viewpoints are cached (:func:`collect`), then the head is fitted (:func:`fit`) so that a probe's
best viewpoint scores 1 for the true object and 0 otherwise (multiple-instance: the pass rule
also takes the best viewpoint). Everything is seeded.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from flowverify.evaluate.auroc import auroc
from flowverify.formats.atomic import write_bytes_atomic
from flowverify.formats.templates import load_templates
from flowverify.geometry import iou_xywh
from flowverify.io import read_image
from flowverify.match.head import VerificationHead
from flowverify.progress import bar
from flowverify.scenes.family import look_alike_group
from flowverify.scenes.probes import make_probes
from flowverify.verify.config import VerifyConfig
from flowverify.verify.crop import CropError, square_crop
from flowverify.verify.objects import load_objects
from flowverify.verify.verifier import Verifier

STORED_POINTS = 128  # points per viewpoint kept in the cache (of Matches.point_features)


def shifted_box(box, width: int, height: int, rng: np.random.Generator):
    """A box of the same object that the evaluation counts as wrong: IoU 0.2-0.45 with ``box``,
    inside the image; None when 50 tries find none."""
    x, y, w, h = box
    for _ in range(50):
        s = rng.uniform(0.5, 1.6, 2)
        nw, nh = w * s[0], h * s[1]
        cx = x + w / 2 + rng.uniform(-0.6, 0.6) * w
        cy = y + h / 2 + rng.uniform(-0.6, 0.6) * h
        cand = [cx - nw / 2, cy - nh / 2, nw, nh]
        inside = cand[0] >= 0 and cand[1] >= 0 and cx + nw / 2 <= width and cy + nh / 2 <= height
        if inside and 0.2 <= iou_xywh(cand, box) <= 0.45:
            return [float(v) for v in cand]
    return None


def training_probes(gt: dict, groups: dict[int, str], seed: int) -> list[dict]:
    """:func:`make_probes` plus one shifted / partial box per true-object probe (kind "shifted")."""
    probes = make_probes(gt, groups, seed=seed)
    rng = np.random.default_rng(seed + 1)
    sizes = {im["id"]: (im["width"], im["height"]) for im in gt["images"]}
    extra = []
    for p in probes:
        if p["probe"] == "true":
            box = shifted_box(p["bbox"], *sizes[p["image_id"]], rng)
            if box is not None:
                extra.append({**p, "bbox": box, "probe": "shifted"})
    return probes + extra


def collect(
    bench: str | Path, split: str, weights: str, images: int | None = None, seed: int = 0
) -> dict:
    """Head inputs of every probe and viewpoint: ``{"features": [P] arrays [V x n x D]
    float16, "labels" [P], "kinds" [P]}``."""
    bench = Path(bench)
    gt = json.loads((bench / split / "gt.json").read_text())
    if images:
        gt = {**gt, "images": gt["images"][:images]}
        keep = {im["id"] for im in gt["images"]}
        gt["annotations"] = [a for a in gt["annotations"] if a["image_id"] in keep]
    entries = json.loads((bench / f"objects_{split}.json").read_text())
    groups = {e["category_id"]: look_alike_group(e) for e in entries}
    objects = load_objects(load_templates(bench / f"objects_{split}.json"), bench)
    verifier = Verifier(objects, "flowmatchnet", VerifyConfig(), weights=weights)
    probes = training_probes(gt, groups, seed)
    files = {im["id"]: bench / im["file_name"] for im in gt["images"]}
    feats, labels, kinds = [], [], []
    current, image = None, None
    for p in sorted(probes, key=lambda q: str(q["image_id"])):
        if p["image_id"] != current:
            current, image = p["image_id"], read_image(files[p["image_id"]])
        try:
            crop, _ = square_crop(image, p["bbox"])
        except CropError:
            continue
        matches = verifier.backend.match(verifier._templates(p["category_id"]), crop)
        pts = [_stored(m.head.inputs) for m in matches]
        feats.append(np.stack(pts).astype(np.float16))
        labels.append(p["probe"] == "true")
        kinds.append(p["probe"])
    return {"features": feats, "labels": np.array(labels), "kinds": kinds}


def _stored(inputs: np.ndarray) -> np.ndarray:
    idx = np.linspace(0, len(inputs) - 1, STORED_POINTS).round().astype(int)
    return inputs[idx]


def _padded(features: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    v = max(f.shape[0] for f in features)
    n, d = features[0].shape[1:]
    x = np.zeros((len(features), v, n, d), np.float32)
    valid = np.zeros((len(features), v), bool)
    for i, f in enumerate(features):
        x[i, : len(f)] = f
        valid[i, : len(f)] = True
    return torch.from_numpy(x), torch.from_numpy(valid)


def best_viewpoint_scores(head: VerificationHead, features: list[np.ndarray]) -> np.ndarray:
    x, valid = _padded(features)
    with torch.inference_mode():
        s = head(x).masked_fill(~valid, -1.0)
    return s.max(1).values.numpy()


def fit(
    features: list[np.ndarray],
    labels: np.ndarray,
    seed: int = 0,
    epochs: int = 12,
    hidden: int = 32,
    lr: float = 2e-3,
    batch: int = 64,
    points: int = 64,
) -> VerificationHead:
    """Fit the head: binary cross-entropy of the best viewpoint's score, classes balanced.
    Batches hold probes with the same number of viewpoints (no padding) and a random
    ``points`` of each viewpoint's stored points (an augmentation, and 2x cheaper)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    head = VerificationHead(features[0].shape[-1], hidden)
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=1e-3)
    groups: dict[tuple, list[int]] = {}
    for i, f in enumerate(features):
        groups.setdefault(f.shape[:2], []).append(i)
    stacked = {
        k: torch.from_numpy(np.stack([features[i] for i in idx])) for k, idx in groups.items()
    }
    ys = {k: torch.from_numpy(labels[idx].astype(np.float32)) for k, idx in groups.items()}
    pos = max(float(labels.mean()), 1e-3)
    weight_pos, weight_neg = 0.5 / pos, 0.5 / max(1 - pos, 1e-3)
    keys = sorted(groups)
    for _ in bar(range(epochs), desc="train-head", unit="epochs"):
        plan = [
            (k, order[j : j + batch])
            for k in keys
            for order in [rng.permutation(len(groups[k]))]
            for j in range(0, len(order), batch)
        ]
        for b in rng.permutation(len(plan)):
            k, idx = plan[b]
            n = stacked[k].shape[2]
            pts = torch.from_numpy(np.sort(rng.choice(n, min(points, n), replace=False)))
            x = stacked[k][torch.from_numpy(idx)][:, :, pts].float()
            s = head(x).max(1).values.clamp(1e-5, 1 - 1e-5)
            y = ys[k][torch.from_numpy(idx)]
            w = y * weight_pos + (1 - y) * weight_neg
            loss = -(w * (y * s.log() + (1 - y) * (1 - s).log())).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    return head.eval()


def save_cache(path: str | Path, data: dict) -> None:
    import io

    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        labels=data["labels"],
        kinds=np.array(data["kinds"]),
        **{f"f{i}": f for i, f in enumerate(data["features"])},
    )
    write_bytes_atomic(path, buf.getvalue())


def load_cache(path: str | Path) -> dict:
    z = np.load(path)
    n = len(z["labels"])
    return {
        "features": [z[f"f{i}"] for i in range(n)],
        "labels": z["labels"],
        "kinds": list(z["kinds"]),
    }


def train_head(
    benches: list[str],
    val_benches: list[str],
    weights: str,
    cache_dir: str | Path,
    out: str | Path,
    images: int | None = None,
    seed: int = 0,
    epochs: int = 12,
    hidden: int = 32,
) -> dict:
    """Collect (cached per split in ``cache_dir``) and fit; save the head with its AUROC (true
    object against each wrong kind, best viewpoint) on the train and val probes; return those."""
    data = []
    for split, items in (("train", benches), ("val", val_benches)):
        for bench in items:
            cache = Path(cache_dir) / f"{Path(bench).name}-{split}-{Path(str(weights)).stem}.npz"
            if not cache.exists():
                save_cache(cache, collect(bench, split, weights, images, seed))
            data.append((f"{Path(bench).name}/{split}", split, load_cache(cache)))
    train = [d for _, split, d in data if split == "train"]
    feats = [f for d in train for f in d["features"]]
    labels = np.concatenate([d["labels"] for d in train])
    head = fit(feats, labels, seed, epochs, hidden)
    report = {}
    for name, _, d in data:
        s = best_viewpoint_scores(head, d["features"])
        kinds = np.array(d["kinds"])
        pos = s[kinds == "true"]
        report[name] = {k: auroc(pos, s[kinds == k]) for k in sorted(set(kinds) - {"true"})}
    meta = {"auroc": report, "seed": seed, "epochs": epochs, "probes": len(labels)}
    head.save(out, str(weights), meta)
    return report
