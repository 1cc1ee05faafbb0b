"""What each nudge of a run is worth: the IoU of the loop's hypothesis after every nudge.

Runs NudgeSeg on TUNING seeds and scores the hypothesis the loop holds after each nudge
against the simulator's ground truth of that nudge's frame (the loop's own masks; the
final completion and edge snap make the run's output, scored on its own line, higher).
Prints, nudge by nudge, the mean IoU over the trials (a trial that ended earlier keeps
its last value), the mean IoU change each kind of nudge brought (by the reason the loop
gives for it), and optionally plots the curves. This is how the default budget
(``max_nudges``) was chosen: a budget of B scores the hypothesis after nudge B.

    python benchmarks/iou_by_nudge.py --objects ycb --seeds 0-29 \
        [--set '{"max_nudges": 15}'] [--flow dis|oracle] [--robot arm|quadrotor]
        [--ycb-dir ../shared/data/ycb] [--plot out.png]
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import argparse
import os
from collections import defaultdict

import numpy as np
from _tuning import map_trials, parse_seeds
from tune_nudgeseg import add_trial_arguments


def _one(job: tuple) -> tuple:
    seed, args = job
    os.environ.setdefault("MUJOCO_GL", "egl")
    from tune_nudgeseg import trial_spec

    from nudgeseg.eval.metrics import score_segmentation
    from nudgeseg.eval.trial import run_trial

    o = run_trial(trial_spec(seed, args))
    r = o.result
    ious = [
        score_segmentation(h, o.oracle.labels(f.index)).iou
        for h, f in zip(r.hypotheses, r.frames, strict=True)
    ]
    return seed, o.scores.iou, r.termination, ious, [s.reason for s in r.steps]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_trial_arguments(ap, objects="ycb", budget='{"max_nudges": 15}')
    ap.add_argument("--plot", default=None, help="write the curves to this PNG")
    args = ap.parse_args()
    rows = map_trials(_one, [(s, args) for s in parse_seeds(args.seeds)], args.workers)
    longest = max(len(r[3]) for r in rows)
    held = np.array([[r[3][min(k, len(r[3]) - 1)] for k in range(longest)] for r in rows])
    print(f"{args.objects}, seeds {args.seeds}, {len(rows)} trials, overrides {args.set}")
    print("nudges made  mean IoU of the hypothesis  trials still running")
    for k in range(longest):
        running = sum(len(r[3]) > k for r in rows)
        print(f"{k + 1:11d}  {held[:, k].mean():24.3f}  {running:20d}")
    print(f"final labels (completed, snapped): mean IoU {np.mean([r[1] for r in rows]):.3f}")
    gains: dict[str, list[float]] = defaultdict(list)
    for r in rows:
        for k in range(1, len(r[3])):
            gains[r[4][k]].append(r[3][k] - r[3][k - 1])
    print(f"{'reason':26s}  nudges  mean IoU change  lowered by > 0.05  raised by > 0.05")
    for reason, g in sorted(gains.items(), key=lambda kv: -len(kv[1])):
        a = np.array(g)
        print(
            f"{reason:26s} {a.size:7d} {a.mean():+16.3f} {int((a < -0.05).sum()):18d} "
            f"{int((a > 0.05).sum()):17d}"
        )
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
        for r in rows:
            ax.plot(np.arange(1, len(r[3]) + 1), r[3], color="0.75", lw=0.8)
        ax.plot(np.arange(1, longest + 1), held.mean(axis=0), color="C0", lw=2.5, label="mean")
        ax.set_xlabel("nudges made")
        ax.set_ylabel("IoU of the loop's hypothesis")
        name = os.path.basename(os.path.normpath(args.objects))
        ax.set_title(f"{name}, tuning seeds {args.seeds}: IoU after each nudge")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
        fig.tight_layout()
        fig.savefig(args.plot)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
