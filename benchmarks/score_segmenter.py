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

``score --flow`` hands the segmenter another flow on the same calls: the simulator's
(``oracle``, recorded with the calls), that flow smoothed or made noisy, the exact flow
with DIS's valid mask or the reverse, or DIS again with other settings (``dis:{}``
gives the recorded flow back). It tells what in a flow the segmenter needs, free of the
trajectories' noise (docs/issue10.md, "What exact flow gives each nudge").

These are per-nudge scores of the segmenter alone; the loop carries, merges and
verifies the clusters over many nudges, so a per-nudge gain need not survive into the
final masks (check with ``tune_nudgeseg.py``). Ground truth is read here, in a
benchmark, to score; no method sees it.

    python benchmarks/score_segmenter.py record --objects ycb --seeds 0-19 \\
        --ycb-dir ../shared/data/ycb --dir /tmp/calls [--workers 2]
    python benchmarks/score_segmenter.py score --dir /tmp/calls \\
        [--set '{"second_pass_grid_step": 2}'] [--segmenter mymodule:make] [--workers 2]
        [--flow oracle | oracle-blur:2 | dis:'{"crop_gradient_iterations": 25}' | ...]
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
from types import SimpleNamespace
from typing import Any

import cv2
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
        gt_flow, gt_valid = o.oracle.flow(c["bi"], c["ai"])
        arrays[f"{i}_gtflow"] = gt_flow[c["box"]].astype(np.float32)
        arrays[f"{i}_gtvalid"] = gt_valid[c["box"]]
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
                # recordings made before the ground-truth flow was recorded have none
                "gtflow": z[f"{i}_gtflow"] if f"{i}_gtflow" in z else None,
                "gtvalid": z[f"{i}_gtvalid"] if f"{i}_gtvalid" in z else None,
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


#: The flows ``score --flow`` can hand the segmenter instead of the recorded one.
FLOWS = (
    "recorded: the flow and valid mask the loop had (DIS, the default method's); exact",
    "oracle: the simulator's flow, valid as the oracle-flow method's (its rho <= 2 px)",
    "oracle+dis-valid: the simulator's flow with the recorded (DIS forward-backward) valid",
    "dis+oracle-valid: the recorded flow with the oracle's valid",
    "dis+occlusion: the recorded valid less what the truth marks occluded",
    "dis+edges: the recorded valid less the oracle's motion-boundary band",
    "oracle-blur:S: the simulator's flow smoothed by a Gaussian of S px, oracle's valid",
    "oracle-noise:S: the simulator's flow plus Gaussian noise of S px a component",
    "backend:NAME: the flow backend NAME (e.g. learned-rho) on the recorded crops",
    "recorded+backend-valid:NAME: the recorded flow with backend NAME's valid mask",
    "recorded-blur:S: the recorded flow smoothed by a Gaussian of S px, its valid",
    "recorded-median:K: the recorded flow median-filtered over K x K px (K 3 or 5)",
    "dis+both: the recorded valid and the oracle's together",
    "dis:JSON: DIS again on the recorded crops with DISConfig overrides, e.g. dis:{}; "
    'the keys "_bound" (rho bound of the valid mask, px) and "_jump" (leave out pixels '
    "within 1 px of a flow step above this, px) change the valid mask",
)


#: The --flow kinds that read the recorded ground-truth flow.
_EXACT_KINDS = (
    "oracle",
    "oracle+dis-valid",
    "dis+oracle-valid",
    "dis+occlusion",
    "dis+both",
    "dis+edges",
    "oracle-blur",
    "oracle-noise",
)
_BACKENDS: dict[str, Any] = {}  # flow backends of --flow backend:NAME, built once a worker


def _oracle_valid(flow: np.ndarray, gt_valid: np.ndarray) -> np.ndarray:
    """The valid mask the loop gives the segmenter with ``--flow oracle``: the oracle
    backend's rho (its flow's jumps, invalid where the truth has no correspondence)
    under the method's bound."""
    from nudgeseg.perception.flow import OracleFlow
    from nudgeseg.perception.loop import NudgeSegConfig

    frame = SimpleNamespace(image=np.zeros(flow.shape[:2], np.uint8), index=0)
    rho = OracleFlow(lambda i, j: (flow, gt_valid)).estimate(frame, frame).uncertainty  # type: ignore[arg-type]
    bound = NudgeSegConfig().max_flow_uncertainty
    return rho <= (np.inf if bound is None else bound)


def _bounded(fr: Any, estimator: Any, bound: float | None) -> np.ndarray | None:
    """The valid mask the loop makes of a flow result: rho under ``bound`` times the
    backend's ``rho_scale``; None without a bound."""
    from nudgeseg.perception.flow import rho_scale

    return None if bound is None else fr.uncertainty <= bound * rho_scale(estimator)


def _rerun(c: dict[str, Any], kind: str, value: str) -> tuple[np.ndarray, np.ndarray | None]:
    """``dis:JSON``, ``backend:NAME``, ``recorded+backend-valid:NAME``: a flow backend
    run again on the recorded crops."""
    from nudgeseg.perception.flow import DISConfig, DISFlow, _flow_jump, make_flow_estimator
    from nudgeseg.perception.loop import NudgeSegConfig
    from nudgeseg.perception.morphology import disk

    bound = NudgeSegConfig().max_flow_uncertainty
    if kind == "dis":
        settings = json.loads(value)
        bound = settings.pop("_bound", bound)
        jump = settings.pop("_jump", None)
        dis = DISFlow(DISConfig(**settings))
        fr = dis.estimate_crop(
            SimpleNamespace(image=c["before"]),  # type: ignore[arg-type]
            SimpleNamespace(image=c["after"]),  # type: ignore[arg-type]
            (slice(None), slice(None)),
        )
        valid = _bounded(fr, dis, bound)
        if jump is not None:
            steep = cv2.dilate(_flow_jump(fr.flow), disk(1)) > float(jump)
            valid = ~steep if valid is None else valid & ~steep
        return fr.flow, valid
    if value not in _BACKENDS:
        _BACKENDS[value] = make_flow_estimator(value)
    est = _BACKENDS[value]
    fr = est.estimate_images(c["before"], c["after"])
    return (fr.flow if kind == "backend" else c["flow"]), _bounded(fr, est, bound)


def _exact(
    c: dict[str, Any], kind: str, value: str, index: int
) -> tuple[np.ndarray, np.ndarray | None]:
    """The kinds of ``_EXACT_KINDS``: the recorded exact flow, or DIS's flow with masks
    made from it."""
    if c["gtflow"] is None:
        raise SystemExit(f"--flow {kind} needs the ground-truth flow; record again")
    gt, gt_valid = c["gtflow"], c["gtvalid"]
    exact_valid = _oracle_valid(gt, gt_valid)
    rec_valid = np.ones(gt_valid.shape, bool) if c["valid"] is None else c["valid"]
    if kind == "oracle-blur":
        sigma = float(value)
        blurred = np.dstack([cv2.GaussianBlur(gt[..., i], (0, 0), sigma) for i in range(2)])
        return blurred.astype(np.float32), exact_valid
    if kind == "oracle-noise":
        rng = np.random.default_rng(index)
        return (gt + rng.normal(0.0, float(value), gt.shape)).astype(np.float32), exact_valid
    return {
        "oracle": (gt, exact_valid),
        "oracle+dis-valid": (gt, c["valid"]),
        "dis+oracle-valid": (c["flow"], exact_valid),
        "dis+occlusion": (c["flow"], rec_valid & gt_valid),
        "dis+both": (c["flow"], rec_valid & exact_valid),
        "dis+edges": (c["flow"], rec_valid & (exact_valid | ~gt_valid)),
    }[kind]


def _flow_for(c: dict[str, Any], spec: str, index: int) -> tuple[np.ndarray, np.ndarray | None]:
    """The flow and valid mask of the recorded call ``c`` under ``--flow spec``."""
    if spec == "recorded":
        return c["flow"], c["valid"]
    kind, _, value = spec.partition(":")
    if kind in ("dis", "backend", "recorded+backend-valid"):
        return _rerun(c, kind, value)
    if kind in ("recorded-blur", "recorded-median"):
        f = c["flow"]
        if kind == "recorded-blur":
            out = [cv2.GaussianBlur(f[..., i], (0, 0), float(value)) for i in range(2)]
        else:
            out = [cv2.medianBlur(np.ascontiguousarray(f[..., i]), int(value)) for i in range(2)]
        return np.dstack(out).astype(np.float32), c["valid"]
    if kind in _EXACT_KINDS:
        return _exact(c, kind, value, index)
    raise SystemExit(f"unknown --flow {spec!r}; one of:\n  " + "\n  ".join(FLOWS))


def _score_one(job: tuple[str, str | None, str, str]) -> tuple[str, dict[str, float]]:
    path, spec, overrides, flow_spec = job
    seg = _make_segmenter(spec, json.loads(overrides))
    t: dict[str, float] = dict.fromkeys(
        ("calls", "same", "objects", "iou", "d50", "d75", "clusters", "merged", "fragments"), 0
    )
    for index, c in enumerate(_calls(Path(path))):
        flow, valid = _flow_for(c, flow_spec, index)
        labels = seg.segment(c["before"], c["after"], flow, valid=valid).labels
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
    sc.add_argument(
        "--flow",
        default="recorded",
        help="the flow handed to the segmenter (default: the recorded one); one of: "
        + "; ".join(FLOWS),
    )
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
        _score_one, [(f, args.segmenter, args.set, args.flow) for f in files], args.workers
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
