"""Reproduce the frozen parameters of the passive baselines (a benchmark script, not a test).

For every sequence of Table I and every tuning seed (seeds 0.. of
``nudgeseg.eval.sequences.TUNING_SEEDS``, never an evaluation seed), run the default
NudgeSeg interaction, take the frames a passive method sees (the initial frame and the
frame after every nudge, with their ground truth), then grid-search each baseline with
``nudgeseg.eval.baselines.tune`` (best time index per trial, mean IoU over trials) and
print the best points beside ``FROZEN_PARAMS``.

    python benchmarks/tune_baselines.py [--seeds 2] [--max-frames 6] [--cache /tmp/tune]

The frozen values in ``baselines.py`` came from ``--seeds 2 --max-frames 6`` at 800 x 600
(8 tuning trials, 2 per sequence; about 2 min to collect the frames and 7 + 2 min of grid
search on a loaded 2-core machine); the scores it printed are in that module's comment.
The perception defaults change the interaction and so the frames after the first; rerun
this script (and update ``FROZEN_PARAMS``) when they change much.
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import argparse
import dataclasses
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from nudgeseg.eval.baselines import FROZEN_PARAMS, SEGMENTERS, tune  # noqa: E402
from nudgeseg.eval.methods import EvalSettings, NoiseSetting, base_spec, interaction_frames  # noqa: E402
from nudgeseg.eval.sequences import TABLE_SEQUENCES, TUNING_SEEDS, resolve_sequence  # noqa: E402
from nudgeseg.eval.trial import run_trial  # noqa: E402
from nudgeseg.sim.world import CameraConfig, WorldConfig  # noqa: E402

Frames = list[tuple[np.ndarray, np.ndarray]]


def _subsample(n: int, k: int) -> list[int]:
    if k <= 0 or n <= k:
        return list(range(n))
    return sorted({int(round(i)) for i in np.linspace(0, n - 1, k)})


def collect(args: argparse.Namespace) -> list[Frames]:
    """The tuning trials' frames, from the cache folder when they are there."""
    settings = EvalSettings(
        world=WorldConfig(camera=CameraConfig(width=args.width, height=args.height)),
        ycb_dir=args.ycb_dir,
    )
    trials: list[Frames] = []
    for name in TABLE_SEQUENCES:
        seq = resolve_sequence(name, ycb_dir=args.ycb_dir)
        for seed in range(args.seeds):
            assert seed in TUNING_SEEDS
            cache = (
                Path(args.cache) / f"{name}-{seed}-{args.width}x{args.height}.npz"
                if args.cache
                else None
            )
            if cache is not None and cache.is_file():
                d = np.load(cache)
                trials.append(list(zip(d["images"], d["gts"], strict=True)))
                continue
            t0 = time.perf_counter()
            # base_spec takes a trial index; the tuning seed replaces the evaluation seed.
            spec = base_spec(seq, 0, settings, NoiseSetting())
            spec = dataclasses.replace(spec, seed=seed)
            outcome = run_trial(spec)
            fr = interaction_frames(outcome)
            keep = _subsample(len(fr.images), args.max_frames)
            frames = [(fr.images[i], fr.gts[i]) for i in keep]
            print(
                f"  {name} seed {seed}: {len(fr.images)} frames, kept {len(keep)} "
                f"({time.perf_counter() - t0:.1f} s)",
                flush=True,
            )
            if cache is not None:
                cache.parent.mkdir(parents=True, exist_ok=True)
                np.savez_compressed(
                    cache,
                    images=np.stack([f[0] for f in frames]),
                    gts=np.stack([f[1] for f in frames]),
                )
            trials.append(frames)
    return trials


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", type=int, default=2, help="tuning seeds 0..N-1 per sequence")
    ap.add_argument("--max-frames", type=int, default=6, help="frames kept per trial (0 = all)")
    ap.add_argument("--width", type=int, default=800)
    ap.add_argument("--height", type=int, default=600)
    ap.add_argument("--methods", default=",".join(SEGMENTERS), help="segmenters to tune")
    ap.add_argument("--cache", default=None, help="folder to keep the collected frames in")
    ap.add_argument(
        "--ycb-dir",
        default=os.environ.get(
            "NUDGESEG_YCB_DIR", os.path.join(os.path.dirname(__file__), "../../shared/data/ycb")
        ),
    )
    args = ap.parse_args()
    if not 1 <= args.seeds <= len(TUNING_SEEDS):
        raise SystemExit(f"--seeds must be in [1, {len(TUNING_SEEDS)}]")
    t0 = time.perf_counter()
    print(
        f"collecting frames: {len(TABLE_SEQUENCES)} sequences x {args.seeds} tuning seeds",
        flush=True,
    )
    trials = collect(args)
    print(
        f"collected {sum(len(t) for t in trials)} frames of {len(trials)} trials "
        f"in {time.perf_counter() - t0:.0f} s",
        flush=True,
    )
    for name in args.methods.split(","):
        t1 = time.perf_counter()
        result = tune(name, trials)
        print(f"\n{name}: {len(result.table)} grid points in {time.perf_counter() - t1:.0f} s")
        for p, score in result.table[:5]:
            print(f"  mean best-frame IoU {score:.3f}  {p}")
        frozen = FROZEN_PARAMS[name]
        frozen_score = dict(result.table).get(frozen)
        same = "the same as" if result.params == frozen else "DIFFERENT from"
        shown = "not in grid" if frozen_score is None else f"{frozen_score:.3f}"
        print(
            f"  best: {result.params} (IoU {result.score:.3f}), {same} FROZEN_PARAMS "
            f"({frozen}, IoU {shown})"
        )


if __name__ == "__main__":
    main()
