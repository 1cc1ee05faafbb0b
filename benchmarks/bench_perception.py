"""Speed of the NudgeSeg perception step and of a whole trial (a benchmark, not a test).

Runs full rocks trials at 800x600 with the DIS backend on ONE core (OpenCV and BLAS
limited to one thread) and prints, over all interactive steps, the median time of each
perception stage (flow + uncertainty, segmentation, policy, propagation) and its share,
the wall time of each trial, the median of ONE full-frame DIS call (the method's DIS
settings, forward only) on the run's own frame pairs and the step's ratio to it, and the
peak resident memory of the process. Goals: perception step <= 25 ms (issue 12), trial
<= 20 s (issue 3).

    python benchmarks/bench_perception.py [--seeds 0-2] [--objects rocks] [--robot arm]
        [--ycb-dir ../shared/data/ycb] [--set '{"change_margin_px": 32}']
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
from _tuning import config_with  # noqa: E402

from nudgeseg.eval.trial import TrialSpec, run_trial  # noqa: E402
from nudgeseg.perception.flow import DISConfig, DISFlow  # noqa: E402


def _one_dis_call_s(pairs: list[tuple]) -> float:
    """Median seconds of one forward DIS call (the method's settings) over ``pairs``."""
    dis = DISFlow(dataclasses.replace(DISConfig(), uncertainty="none"))
    times = []
    for a, b in pairs:
        t = time.perf_counter()
        dis.estimate_images(a, b)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--objects", default="rocks")
    ap.add_argument("--robot", default="arm")
    ap.add_argument("--seeds", default="0-2", help="tuning seeds, e.g. 0-2")
    ap.add_argument("--ycb-dir", default=os.environ.get("NUDGESEG_YCB_DIR"))
    ap.add_argument("--set", default="{}", help="JSON config overrides, as tune_nudgeseg.py")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    a, b = (int(x) for x in args.seeds.split("-"))
    stages: dict[str, list[float]] = {
        "flow": [],
        "segmentation": [],
        "policy": [],
        "propagation": [],
    }
    totals, robot, trials, pairs = [], [], [], []
    for seed in range(a, b + 1):
        t = time.perf_counter()
        spec = TrialSpec(
            objects=args.objects,
            seed=seed,
            robot=args.robot,
            ycb_dir=args.ycb_dir,
            method=config_with(json.loads(args.set)),
        )
        out = run_trial(spec)
        trials.append(time.perf_counter() - t)
        frames = out.result.frames
        pairs += [(x.image, y.image) for x, y in zip(frames, frames[1:], strict=False)]
        for step in out.result.steps:
            if step.kind == "active":
                continue
            tm = step.timings
            stages["flow"].append(tm.flow_s)
            stages["segmentation"].append(tm.segmentation_s)
            stages["policy"].append(tm.policy_s)
            stages["propagation"].append(tm.propagation_s)
            totals.append(tm.perception_s)
            robot.append(tm.robot_s)
    med_total = statistics.median(totals)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, perception on 1 thread")
    print(
        f"{args.objects}, robot {args.robot}, seeds {args.seeds}, 800x600, DIS, "
        f"overrides {args.set}; {len(totals)} steps"
    )
    for name, v in stages.items():
        m = statistics.median(v)
        print(f"  {name:13s} median {1000 * m:6.1f} ms  ({100 * m / med_total:4.1f} % of the step)")
    print(
        f"perception step median {1000 * med_total:.1f} ms (goal 25 ms); "
        f"robot/simulator per step median {statistics.median(robot):.2f} s"
    )
    print(
        f"trial wall time: median {statistics.median(trials):.1f} s, "
        f"max {max(trials):.1f} s (goal 20 s)"
    )
    dis = _one_dis_call_s(pairs)
    print(
        f"one full-frame DIS call: median {1000 * dis:.1f} ms over {len(pairs)} of the run's "
        f"frame pairs; perception step = {med_total / dis:.1f} DIS calls (goal 25 ms)"
    )
    rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB
    print(f"peak resident memory of this process (simulator + perception): {rss_mib:.0f} MiB")


if __name__ == "__main__":
    main()
