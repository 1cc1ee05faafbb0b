"""The flow of a nudge's crop against the flow of its changed window (a benchmark).

Runs the default method on tuning trials (the window off, so every variant sees the
same steps) and hands every interactive step's pair of frames and crop to three
flows, all DIS with the method's crop settings:

- ``crop``: the whole crop (the default, ``estimate_crop``);
- ``window``: only the window where the frames changed (``change_margin_px`` = 32),
  started from a level-2 pass over the crop (``DISFlow.estimate_window``, the option);
- ``window-alone``: the same window handed to DIS as a crop of its own.

Printed per flow: the median and mean time of the step's flow and rho (one thread),
the mean end-point error on the ground truth's moving pixels (true motion above 1 px;
steps with at least 200 of them) and on its still pixels (below 0.2 px), and the
window's share of the crop. Ground truth is read here, in the evaluation layer, only to
score.

    python benchmarks/bench_change_window.py --objects ycb --seeds 0-2 \
        --ycb-dir ../shared/data/ycb
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import platform  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _tuning import parse_seeds, trial_arguments  # noqa: E402
from bench_flow import epe_map  # noqa: E402

MARGIN_PX = 32


def _steps(objects: str, seed: int, ycb_dir: str | None) -> list[tuple[Any, ...]]:
    """(reference, moving, crop, true flow, true valid) of every interactive step."""
    from nudgeseg.perception.flow import DISFlow
    from nudgeseg.perception.loop import NudgeSegConfig, run_nudgeseg
    from nudgeseg.robot.sim_robot import SimRobot
    from nudgeseg.sim.scene import make_world

    world, _ = make_world(objects, seed, ycb_dir=ycb_dir)
    robot = SimRobot(world, "arm", seed=seed)
    steps: list[tuple[Any, ...]] = []

    class Probe:
        name = "dis"

        def __init__(self) -> None:
            self.base = DISFlow()

        def estimate(self, reference, moving):  # noqa: ANN001, ANN201
            return self.base.estimate(reference, moving)

        def estimate_crop(self, reference, moving, box):  # noqa: ANN001, ANN201
            gt, valid = robot.oracle.flow(reference.index, moving.index)
            steps.append((reference, moving, box, gt[box], valid[box]))
            return self.base.estimate_crop(reference, moving, box)

    try:
        run_nudgeseg(robot, Probe(), config=NudgeSegConfig(change_margin_px=None), seed=seed)
    finally:
        world.close()
    return steps


def main() -> None:
    from nudgeseg.perception.flow import DISFlow, estimate_crop, estimate_where_changed

    ap = trial_arguments(__doc__.splitlines()[0])
    ap.set_defaults(seeds="0-2", objects="rocks")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    steps = [
        s for seed in parse_seeds(args.seeds) for s in _steps(args.objects, seed, args.ycb_dir)
    ]
    dis = DISFlow()

    class CropOnly:
        """DIS without estimate_window: handed the window as a crop of its own."""

        name = "dis"

        def estimate(self, reference, moving):  # noqa: ANN001, ANN201
            return dis.estimate(reference, moving)

        def estimate_crop(self, reference, moving, box):  # noqa: ANN001, ANN201
            return dis.estimate_crop(reference, moving, box)

    alone = CropOnly()
    flows = {
        "crop": lambda r, m, b: (estimate_crop(dis, r, m, b), None),
        "window": lambda r, m, b: estimate_where_changed(dis, r, m, b, margin_px=MARGIN_PX),
        "window-alone": lambda r, m, b: estimate_where_changed(alone, r, m, b, margin_px=MARGIN_PX),
    }
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, flow on 1 thread")
    print(f"{args.objects}, tuning seeds {args.seeds}, {len(steps)} interactive steps, 800x600")
    print("| flow | ms a step, median | mean | moving EPE (px) | still EPE (px) | window share |")
    print("|---|---|---|---|---|---|")
    for name, fn in flows.items():
        ms, moving, still, share = [], [], [], []
        for r, m, box, gt, valid in steps:
            t = time.perf_counter()
            fr, window = fn(r, m, box)
            ms.append((time.perf_counter() - t) * 1e3)
            err = epe_map(fr.flow, gt)
            mag = np.hypot(gt[..., 0], gt[..., 1])
            mov, calm = valid & (mag > 1.0), valid & (mag < 0.2)
            if mov.sum() >= 200:
                moving.append(float(err[mov].mean()))
            still.append(float(err[calm].mean()))
            h, w = fr.uncertainty.shape
            rows, cols = window if window is not None else (slice(0, h), slice(0, w))
            share.append((rows.stop - rows.start) * (cols.stop - cols.start) / (h * w))
        print(
            f"| {name} | {np.median(ms):.1f} | {np.mean(ms):.1f} | {np.mean(moving):.3f} | "
            f"{np.mean(still):.4f} | {np.mean(share):.2f} |"
        )


if __name__ == "__main__":
    main()
