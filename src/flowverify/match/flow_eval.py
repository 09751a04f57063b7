"""``flow-eval``: end-point error and PCK of FlowMatchNet against baselines, in one run.

Pairs come from a source with exact flow; today that is the stage-1 *validation* pairs (real
photos from coco128 val2017 and BSDS val, never used in training, under random homographies),
binned by the in-plane rotation of the warp. The built-in benchmark's test objects (true 3-D
viewpoint changes, binned by azimuth difference) will plug in here when that benchmark exists.
Metrics at 256-px crop resolution over valid template pixels: EPE, PCK@1/3/5 px. Baselines: SIFT
matches + RANSAC homography applied densely (a pair where it fails counts as identity), and
identity (crop position = template position).
"""

from __future__ import annotations

import numpy as np

BINS = ((0, 10), (10, 20), (20, 30), (30, 180))


def _metrics(errors: list[np.ndarray]) -> dict:
    e = np.concatenate(errors) if errors else np.zeros(0)
    if e.size == 0:
        return {"pairs": 0}
    return {
        "pairs": len(errors),
        "epe": float(e.mean()),
        **{f"pck{t}": float((e < t).mean()) for t in (1, 3, 5)},
    }


def evaluate_flow(net, pairs, n: int, refine_top_k: int | None = None) -> dict:
    """Evaluate on ``pairs.sample(0..n-1)``; returns ``{method: {bin: metrics}}`` (and "all")."""
    from flowverify.match.baselines import SiftMatcher

    sift = SiftMatcher()
    errs: dict = {
        m: {b: [] for b in [*BINS, "all"]} for m in ("flowmatchnet", "sift_homography", "identity")
    }
    sift_failures = 0
    for i in range(n):
        s = pairs.sample(i)
        ys, xs = np.nonzero(s["valid"] & (s["mask"] > 0))
        if len(xs) == 0:
            continue
        pts = np.stack([xs + 0.5, ys + 0.5], 1).astype(np.float32)
        gt = s["flow"][ys, xs]
        m = net.match(s["template"], s["mask"], s["crop"])
        lookup = {(int(x), int(y)): k for k, (x, y) in enumerate(m.template_xy)}
        pred = m.crop_xy[[lookup[(int(x), int(y))] for x, y in pts]]
        dense = sift.dense_homography_flow(
            sift.describe(s["template"], s["mask"]), sift.describe(s["crop"]), pts
        )
        if dense is None:
            sift_failures += 1
            dense = pts
        rot = abs(s["rotation_deg"])
        b = next(bb for bb in BINS if bb[0] <= rot < bb[1])
        for method, p in (("flowmatchnet", pred), ("sift_homography", dense), ("identity", pts)):
            e = np.linalg.norm(p - gt, axis=1)
            errs[method][b].append(e)
            errs[method]["all"].append(e)
    table = {
        m: {("all" if b == "all" else f"{b[0]}-{b[1]} deg"): _metrics(v) for b, v in bins.items()}
        for m, bins in errs.items()
    }
    table["sift_failures"] = sift_failures
    return table
