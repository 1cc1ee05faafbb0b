"""DIS variants on the frames the method sees: the nudges' crops of tuning trials.

(A benchmark, not a test.) NudgeSeg runs tuning trials with its default flow; at every
interactive step the pair of frames and the step's crop are also given to each DIS
variant, and every flow is scored against the simulator's ground truth (read here, in
the evaluation layer, only to score). Printed per variant:

- ``moving EPE``: the mean end-point error (px) over the ground truth's moving pixels
  (valid, true motion above 1 px), averaged over the steps with at least 200 of them;
- ``rim EPE``: the same on the moving pixels within 4 px of a pixel that does not move
  (the objects' rims, where a flow smears two motions into each other);
- ``ms``: the median time of one forward call on the crop, one thread (``default``:
  the method's own crop settings, called again the same way).

Variants are OpenCV ``DISOpticalFlow`` setters applied to the method's crop settings
(the ``ultrafast`` preset at ``DISConfig.crop_finest_scale``), as JSON, e.g.
``'{"gd25": {"GradientDescentIterations": 25}}'``. The method's own trajectory does not
depend on them (it always runs the default), so every variant sees the same pairs.

    python benchmarks/flow_on_nudges.py --objects ycb --seeds 0-9 \
        --ycb-dir ../shared/data/ycb [--variants JSON] [--workers 2]
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import json
import os
import statistics
import time
from typing import Any

import cv2
import numpy as np
from _tuning import map_trials, parse_seeds, trial_arguments
from bench_flow import epe_map

os.environ.setdefault("MUJOCO_GL", "egl")

DEFAULT_VARIANTS = {
    "gd25": {"GradientDescentIterations": 25},
    "gd50": {"GradientDescentIterations": 50},
    "no-mean-norm": {"UseMeanNormalization": False},
    "patch12": {"PatchSize": 12},
    "var5": {"VariationalRefinementIterations": 5},
}


def _variant(setters: dict[str, Any]) -> cv2.DISOpticalFlow:
    from nudgeseg.perception.flow import DISConfig

    cfg = DISConfig()
    dis = cv2.DISOpticalFlow.create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
    scale = cfg.finest_scale if cfg.crop_finest_scale is None else cfg.crop_finest_scale
    if scale is not None:
        dis.setFinestScale(int(scale))
    for name, value in setters.items():
        setter = getattr(dis, f"set{name}", None)
        if setter is None:
            raise SystemExit(f"DISOpticalFlow has no setter set{name} (variant {setters})")
        setter(value)
    return dis


def run_seed(job: tuple[str, int, str | None, dict[str, dict[str, Any]]]) -> dict[str, Any]:
    """One trial: per variant, the EPEs of its steps and its call times."""
    from nudgeseg.perception.flow import DISFlow
    from nudgeseg.perception.loop import NudgeSegConfig, run_nudgeseg
    from nudgeseg.robot.sim_robot import SimRobot
    from nudgeseg.sim.scene import make_world

    objects, seed, ycb_dir, variants = job
    cv2.setNumThreads(1)
    world, _ = make_world(objects, seed, ycb_dir=ycb_dir)
    robot = SimRobot(world, "arm", seed=seed)
    names = ["default", *variants]
    out: dict[str, Any] = {k: {"moving": [], "rim": [], "ms": []} for k in names}

    class Probe:
        """The default DIS for the method; every variant scored on the same crops."""

        name = "dis"

        def __init__(self) -> None:
            self.base = DISFlow()
            # the method's crop settings again, timed and scored as the variants are
            self.dis = {"default": _variant({})} | {k: _variant(v) for k, v in variants.items()}

        def estimate(self, reference, moving):  # noqa: ANN001, ANN201
            return self.base.estimate(reference, moving)

        def estimate_crop(self, reference, moving, box):  # noqa: ANN001, ANN201
            result = self.base.estimate_crop(reference, moving, box)
            gt, valid = robot.oracle.flow(reference.index, moving.index)
            gt, valid = gt[box], valid[box]
            mov = valid & (np.hypot(gt[..., 0], gt[..., 1]) > 1.0)
            if mov.sum() < 200:
                return result
            still = cv2.dilate((~mov).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
            rim = mov & still
            a = np.ascontiguousarray(reference.image[box])
            b = np.ascontiguousarray(moving.image[box])
            flows = []
            for k, dis in self.dis.items():
                t = time.perf_counter()
                f = np.asarray(dis.calc(a, b, None), np.float32)
                flows.append((k, f, (time.perf_counter() - t) * 1e3))
            for k, f, ms in flows:
                err = epe_map(f, gt)
                out[k]["moving"].append(float(err[mov].mean()))
                if rim.any():
                    out[k]["rim"].append(float(err[rim].mean()))
                out[k]["ms"].append(ms)
            return result

    try:
        run_nudgeseg(robot, Probe(), config=NudgeSegConfig(), seed=seed)
    finally:
        world.close()
    return out


def main() -> None:
    ap = trial_arguments(__doc__.splitlines()[0])
    ap.add_argument("--variants", default=json.dumps(DEFAULT_VARIANTS), help="JSON")
    args = ap.parse_args()
    variants = json.loads(args.variants)
    seeds = parse_seeds(args.seeds)
    jobs = [(args.objects, s, args.ycb_dir, variants) for s in seeds]
    rows = map_trials(run_seed, jobs, args.workers)
    names = ["default", *variants]
    print(f"{args.objects}, tuning seeds {args.seeds}")
    print("| variant | moving EPE (px) | rim EPE (px) | ms a crop call, median | steps |")
    print("|---|---|---|---|---|")
    for k in names:
        moving = [e for r in rows for e in r[k]["moving"]]
        rim = [e for r in rows for e in r[k]["rim"]]
        ms = [t for r in rows for t in r[k]["ms"]]
        print(
            f"| {k} | {np.mean(moving):.3f} | {np.mean(rim):.3f} | "
            f"{statistics.median(ms):.1f} | {len(moving)} |"
        )


if __name__ == "__main__":
    main()
