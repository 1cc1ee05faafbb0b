"""Why objects end merged: did the two objects of a merged segment ever move apart?

Runs NudgeSeg trials (default settings, tuning seeds) and, for every final segment that
covers at least 30 % of two or more ground-truth objects (the anatomy's "merged"
rule), looks up in the simulator's ground truth of every nudge which of the pair moved:

- ``both``: nudges that moved the two together;
- ``only_a`` / ``only_b``: nudges that moved one of them alone;
- ``stacked``: their centres lie less than ``--stack-xy-m`` apart horizontally and more
  than ``--stack-dz-m`` apart in height at the start (one rests on the other).

A pair of which one object never moved alone can only be told apart by a difference in
their common motion; a pair never moved apart at all cannot be told apart by motion.
It also prints the nudge whose hypothesis first put the pair in one segment (by its
reason; ``final`` when only the final completion and snap did), and how many nudges
after that moved one of the pair alone and how many of those split it again.
Ground truth is read here, in the evaluation layer, only to explain the failures.

    python benchmarks/anatomy_merged.py --objects ycb --seeds 0-29 \
        --ycb-dir ../shared/data/ycb [--workers 2] [--without snap-edges]
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import os
from typing import Any

import numpy as np
from _tuning import map_trials, parse_seeds, trial_arguments, without


def _shared(h: Any, g: Any, a: int, b: int) -> bool:
    """Whether one segment of ``h`` covers >= 30 % of both objects ``a`` and ``b`` of ``g``."""
    na, nb = max(int((g == a).sum()), 1), max(int((g == b).sum()), 1)
    for s in np.unique(h[h > 0]):
        seg = h == s
        if (seg & (g == a)).sum() >= 0.3 * na and (seg & (g == b)).sum() >= 0.3 * nb:
            return True
    return False


def _one(job: tuple[str, int, str | None, tuple[str, ...], float, float]) -> list[dict[str, Any]]:
    objects, seed, ycb_dir, off, stack_xy, stack_dz = job
    os.environ.setdefault("MUJOCO_GL", "egl")
    from nudgeseg.eval.trial import TrialSpec, run_trial
    from nudgeseg.perception.loop import NudgeSegConfig

    config = NudgeSegConfig().without(*off)
    o = run_trial(TrialSpec(objects=objects, seed=seed, ycb_dir=ycb_dir, method=config))
    assert o.anatomy is not None and o.initial_frame is not None
    anatomy = o.anatomy.to_dict()
    moved = [set(n["moved"]) for n in anatomy["per_nudge"]]
    poses = o.oracle.object_poses(o.initial_frame.index)
    centre = {i + 1: poses[i][:3, 3] for i in range(len(poses))}
    lab, gt = o.result.labels, o.gt_labels
    # each step's hypothesis and the simulator's labels of its frame
    steps = [
        (h, o.oracle.labels(f.index), r.reason)
        for h, f, r in zip(o.result.hypotheses, o.result.frames, o.result.steps, strict=True)
    ]
    rows = []
    for s in np.unique(lab[lab > 0]):
        seg = lab == s
        inside = [
            int(k)
            for k in np.unique(gt[seg & (gt > 0)])
            if (seg & (gt == k)).sum() >= 0.3 * (gt == k).sum()
        ]
        for i, a in enumerate(inside):
            for b in inside[i + 1 :]:
                d = centre[a] - centre[b]
                joint = [_shared(h, g, a, b) for h, g, _ in steps]
                first = next((i for i, j in enumerate(joint) if j), None)
                alone = [
                    i
                    for i, m in enumerate(moved)
                    if first is not None and i > first and (a in m) != (b in m)
                ]
                rows.append(
                    {
                        "joined_by": "final" if first is None else steps[first][2],
                        "alone_after": len(alone),
                        "split_after": sum(not joint[i] for i in alone),
                        "seed": seed,
                        "a": a,
                        "b": b,
                        "both": sum(a in m and b in m for m in moved),
                        "only_a": sum(a in m and b not in m for m in moved),
                        "only_b": sum(b in m and a not in m for m in moved),
                        "stacked": bool(np.hypot(d[0], d[1]) < stack_xy and abs(d[2]) > stack_dz),
                    }
                )
    return rows


def main() -> None:
    ap = trial_arguments(__doc__.splitlines()[0])
    ap.add_argument("--stack-xy-m", type=float, default=0.045, help="stacked: centres closer")
    ap.add_argument("--stack-dz-m", type=float, default=0.03, help="stacked: heights apart")
    args = ap.parse_args()
    off = without(args)
    jobs = [
        (args.objects, s, args.ycb_dir, off, args.stack_xy_m, args.stack_dz_m)
        for s in parse_seeds(args.seeds)
    ]
    rows = [r for trial in map_trials(_one, jobs, args.workers) for r in trial]
    print("seed  a  b  both only_a only_b stacked joined_by            alone_after split_after")
    for r in rows:
        print(
            f"{r['seed']:4d} {r['a']:2d} {r['b']:2d} {r['both']:5d} {r['only_a']:6d} "
            f"{r['only_b']:6d} {'yes' if r['stacked'] else 'no':7s} {r['joined_by']:20s} "
            f"{r['alone_after']:11d} {r['split_after']:11d}"
        )
    n = len(rows)
    never = sum(r["only_a"] == 0 and r["only_b"] == 0 for r in rows)
    one_never = sum((r["only_a"] == 0) != (r["only_b"] == 0) for r in rows)
    stacked = sum(r["stacked"] for r in rows)
    by: dict[str, int] = {}
    for r in rows:
        by[r["joined_by"]] = by.get(r["joined_by"], 0) + 1
    print("first joined by (a step's reason; final: only the final completion and snap):", by)
    alone = sum(r["alone_after"] for r in rows)
    split = sum(r["split_after"] for r in rows)
    print(f"after the join, {alone} nudges moved one of a pair alone; {split} of them split it")
    print(
        f"{n} merged pairs: {never} never moved apart, {one_never} with one object never "
        f"moved without the other, {n - never - one_never} moved apart both ways; "
        f"{stacked} stacked"
    )


if __name__ == "__main__":
    main()
