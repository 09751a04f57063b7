"""Where FlowMatchNet's flow goes wrong, on the synthetic test objects within 30 degrees azimuth.

    python benchmarks/studies/flow_failures.py [--weights flowmatchnet-s2] [--pairs 150] [--threads 2]

Reports, over the valid template pixels of the pairs of ``flow-eval --source synthetic`` (same
seed, same pairs) whose azimuth difference is below 30 degrees:

* PCK@5 and the share of pixels by local template texture (standard deviation of the gray
  level in a 9 x 9 window: flat < 4 <= weak < 12 <= textured);
* PCK@5 by distance to the mask's outline (< 8 px, 8-24 px, > 24 px);
* each level's PCK@5/10 (strides 16, 8, 4, against ground truth pooled to the level);
* a diagnostic: the same flow replaced by a robust confidence-weighted cubic polynomial fit of
  itself. Not used anywhere (it would smooth away what the verifier tests); if it scores higher
  than the network, the network's error is low-frequency, not local noise.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import torch

from flowverify.io import shared_data_dir
from flowverify.match.api import FlowMatchNet
from flowverify.match.backbone import normalise
from flowverify.match.flow_eval import AZIMUTH_TARGET
from flowverify.match.training.loss import pool_targets
from flowverify.scenes.synthetic import SyntheticPairs

TEXTURE = (("flat", 0, 4), ("weak", 4, 12), ("textured", 12, 1e9))
OUTLINE = (("< 8 px", 0, 8), ("8-24 px", 8, 24), ("> 24 px", 24, 1e9))


def local_std(gray: np.ndarray, k: int = 9) -> np.ndarray:
    g = gray.astype(np.float32)
    mean = cv2.blur(g, (k, k))
    return np.sqrt(np.maximum(cv2.blur(g * g, (k, k)) - mean * mean, 0))


def cubic_fit(pts: np.ndarray, flow: np.ndarray, weight: np.ndarray, iters: int = 4) -> np.ndarray:
    """Robust (Huber-like IRLS) weighted least squares of a cubic polynomial flow."""
    q = (pts - pts.mean(0)) / (pts.std(0).max() + 1e-6)
    a = np.stack([q[:, 0] ** i * q[:, 1] ** j for i in range(4) for j in range(4 - i)], 1)
    w = weight.copy()
    for _ in range(iters):
        sw = np.sqrt(w)[:, None]
        coef, *_ = np.linalg.lstsq(a * sw, flow * sw, rcond=None)
        r = np.linalg.norm(a @ coef - flow, axis=1)
        w = weight * np.minimum(1, 3.0 / np.maximum(r, 1e-6))
    return a @ coef


def pck(errors: list[np.ndarray], t: float = 5) -> float:
    e = np.concatenate(errors) if errors else np.zeros(0)
    return float((e < t).mean()) if e.size else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default="flowmatchnet-s2")
    parser.add_argument("--pairs", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--data",
        default=shared_data_dir(),
    )
    args = parser.parse_args()
    net = FlowMatchNet.from_pretrained(args.weights, threads=args.threads)
    pairs = SyntheticPairs(args.data, "test", seed=args.seed)
    by_texture = {name: [] for name, *_ in TEXTURE}
    by_outline = {name: [] for name, *_ in OUTLINE}
    levels: dict[int, list] = {16: [], 8: [], 4: []}
    full, fitted, used = [], [], 0
    for i in range(args.pairs):
        s = pairs.sample(i)
        if not AZIMUTH_TARGET[0] <= abs(s["azimuth_diff"]) < AZIMUTH_TARGET[1]:
            continue
        used += 1
        t = normalise(torch.from_numpy(s["template"]).permute(2, 0, 1)[None])
        c = normalise(torch.from_numpy(s["crop"]).permute(2, 0, 1)[None])
        mask = s["mask"] > 0
        ok = s["valid"] & mask
        with torch.inference_mode():
            out = net.module(t, torch.from_numpy(mask.astype(np.float32))[None, None], c)
        flow_t = torch.from_numpy(s["flow"]).permute(2, 0, 1)[None].float()
        valid_t = torch.from_numpy(ok.astype(np.float32))[None, None]
        for stride, pred, _ in out["levels"]:
            gt, keep = pool_targets(flow_t, valid_t, stride)
            levels[stride].append((pred - gt).norm(dim=1)[keep[:, 0]].numpy())
        pred = out["flow"][0].permute(1, 2, 0).numpy()
        conf = torch.sigmoid(out["conf"][0, 0]).numpy()
        err = np.linalg.norm(pred - s["flow"], axis=2)
        full.append(err[ok])
        texture = local_std(cv2.cvtColor(s["template"], cv2.COLOR_RGB2GRAY))
        for name, lo, hi in TEXTURE:
            by_texture[name].append(err[ok & (texture >= lo) & (texture < hi)])
        outline = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
        for name, lo, hi in OUTLINE:
            by_outline[name].append(err[ok & (outline >= lo) & (outline < hi)])
        ys, xs = np.nonzero(mask)
        pts = np.stack([xs, ys], 1) + 0.5
        smooth = cubic_fit(pts, pred[ys, xs].astype(np.float64), conf[ys, xs].astype(np.float64))
        fitted.append(np.linalg.norm(smooth - s["flow"][ys, xs], axis=1)[ok[ys, xs]])
    n_all = sum(len(e) for e in full)
    print(f"{args.weights}: {used} synthetic test pairs within {AZIMUTH_TARGET[1]} deg azimuth")
    print(f"\nall valid pixels: PCK@5 {pck(full):.3f}, PCK@10 {pck(full, 10):.3f}")
    for title, groups in (("local texture", by_texture), ("distance to outline", by_outline)):
        print(f"\n| {title} | share of pixels | PCK@5 |\n|---|---|---|")
        for name, errs in groups.items():
            share = sum(len(e) for e in errs) / max(n_all, 1)
            print(f"| {name} | {share:.3f} | {pck(errs):.3f} |")
    print("\n| level | PCK@5 | PCK@10 |\n|---|---|---|")
    for stride, errs in levels.items():
        print(f"| stride {stride} | {pck(errs):.3f} | {pck(errs, 10):.3f} |")
    print(f"\ndiagnostic, robust cubic fit of the network's own flow: PCK@5 {pck(fitted):.3f}")


if __name__ == "__main__":
    main()
