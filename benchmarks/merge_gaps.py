"""How well the gap across a shared edge tells one object from two (merging by motion).

Runs NudgeSeg trials (default settings, tuning seeds) and records, at every nudge, the
gap of :func:`nudgeseg.perception.masks.merge_by_motion` for every pair of touching
segments that both moved (the median difference of their affine motions where they
touch, before merging). The simulator's ground truth of the frame after the nudge says
whether the two segments lie on one object (each has at least 70 % of its pixels on the
same object) or on two. It prints, for both kinds of pair, the share of nudges whose gap
is within the one-body bound ``same_gap_px`` (and a few other bounds), and the share
within the two-bodies tolerance. Ground truth is read here, in the evaluation layer, only
to measure the rule.

    python benchmarks/merge_gaps.py --objects ycb --seeds 0-29 \
        --ycb-dir ../shared/data/ycb [--workers 2]
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import os
from typing import Any

import numpy as np
from _tuning import map_trials, parse_seeds, trial_arguments, without


def _one(job: tuple[str, int, str | None, tuple[str, ...]]) -> list[tuple[float, float, int]]:
    objects, seed, ycb_dir, off = job
    os.environ.setdefault("MUJOCO_GL", "egl")
    import nudgeseg.perception.loop as loop
    from nudgeseg.eval.trial import TrialSpec, run_trial
    from nudgeseg.perception import masks
    from nudgeseg.perception.loop import NudgeSegConfig

    seen: list[dict[str, Any]] = []
    state: dict[str, Any] = {}
    box_of = loop._Run._box
    merge = loop.merge_by_motion

    def _box(run: Any) -> Any:  # the crop of the step being perceived
        state["box"], state["step"] = box_of(run), len(run.steps)
        return state["box"]

    def _merge(refinement: Any, flow: Any, **kw: Any) -> Any:
        # The same motions and contacts merge_by_motion computes (its private helpers).
        cfg = kw.get("config", masks.MaskConfig())
        labels = refinement.labels
        motions = masks._segment_motions(labels, flow, kw.get("flow_valid"), cfg)
        box = state["box"]
        r0, c0 = (box[0].start, box[1].start) if box is not None else (0, 0)
        for (a, b), touch in masks._contacts(labels, cfg.adjacency_px).items():
            ma, mb = motions.get(a), motions.get(b)
            if ma is None or mb is None or min(ma.speed, mb.speed) < cfg.moved_px:
                continue
            gap = float(np.median(ma.motion.gap_at(mb.motion, touch)))
            pa, pb = np.nonzero(labels == a), np.nonzero(labels == b)
            seen.append(
                {
                    "step": state["step"],
                    "gap": gap,
                    "speed": max(ma.speed, mb.speed),
                    "a": (pa[0] + r0, pa[1] + c0),
                    "b": (pb[0] + r0, pb[1] + c0),
                }
            )
        return merge(refinement, flow, **kw)

    loop._Run._box = _box  # type: ignore[method-assign]
    loop.merge_by_motion = _merge  # type: ignore[assignment]
    config = NudgeSegConfig().without(*off)
    o = run_trial(TrialSpec(objects=objects, seed=seed, ycb_dir=ycb_dir, method=config))
    out = []
    truth: dict[int, Any] = {}
    for r in seen:
        index = o.result.frames[r["step"]].index
        gt = truth.setdefault(index, o.oracle.labels(index))

        def owner(pix: Any, gt: Any = gt) -> int:
            g = gt[pix]
            values, counts = np.unique(g[g > 0], return_counts=True)
            if counts.size == 0 or counts.max() < 0.7 * g.size:
                return -1
            return int(values[np.argmax(counts)])

        oa, ob = owner(r["a"]), owner(r["b"])
        if oa > 0 and ob > 0:
            out.append((r["gap"], r["speed"], int(oa == ob)))
    return out


def main() -> None:
    ap = trial_arguments(__doc__.splitlines()[0])
    args = ap.parse_args()
    from nudgeseg.perception.masks import MaskConfig

    jobs = [(args.objects, s, args.ycb_dir, without(args)) for s in parse_seeds(args.seeds)]
    rows = np.array(
        [r for part in map_trials(_one, jobs, args.workers) for r in part], dtype=np.float64
    ).reshape(-1, 3)
    cfg = MaskConfig()
    print(f"{args.objects}, seeds {args.seeds}: {len(rows)} (pair, nudge) gaps, both moving")
    for kind, name in ((1, "one object"), (0, "two objects")):
        sel = rows[rows[:, 2] == kind]
        if not len(sel):
            print(f"  {name}: none")
            continue
        gap, speed = sel[:, 0], sel[:, 1]
        tol = cfg.distinct_gap_px + cfg.distinct_gap_rel * speed
        bounds = "  ".join(f"<= {b:.2f} px {np.mean(gap <= b):.0%}" for b in (0.75, 1.0, 1.25, 1.5))
        print(
            f"  {name} ({len(sel)}): gap median {np.median(gap):.2f} px;  {bounds};  "
            f"within the two-bodies tolerance {np.mean(gap <= tol):.0%}"
        )


if __name__ == "__main__":
    main()
