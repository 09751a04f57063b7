"""``flow-eval``: end-point error and PCK of FlowMatchNet against baselines, in one run.

Pairs come from a source with exact flow: the built-in benchmark's synthetic *test* objects
(true 3-D viewpoint change, binned by azimuth difference), or the stage-1 *validation* pairs
(real photos from coco128 val2017 and BSDS val under random homographies, binned by in-plane
rotation). Neither was used in training.
Metrics at 256-px crop resolution over valid template pixels: EPE, PCK@1/3/5 px. Baselines: SIFT
matches + RANSAC homography applied densely (a pair where it fails counts as identity), and
identity (crop position = template position).
"""

from __future__ import annotations

import numpy as np

from flowverify.formats.tables import markdown_table
from flowverify.match.baselines import SiftMatcher

BINS = ((0, 10), (10, 20), (20, 30), (30, 180))  # in-plane rotation (stage-1 pairs)
AZIMUTH_BINS = ((0, 15), (15, 30), (30, 45), (45, 180))  # viewpoint change (synthetic pairs)
AZIMUTH_TARGET = (0, 30)  # the target range ("pairs within 30 degrees azimuth")


def _metrics(errors: list[np.ndarray]) -> dict:
    e = np.concatenate(errors) if errors else np.zeros(0)
    if e.size == 0:
        return {"pairs": 0}
    return {
        "pairs": len(errors),
        "epe": float(e.mean()),
        **{f"pck{t}": float((e < t).mean()) for t in (1, 3, 5)},
    }


def evaluate_flow(
    net, pairs, n: int, key: str = "rotation_deg", bins=BINS, extra: tuple = ()
) -> dict:
    """Evaluate on ``pairs.sample(0..n-1)``, binned by ``abs(sample[key])``; returns
    ``{method: {bin: metrics}}`` (and "all"); ``extra`` ranges may span several bins."""
    sift = SiftMatcher()
    errs: dict = {
        m: {b: [] for b in [*bins, *extra, "all"]}
        for m in ("flowmatchnet", "sift_homography", "identity")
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
        value = abs(s[key])
        b = next(bb for bb in bins if bb[0] <= value < bb[1])
        within = [b, *(r for r in extra if r[0] <= value < r[1]), "all"]
        for method, p in (("flowmatchnet", pred), ("sift_homography", dense), ("identity", pts)):
            e = np.linalg.norm(p - gt, axis=1)
            for k in within:
                errs[method][k].append(e)
    table = {
        m: {
            ("all" if b == "all" else f"{b[0]}-{b[1]} deg"): _metrics(v) for b, v in per_bin.items()
        }
        for m, per_bin in errs.items()
    }
    table["sift_failures"] = sift_failures
    return table


def flow_eval_report(table: dict, title: str, what: str, pairs: int) -> str:
    """The tables ``flow-eval`` prints: PCK@5/3/1 and EPE by bin, per method."""
    methods = ("flowmatchnet", "sift_homography", "identity")
    names = list(table["flowmatchnet"])
    header = ["method"] + [f"{b} (n={table['identity'][b]['pairs']})" for b in names]
    out = [f"{title}, {pairs} pairs, 256-px crops\n"]
    for metric in ("pck5", "pck3", "pck1", "epe"):
        rows = [[m] + [table[m][b].get(metric, float("nan")) for b in names] for m in methods]
        out.append(f"\n{metric.upper()} by {what}\n{markdown_table(header, rows)}")
    out.append(
        f"\nSIFT + homography failed (fewer than 4 matches) on {table['sift_failures']} pairs "
        "(scored as identity)\n"
    )
    return "".join(out)
