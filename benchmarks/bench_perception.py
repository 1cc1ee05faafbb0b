"""Speed of the NudgeSeg perception step and of a whole trial (a benchmark, not a test).

Runs full rocks trials at 800x600 with the DIS backend on ONE core (OpenCV and BLAS
limited to one thread) and prints, over all interactive steps, the median time of each
perception stage (flow + uncertainty, segmentation, policy, propagation) and its share,
and the wall time of each trial. Goals (issue 3): perception step <= 50 ms, trial <= 20 s.

    python benchmarks/bench_perception.py [--seeds 0-2] [--objects rocks] [--robot arm]
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402

from nudgeseg.eval.trial import TrialSpec, run_trial  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--objects", default="rocks")
    ap.add_argument("--robot", default="arm")
    ap.add_argument("--seeds", default="0-2", help="tuning seeds, e.g. 0-2")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    a, b = (int(x) for x in args.seeds.split("-"))
    stages: dict[str, list[float]] = {
        "flow": [],
        "segmentation": [],
        "policy": [],
        "propagation": [],
    }
    totals, robot, trials = [], [], []
    for seed in range(a, b + 1):
        t = time.perf_counter()
        out = run_trial(TrialSpec(objects=args.objects, seed=seed, robot=args.robot))
        trials.append(time.perf_counter() - t)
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
        f"{args.objects}, robot {args.robot}, seeds {args.seeds}, 800x600, DIS; {len(totals)} steps"
    )
    for name, v in stages.items():
        m = statistics.median(v)
        print(f"  {name:13s} median {1000 * m:6.1f} ms  ({100 * m / med_total:4.1f} % of the step)")
    print(
        f"perception step median {1000 * med_total:.1f} ms (goal 50 ms); "
        f"robot/simulator per step median {statistics.median(robot):.2f} s"
    )
    print(
        f"trial wall time: median {statistics.median(trials):.1f} s, "
        f"max {max(trials):.1f} s (goal 20 s)"
    )


if __name__ == "__main__":
    main()
