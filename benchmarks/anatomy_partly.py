"""Why objects end half segmented: where the pixels of the "partly" objects went.

Runs NudgeSeg trials (default settings, tuning seeds) and, for every ground-truth object
whose best final segment has IoU in [0.5, 0.75) (the anatomy's "partly" class), counts
in the final frame:

- ``missed_bg``: pixels of the object that no segment holds;
- ``missed_split``: pixels in another segment that is mostly this object's (cut in two);
- ``missed_stolen``: pixels in a segment that is mostly another object's or table;
- ``extra_table`` / ``extra_objects``: pixels of the best segment on the table / on
  other objects (the segment runs onto them).

For the other object the best segment covers most (at least ``--min-bleed-px``), it
also counts, from the simulator's poses, the nudges that moved the two together
(``both``), this object alone (``a_alone``) and the other alone (``b_alone``): a
segment that still runs onto a neighbour after one of the two moved alone is a failure
of perception or Algorithm 1, one whose pair never moved apart is one of the policy.
Ground truth is read here, in the evaluation layer, only to explain the failures.

Each row also says whether the object is a glued group (``glued``; YCB-attached and
GrassMoss glue pairs), and the summary is given for glued groups and single objects
apart. ``--set`` takes config overrides as ``tune_nudgeseg.py`` does.

    python benchmarks/anatomy_partly.py --objects ycb --seeds 0-29 \
        --ycb-dir ../shared/data/ycb [--workers 2] [--without snap-edges] \
        [--set '{"min_object_area_px": 800}']
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import json
import os
from typing import Any

import numpy as np
from _tuning import config_with, map_trials, parse_seeds, trial_arguments, without

#: IoU range of the anatomy's "partly" class (DR_50's and DR_75's thresholds).
_PARTLY = (0.5, 0.75)


def _best_segment(lab: Any, obj: Any) -> tuple[int, float]:
    """The label of the segment of ``lab`` with the highest IoU with ``obj``, and it."""
    best, best_iou = 0, 0.0
    for k in np.unique(lab[obj]):
        if k == 0:
            continue
        seg = lab == k
        iou = float((seg & obj).sum() / (seg | obj).sum())
        if iou > best_iou:
            best, best_iou = int(k), iou
    return best, best_iou


def _one(
    job: tuple[str, int, str | None, tuple[str, ...], int, str],
) -> list[dict[str, Any]]:
    objects, seed, ycb_dir, off, min_bleed, overrides = job
    os.environ.setdefault("MUJOCO_GL", "egl")
    from nudgeseg.eval.trial import TrialSpec, run_trial

    config = config_with(json.loads(overrides)).without(*off)
    o = run_trial(TrialSpec(objects=objects, seed=seed, ycb_dir=ycb_dir, method=config))
    assert o.anatomy is not None
    moved = [set(n["moved"]) for n in o.anatomy.to_dict()["per_nudge"]]
    lab, gt = o.result.labels, o.gt_labels
    rows = []
    for a in np.unique(gt[gt > 0]):
        obj = gt == a
        k, iou = _best_segment(lab, obj)
        if not _PARTLY[0] <= iou < _PARTLY[1]:
            continue
        seg = lab == k
        missed = obj & ~seg
        split = stolen = 0
        for q in np.unique(lab[missed & (lab > 0)]):
            other = lab == q
            n = int((other & obj).sum())
            if n > 0.5 * other.sum():
                split += n
            else:
                stolen += n
        row = {
            "seed": seed,
            "a": int(a),
            "glued": bool(o.glued[int(a) - 1]),
            "iou": iou,
            "area": int(obj.sum()),
            "missed_bg": int((missed & (lab == 0)).sum()),
            "missed_split": split,
            "missed_stolen": stolen,
            "extra_table": int((seg & (gt == 0)).sum()),
            "extra_objects": int((seg & ~obj & (gt > 0)).sum()),
            "b": 0,
        }
        onto = gt[seg & ~obj & (gt > 0)]
        if onto.size:
            ids, counts = np.unique(onto, return_counts=True)
            b = int(ids[counts.argmax()])
            if counts.max() >= min_bleed:
                row.update(
                    b=b,
                    bleed=int(counts.max()),
                    both=sum(a in m and b in m for m in moved),
                    a_alone=sum(a in m and b not in m for m in moved),
                    b_alone=sum(b in m and a not in m for m in moved),
                )
        rows.append(row)
    return rows


def main() -> None:
    ap = trial_arguments(__doc__.splitlines()[0])
    ap.add_argument(
        "--min-bleed-px", type=int, default=300, help="least pixels on a neighbour to report it"
    )
    ap.add_argument("--set", default="{}", help="JSON config overrides, as tune_nudgeseg.py")
    args = ap.parse_args()
    off = without(args)
    seeds = parse_seeds(args.seeds)
    jobs = [(args.objects, s, args.ycb_dir, off, args.min_bleed_px, args.set) for s in seeds]
    rows = [r for trial in map_trials(_one, jobs, args.workers) for r in trial]
    keys = ("missed_bg", "missed_split", "missed_stolen", "extra_table", "extra_objects")
    head = "seed  a glued  iou  area " + " ".join(f"{k:>13s}" for k in keys)
    print(head + "   b bleed both a_alone b_alone")
    for r in rows:
        line = f"{r['seed']:4d} {r['a']:2d} {'yes' if r['glued'] else 'no':>5s}"
        line += f" {r['iou']:.2f} {r['area']:5d} "
        line += " ".join(f"{r[k]:13d}" for k in keys)
        if r["b"]:
            line += f"  {r['b']:2d} {r['bleed']:5d} {r['both']:4d}"
            line += f" {r['a_alone']:7d} {r['b_alone']:7d}"
        print(line)
    groups = [("", rows)]
    if any(r["glued"] for r in rows):
        groups += [
            (" glued", [r for r in rows if r["glued"]]),
            (" single", [r for r in rows if not r["glued"]]),
        ]
    for name, group in groups:
        area = max(sum(r["area"] for r in group), 1)
        print(
            f"{len(group)}{name} partly objects, {area} px; as a share of their pixels: "
            + ", ".join(f"{k} {sum(r[k] for r in group) / area:.1%}" for k in keys)
        )
    bled = [r for r in rows if r["b"]]
    never = sum(r["a_alone"] == 0 and r["b_alone"] == 0 for r in bled)
    still = len(bled) - never
    b_still = sum(r["both"] == 0 and r["b_alone"] == 0 for r in bled)
    print(
        f"{len(bled)} run onto a neighbour (>= {args.min_bleed_px} px): {never} never moved "
        f"apart from it, {still} moved apart at least once (in {b_still} of these the "
        "neighbour never moved at all)"
    )


if __name__ == "__main__":
    main()
