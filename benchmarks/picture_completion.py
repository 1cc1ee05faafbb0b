"""Picture and count what the final-label additions change, on tuning seeds.

The final labels are the loop's last hypothesis completed over its untextured parts
(complete-untextured) and snapped to the image's edges (snap-edges). Runs NudgeSeg
trials with the default settings (``--without`` switches additions off) and compares,
for every ground-truth object, the IoU of its best segment in the loop's last
hypothesis (``hypotheses[-1]``) with that in the final labels (``labels``). Prints how
many objects gained or lost more than 0.05 and the mean IoU / DR_75 of both, and writes
the crops of the objects that gained most (segment red, the true outline green) to
``--out``.

    python benchmarks/picture_completion.py --objects ycb --seeds 0-29 \
        --ycb-dir ../shared/data/ycb --out docs/completion.png [--workers 2] [--show 6] \
        [--without snap-edges]
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import os
from typing import Any

import cv2
import numpy as np
from _tuning import map_trials, parse_seeds, trial_arguments, without


def _one(job: tuple[str, int, str | None, tuple[str, ...]]) -> dict[str, Any]:
    objects, seed, ycb_dir, off = job
    os.environ.setdefault("MUJOCO_GL", "egl")
    from nudgeseg.eval.metrics import score_segmentation
    from nudgeseg.eval.trial import TrialSpec, run_trial
    from nudgeseg.perception.loop import NudgeSegConfig

    config = NudgeSegConfig().without(*off)
    o = run_trial(TrialSpec(objects=objects, seed=seed, ycb_dir=ycb_dir, method=config))
    before, after = o.result.hypotheses[-1], o.result.labels
    return {
        "seed": seed,
        "image": o.result.frame.image,
        "before": before,
        "after": after,
        "gt": o.gt_labels,
        "scores": (score_segmentation(before, o.gt_labels), o.scores),
    }


def _best_ious(
    before: np.ndarray, after: np.ndarray, gt: np.ndarray
) -> list[tuple[int, int, float, float]]:
    """(object, its best segment in ``before``, IoU before, IoU after) per object."""
    out = []
    for k in np.unique(gt):
        if k == 0:
            continue
        g = gt == k
        segs, counts = np.unique(before[g], return_counts=True)
        cand = [(int(c), int(s)) for s, c in zip(segs, counts, strict=True) if s]
        if not cand:
            continue
        s = max(cand)[1]
        iou = [float((g & (lab == s)).sum() / (g | (lab == s)).sum()) for lab in (before, after)]
        out.append((int(k), s, iou[0], iou[1]))
    return out


def _tile(
    image: np.ndarray, seg: np.ndarray, obj: np.ndarray, box: tuple, title: str
) -> np.ndarray:
    y0, y1, x0, x1 = box
    rgb = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR).astype(np.float32)
    rgb[seg] = rgb[seg] * 0.5 + np.array([0.0, 0.0, 255.0]) * 0.5
    rgb = rgb.astype(np.uint8)
    contours, _ = cv2.findContours(obj.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(rgb, contours, -1, (0, 255, 0), 1)
    crop = rgb[y0:y1, x0:x1]
    scale = 220 / max(crop.shape[:2])
    crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    tile = np.zeros((240, 230, 3), np.uint8)
    tile[: crop.shape[0], : crop.shape[1]] = crop
    cv2.putText(tile, title, (3, 236), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1)
    return tile


def main() -> None:
    ap = trial_arguments(__doc__.splitlines()[0])
    ap.add_argument("--out", default="completion.png", help="PNG of the largest gains")
    ap.add_argument("--show", type=int, default=6, help="objects in the picture")
    args = ap.parse_args()
    off = without(args)
    jobs = [(args.objects, s, args.ycb_dir, off) for s in parse_seeds(args.seeds)]
    trials = map_trials(_one, jobs, args.workers)
    gains = []
    for t in trials:
        for k, s, i0, i1 in _best_ious(t["before"], t["after"], t["gt"]):
            gains.append((i1 - i0, t["seed"], k, s, i0, i1))
    d = np.array([g[0] for g in gains])
    gained, lost = int((d > 0.05).sum()), int((d < -0.05).sum())
    print(f"{len(d)} objects: {gained} gained > 0.05 IoU, {lost} lost > 0.05")
    for name, i in (("loop's last hypothesis", 0), ("final labels", 1)):
        iou = np.mean([t["scores"][i].iou for t in trials])
        dr75 = np.mean([t["scores"][i].dr75 for t in trials])
        print(f"{name:24s} IoU {iou:.3f}  DR75 {100 * dr75:.1f} %")
    by_seed = {t["seed"]: t for t in trials}
    rows = []
    for _, seed, k, s, i0, i1 in sorted(gains, reverse=True)[: args.show]:
        t = by_seed[seed]
        obj = t["gt"] == k
        ys, xs = np.nonzero(obj | (t["after"] == s))
        box = (max(ys.min() - 15, 0), ys.max() + 15, max(xs.min() - 15, 0), xs.max() + 15)
        title = f"seed {seed}: loop IoU {i0:.2f}"
        left = _tile(t["image"], t["before"] == s, obj, box, title)
        right = _tile(t["image"], t["after"] == s, obj, box, f"final IoU {i1:.2f}")
        rows.append(np.hstack([left, right]))
    if rows:
        if len(rows) % 2:
            rows.append(np.zeros_like(rows[0]))
        cv2.imwrite(args.out, np.hstack([np.vstack(rows[0::2]), np.vstack(rows[1::2])]))
        print(f"picture: {args.out}")


if __name__ == "__main__":
    main()
