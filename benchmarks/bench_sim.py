"""Speed of the simulated world on this machine (a benchmark, not a test).

Prints: one 800x600 frame with labels and depth; building and settling a scene; one
nudge (servo, push, retract, settle, frame). Goals (issue 2): <= 0.15 s, <= 3 s, <= 1.5 s.

    python benchmarks/bench_sim.py [--objects rocks] [--seeds 5]
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import argparse
import os
import platform
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from nudgeseg.robot.sim_robot import SimRobot  # noqa: E402
from nudgeseg.sim.scene import make_world  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--objects", default="rocks")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument(
        "--ycb-dir", default=os.path.join(os.path.dirname(__file__), "../../shared/data/ycb")
    )
    args = ap.parse_args()
    build, frame, nudge, attempts = [], [], [], []
    for seed in range(100, 100 + args.seeds):
        t = time.perf_counter()
        world, faults = make_world(args.objects, seed, ycb_dir=args.ycb_dir)
        build.append(time.perf_counter() - t)
        attempts.append(len(faults) + 1)
        robot = SimRobot(world, "arm", seed=seed)
        robot.observe()  # first frame creates the GL context
        for _ in range(3):
            t = time.perf_counter()
            robot.observe()
            frame.append(time.perf_counter() - t)
        f = robot.observe()
        labels = robot.oracle.labels(f.index)
        v, u = np.nonzero(labels > 0)
        c = np.array([u.mean(), v.mean()])
        for k in range(2):
            d = np.array([np.cos(k * 2.0), np.sin(k * 2.0)])
            t = time.perf_counter()
            robot.nudge(c - 0.6 * (u.max() - u.min()) * d, d, 0.04)
            nudge.append(time.perf_counter() - t)
        world.close()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    print(f"objects: {args.objects}, {args.seeds} seeds, 800x600")
    print(f"frame with labels+depth: median {statistics.median(frame):.3f} s (goal 0.15)")
    print(
        f"build+settle scene:      median {statistics.median(build):.2f} s, "
        f"max {max(build):.2f} s, attempts {attempts} (goal 3)"
    )
    print(
        f"one nudge incl. frame:   median {statistics.median(nudge):.2f} s, "
        f"max {max(nudge):.2f} s (goal 1.5)"
    )


if __name__ == "__main__":
    main()
