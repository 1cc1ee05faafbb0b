"""Run NudgeSeg trials on TUNING seeds and print per-trial and mean metrics.

Defaults of the method are chosen with this script on seeds 0-99, which no evaluation
reports (evaluation seeds start at 1000). Config overrides are a JSON object whose keys
are NudgeSegConfig fields or "component.field" (e.g. "policy.distance_m").

    python benchmarks/tune_nudgeseg.py --objects rocks --seeds 0-4 \
        --set '{"policy.distance_m": 0.005}' [--flow dis|oracle] [--robot arm|quadrotor]
        [--eps-angle 30] [--eps-magnitude 20]
        [--workers 2] [--pictures DIR] [--against '{}']

With ``--against OVERRIDES`` the same seeds also run with those overrides (``'{}'``: the
defaults), and the script prints the paired difference, ``--set`` minus ``--against``,
of IoU, DR_75 and nudges: the mean over the seeds with its 95 % Student-t interval, and
how many trials came out the same. Pairing takes out how hard each scene is, which is
most of the spread between trials; what is left is the change itself and the noise of
trajectories that part ways after a changed decision: the 95 % half-width of a paired
mean difference is about +-0.04 IoU over 30 seeds and +-0.02-0.03 over 100
(docs/issue10.md, "Level 0 in the active step too"), so a small change needs 60-100 seeds.
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import argparse
import json
import os
import time
from collections import Counter

import numpy as np
from _tuning import config_with, map_trials, parse_seeds


def trial_spec(seed: int, args: argparse.Namespace):  # noqa: ANN201
    """The trial of ``seed`` with the command line's objects, robot, flow, image size and
    config overrides (the arguments :func:`add_trial_arguments` adds)."""
    from nudgeseg.eval.trial import TrialSpec
    from nudgeseg.sim.world import CameraConfig, WorldConfig

    return TrialSpec(
        objects=args.objects,
        seed=seed,
        robot=args.robot,
        flow=args.flow,
        ycb_dir=args.ycb_dir,
        world=WorldConfig(camera=CameraConfig(width=args.width, height=args.height)),
        method=config_with(json.loads(args.set)),
        eps_magnitude_pct=args.eps_magnitude,
        eps_angle_deg=args.eps_angle,
    )


def add_trial_arguments(ap: argparse.ArgumentParser, *, objects: str, budget: str = "{}") -> None:
    """The arguments :func:`trial_spec` reads, and the workers'."""
    ap.add_argument("--objects", default=objects)
    ap.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,3,7 (tuning seeds: < 100)")
    ap.add_argument("--set", default=budget, help="JSON config overrides")
    ap.add_argument("--flow", default="dis")
    ap.add_argument(
        "--eps-magnitude", type=float, default=0.0, help="flow noise eps_M, %% (Table III)"
    )
    ap.add_argument(
        "--eps-angle", type=float, default=0.0, help="flow noise eps_A, degrees (Table III)"
    )
    ap.add_argument("--robot", default="arm")
    ap.add_argument("--width", type=int, default=800)
    ap.add_argument("--height", type=int, default=600)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--ycb-dir", default=os.path.join(os.path.dirname(__file__), "../../shared/data/ycb")
    )


def _one(job: tuple) -> tuple:
    seed, args = job
    os.environ.setdefault("MUJOCO_GL", "egl")
    from nudgeseg.eval.trial import run_trial

    spec = trial_spec(seed, args)
    t = time.perf_counter()
    name = os.path.basename(os.path.normpath(args.objects))
    out = os.path.join(args.pictures, f"{name}_{seed}") if args.pictures else None
    o = run_trial(spec, out=out)
    s = o.scores
    anatomy = o.anatomy.to_dict() if o.anatomy is not None else None
    reasons = [r.reason for r in o.result.steps]
    return (
        seed,
        s.iou,
        s.dr50,
        s.dr75,
        s.iou_s,
        s.segments,
        s.objects,
        o.result.n_nudges,
        o.result.termination,
        time.perf_counter() - t,
        anatomy,
        reasons,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_trial_arguments(ap, objects="rocks")
    ap.add_argument("--pictures", default=None, help="write each trial's pictures under DIR")
    ap.add_argument(
        "--against",
        default=None,
        help="JSON config overrides of a baseline run on the same seeds ('{}': the "
        "defaults); prints the paired difference --set minus --against",
    )
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds)
    for name in ("set", "against"):
        text = getattr(args, name)
        if text is not None:
            try:
                config_with(json.loads(text))
            except (ValueError, TypeError, AttributeError) as e:
                raise SystemExit(f"--{name} {text!r} is not a config override: {e}") from None
    rows = map_trials(_one, [(s, args) for s in seeds], args.workers)
    print("seed   iou  dr50  dr75 iou_s segs objs nudges termination seconds")
    for r in rows:
        print(
            f"{r[0]:4d} {r[1]:5.3f} {r[2]:5.2f} {r[3]:5.2f} {r[4]:5.3f} {r[5]:4d} {r[6]:4d} "
            f"{r[7]:6d} {r[8]:11s} {r[9]:6.1f}"
        )
    a = np.array([r[1:5] for r in rows], dtype=float)
    m = np.nanmean(a, axis=0)
    print(
        f"MEAN iou {m[0]:.3f} dr50 {m[1]:.3f} dr75 {m[2]:.3f} iou_s {m[3]:.3f} "
        f"nudges {np.mean([r[7] for r in rows]):.1f}  ({args.objects}, {args.flow}, {args.robot})"
    )
    _print_anatomy(rows)
    if args.against is not None:
        base_args = argparse.Namespace(**{**vars(args), "set": args.against, "pictures": None})
        base = map_trials(_one, [(s, base_args) for s in seeds], args.workers)
        _print_paired(rows, base, args.set, args.against)


def _print_paired(rows: list[tuple], base: list[tuple], variant: str, against: str) -> None:
    """Per metric: the two means and the paired difference with its 95 % t-interval."""
    from scipy import stats

    print(f"PAIRED {variant} minus {against} ({len(rows)} seeds)")
    for name, col in (("iou", 1), ("dr50", 2), ("dr75", 3), ("nudges", 7)):
        a = np.array([r[col] for r in rows], dtype=float)
        b = np.array([r[col] for r in base], dtype=float)
        ok = np.isfinite(a) & np.isfinite(b)
        d = a[ok] - b[ok]
        half = (
            float(stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size))
            if d.size > 1
            else float("nan")
        )
        print(
            f"  {name:6s} {b[ok].mean():7.3f} -> {a[ok].mean():7.3f}  "
            f"difference {d.mean():+.3f} +- {half:.3f}"
        )
    same = sum(r[1:8] == q[1:8] for r, q in zip(rows, base, strict=True))
    print(f"  trials the same in every score: {same} of {len(rows)}")


def _print_anatomy(rows: list[tuple]) -> None:
    """Pooled failure anatomy of the trials: objects by class, nudges by outcome, and
    each nudge reason's outcomes (where the nudges of each phase go)."""
    objects: Counter[str] = Counter()
    nudges: Counter[str] = Counter()
    by_reason: dict[str, Counter[str]] = {}
    for r in rows:
        anatomy, reasons = r[10], r[11]
        if anatomy is None:
            continue
        objects.update(anatomy["objects"])
        nudges.update(anatomy["nudges"])
        for reason, n in zip(reasons, anatomy["per_nudge"], strict=False):
            by_reason.setdefault(reason, Counter())[n["outcome"]] += 1
    for title, counts in (("objects", objects), ("nudges", nudges)):
        total = max(sum(counts.values()), 1)
        cells = "  ".join(f"{k} {100 * v / total:.1f}%" for k, v in counts.items() if v)
        print(f"ANATOMY {title} ({total}): {cells}")
    for reason, counts in sorted(by_reason.items()):
        cells = "  ".join(f"{k} {v}" for k, v in counts.most_common())
        print(f"  {reason:26s} {sum(counts.values()):4d}: {cells}")


if __name__ == "__main__":
    main()
