"""Score a motion segmenter nudge by nudge on recorded inputs, free of trajectory noise.

A change to the motion segmentation changes which nudges follow, and with them the
scenes: over 30 tuning seeds a sequence's mean IoU then moves by about ±0.01–0.02 for
that reason alone, which hides most perception changes. This script takes the
trajectories out of the comparison:

- ``record`` runs the default method on tuning seeds and writes, for every nudge, what
  the loop handed its segmenter (the crops of the frames before and after, the crop's
  flow, its valid mask), the clusters the default segmenter gave, and from the
  simulator the ground-truth labels of the frame before and each object's motion (one
  ``<set>_<seed>.npz`` per trial; existing files are kept, so a stopped run resumes);
- ``score`` feeds every recorded call to a segmenter (the default DBSCAN one with
  ``--set`` overrides of its ``ClusterConfig``, or your own ``MotionSegmenter`` with
  ``--segmenter module:factory``) and scores its clusters against the ground truth,
  per set: for each object that moved (>= 3 mm or >= 3°, >= 200 px in the crop) the
  IoU of its best-matching cluster (mean, and the share >= 0.5 and >= 0.75), the
  clusters, the merged ones (>= 30 % of two objects) and the fragments (clusters
  whose object already has a better one). ``same`` counts the calls that gave exactly
  the recorded clusters (all of them for the default: the replay is exact).

These are per-nudge scores of the segmenter alone; the loop carries, merges and
verifies the clusters over many nudges, so a per-nudge gain need not survive into the
final masks (check with ``tune_nudgeseg.py``). Ground truth is read here, in a
benchmark, to score; no method sees it.

    python benchmarks/score_segmenter.py record --objects ycb --seeds 0-19 \\
        --ycb-dir ../shared/data/ycb --dir /tmp/calls [--workers 2]
    python benchmarks/score_segmenter.py score --dir /tmp/calls \\
        [--set '{"second_pass_grid_step": 2}'] [--segmenter mymodule:make] [--workers 2]
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import argparse
import dataclasses
import importlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from _tuning import map_trials, parse_seeds

#: An object counts as moved in a nudge from this translation (m) or rotation (degrees)
#: (``nudgeseg.eval.anatomy.moved_between``; the anatomy's own bound on rotation is 5°).
MOVED_M, MOVED_DEG = 0.003, 3.0
#: Objects with fewer pixels in the crop than this are not scored.
MIN_VISIBLE_PX = 200


def _set_name(objects: str) -> str:
    return Path(objects).name if os.sep in objects else objects


def _record_one(job: tuple[str, int, str | None, str]) -> str:
    objects, seed, ycb_dir, folder = job
    os.environ.setdefault("MUJOCO_GL", "egl")
    from nudgeseg.eval.anatomy import AnatomyConfig, moved_between
    from nudgeseg.eval.trial import TrialSpec, run_trial

    path = Path(folder) / f"{_set_name(objects)}_{seed}.npz"
    if path.exists():
        return f"{path.name}: kept"
    calls: list[dict[str, Any]] = []

    def on_motion(before: Any, after: Any, box: Any, flow: Any, valid: Any, motion: Any) -> None:
        calls.append(
            dict(
                bi=before.index,
                ai=after.index,
                box=box,
                before=np.ascontiguousarray(before.image[box]),
                after=np.ascontiguousarray(after.image[box]),
                flow=flow,
                valid=valid,
                labels=motion.labels,
            )
        )

    o = run_trial(
        TrialSpec(objects=objects, seed=seed, ycb_dir=ycb_dir),
        step_pictures=False,
        on_motion=on_motion,
    )
    bounds = AnatomyConfig(moved_translation_m=MOVED_M, moved_rotation_deg=MOVED_DEG)
    arrays: dict[str, np.ndarray] = {}
    meta = []
    for i, c in enumerate(calls):
        poses_i, poses_j = o.oracle.object_poses(c["bi"]), o.oracle.object_poses(c["ai"])
        moved = moved_between(poses_i, poses_j, config=bounds).tolist()
        arrays[f"{i}_gt"] = o.oracle.labels(c["bi"])[c["box"]]
        for name in ("before", "after", "flow", "labels"):
            arrays[f"{i}_{name}"] = c[name]
        if c["valid"] is not None:
            arrays[f"{i}_valid"] = c["valid"]
        meta.append({"moved": moved})
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **arrays)
    tmp.replace(path)
    return f"{path.name}: {len(calls)} nudges"


def _calls(path: Path) -> list[dict[str, Any]]:
    with np.load(path) as z:
        meta = json.loads(str(z["meta"]))
        return [
            {
                "moved": m["moved"],
                **{n: z[f"{i}_{n}"] for n in ("gt", "before", "after", "flow", "labels")},
                "valid": z[f"{i}_valid"] if f"{i}_valid" in z else None,
            }
            for i, m in enumerate(meta)
        ]


def _make_segmenter(spec: str | None, overrides: dict[str, Any]) -> Any:
    from nudgeseg.perception.loop import NudgeSegConfig
    from nudgeseg.perception.segmenter import DBSCANSegmenter

    if spec is None:
        # As run_nudgeseg makes it: the method's cluster settings and smallest segment
        # (the segmenter's own default area, 800 px, is twice the method's).
        method = NudgeSegConfig()
        try:
            return DBSCANSegmenter(
                dataclasses.replace(method.cluster, **overrides),
                min_area_px=method.min_object_area_px,
            )
        except TypeError as exc:
            raise SystemExit(f"--set names a field ClusterConfig lacks: {exc}") from None
    module, _, name = spec.partition(":")
    factory: Callable[[], Any] = getattr(importlib.import_module(module), name or "make")
    return factory()


def _score_one(job: tuple[str, str | None, str]) -> tuple[str, dict[str, float]]:
    path, spec, overrides = job
    seg = _make_segmenter(spec, json.loads(overrides))
    t: dict[str, float] = dict.fromkeys(
        ("calls", "same", "objects", "iou", "d50", "d75", "clusters", "merged", "fragments"), 0
    )
    for c in _calls(Path(path)):
        labels = seg.segment(c["before"], c["after"], c["flow"], valid=c["valid"]).labels
        gt = c["gt"].astype(np.int64)
        t["calls"] += 1
        t["same"] += bool(np.array_equal(labels, c["labels"]))
        k_max, g_max = int(labels.max()), int(gt.max())
        table = np.bincount(
            (labels.astype(np.int64) * (g_max + 1) + gt).ravel(),
            minlength=(k_max + 1) * (g_max + 1),
        ).reshape(k_max + 1, g_max + 1)[1:]
        sizes = np.bincount(gt.ravel(), minlength=g_max + 1)
        for k, moved in enumerate(c["moved"], start=1):
            if k > g_max or sizes[k] < MIN_VISIBLE_PX or not moved:
                continue
            t["objects"] += 1
            if k_max:
                inter = table[:, k]
                best = float(np.max(inter / (table.sum(1) + sizes[k] - inter)))
                t["iou"] += best
                t["d50"] += best >= 0.5
                t["d75"] += best >= 0.75
        if k_max:
            share = table[:, 1:] / np.maximum(sizes[1:], 1)
            t["clusters"] += k_max
            t["merged"] += int(np.sum((share >= 0.3).sum(1) >= 2))
            owner = np.argmax(table[:, 1:], axis=1)
            t["fragments"] += k_max - len(np.unique(owner))
    return Path(path).name.rsplit("_", 1)[0], t


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = ap.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="run default trials and record every nudge's inputs")
    rec.add_argument("--objects", default="ycb")
    rec.add_argument("--seeds", default="0-19", help="tuning seeds, e.g. 0-19")
    rec.add_argument("--ycb-dir", default=os.environ.get("NUDGESEG_YCB_DIR"))
    sc = sub.add_parser("score", help="score a segmenter on the recorded nudges")
    sc.add_argument("--set", default="{}", help="JSON overrides of ClusterConfig")
    sc.add_argument("--segmenter", help="module:factory returning your MotionSegmenter")
    for p in (rec, sc):
        p.add_argument("--dir", required=True, help="folder of the recorded trials")
        p.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    folder = Path(args.dir)
    if args.command == "record":
        folder.mkdir(parents=True, exist_ok=True)
        jobs = [(args.objects, s, args.ycb_dir, str(folder)) for s in parse_seeds(args.seeds)]
        for line in map_trials(_record_one, jobs, args.workers):
            print(line, flush=True)
        return
    files = sorted(str(p) for p in folder.glob("*.npz") if not p.name.endswith(".tmp.npz"))
    if not files:
        raise SystemExit(f"no recorded trials (*.npz) in {folder}; run 'record' first")
    try:
        json.loads(args.set)
    except json.JSONDecodeError as exc:
        raise SystemExit(f"--set is not JSON: {args.set!r} ({exc})") from None
    totals: dict[str, dict[str, float]] = {}
    for name, t in map_trials(
        _score_one, [(f, args.segmenter, args.set) for f in files], args.workers
    ):
        acc = totals.setdefault(name, dict.fromkeys(t, 0))
        for key, value in t.items():
            acc[key] += value
    print("set            nudges same  objects  IoU   >=0.5  >=0.75  clusters merged fragments")
    for name, t in sorted(totals.items()):
        n = max(t["objects"], 1)
        print(
            f"{name:14s} {t['calls']:6.0f} {t['same']:4.0f} {t['objects']:8.0f}  "
            f"{t['iou'] / n:.3f} {t['d50'] / n:6.3f} {t['d75'] / n:7.3f} "
            f"{t['clusters']:9.0f} {t['merged']:6.0f} {t['fragments']:9.0f}"
        )


if __name__ == "__main__":
    main()
