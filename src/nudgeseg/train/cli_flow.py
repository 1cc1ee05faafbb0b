"""The ``train-flow`` and ``flow`` sub-commands of the ``nudgeseg`` command line.

``nudgeseg train-flow --out weights.pt --minutes N [--model learned|pwc]`` trains the
learned flow (DIS refined by a network, :mod:`nudgeseg.perception.refine`) or the
compact PWC-Net on simulator pairs (resumable: it continues from ``weights.pt.ckpt``).
``nudgeseg flow A.png B.png --method dis|learned|pwc --out DIR`` estimates the flow
between any two images and writes ``flow.npy`` ((H, W, 2) float32, (dx, dy) pixels
from A to B), ``uncertainty.npy`` ((H, W) float32) and their colour pictures
``flow.png`` and ``uncertainty.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
import typing
from pathlib import Path
from typing import Any

import numpy as np

from nudgeseg.cli_config import MAX_SEED, bounded_float, bounded_int
from nudgeseg.perception.flow import FLOW_BACKENDS, DISConfig

__all__ = ["add_parsers", "cmd_train_flow", "cmd_flow", "DIS_PRESETS", "FLOW_METHODS"]

FLOW_METHODS: tuple[str, ...] = tuple(b for b in FLOW_BACKENDS if b != "oracle")
"""Methods of the ``flow`` sub-command: the flow backends but the simulator's oracle."""

MIN_FLOW_SIDE = 16  # pixels; DIS and PWC-Net need a few patches (a 1x1 image broke cv2)
MAX_IMAGE_PIXELS = 3840 * 2160  # as the simulator's camera (nudgeseg.sim.world)

DIS_PRESETS: tuple[str, ...] = typing.get_args(typing.get_type_hints(DISConfig)["preset"])
"""The DIS presets :class:`~nudgeseg.perception.flow.DISConfig` accepts."""


def cmd_train_flow(args: argparse.Namespace) -> int:
    """Train the learned flow or the PWC-Net (``nudgeseg train-flow``)."""
    from nudgeseg import io
    from nudgeseg.sim.gl import require_renderer
    from nudgeseg.train.train_flow import checkpoint_path, recipe, train_flow, train_rho_head

    if not args.minutes > 0:
        raise ValueError(f"--minutes must be > 0, got {args.minutes}")
    out_path = Path(args.out)
    if out_path.is_dir():
        raise ValueError(f"--out {out_path} is a folder; give a weights file such as weights.pt")
    io.check_output_dir(out_path.parent, what="--out's folder")
    if args.cache is not None:
        io.check_output_dir(args.cache, what="--cache")
    if args.rho_head_from is not None:
        if args.model != "learned":
            raise ValueError(
                "--rho-head-from trains the rho head of the learned flow: --model learned"
            )
        if not Path(args.rho_head_from).is_file():
            raise ValueError(f"--rho-head-from {args.rho_head_from} is not a file")
    require_renderer()
    base, network = recipe(args.model)
    kwargs: dict[str, Any] = {}
    if args.threads is not None:
        kwargs["threads"] = args.threads
    if args.cache is not None:
        kwargs["cache_dir"] = args.cache
    if args.pairs is not None:
        kwargs["n_pairs"] = args.pairs
    if args.batch_size is not None:
        kwargs["batch_size"] = args.batch_size
    config = dataclasses.replace(base, **kwargs)
    ckpt = checkpoint_path(args.out)
    if not args.no_resume and ckpt.exists():
        print(f"resuming from {ckpt}", flush=True)
    t0 = time.perf_counter()
    if args.rho_head_from is not None:
        out = train_rho_head(
            args.rho_head_from,
            args.out,
            args.minutes,
            config=config,
            resume=not args.no_resume,
            seed=args.seed,
        )
    else:
        out = train_flow(
            args.out,
            args.minutes,
            config=config,
            network=network,
            resume=not args.no_resume,
            seed=args.seed,
        )
    print(f"weights written to {out} ({time.perf_counter() - t0:.0f} s); checkpoint {ckpt}")
    return 0


def cmd_flow(args: argparse.Namespace) -> int:
    """Flow between two image files (``nudgeseg flow``)."""
    from nudgeseg import io, viz

    method = str(args.method)
    if method not in FLOW_METHODS:
        raise ValueError(f"unknown flow method {method!r}: choose one of {list(FLOW_METHODS)}")
    if method not in ("pwc", "learned", "learned-rho") and args.weights is not None:
        raise ValueError(
            f"--weights applies to --method learned, learned-rho or pwc only, not {method!r}"
        )
    if method != "dis" and args.preset is not None:
        raise ValueError(f"--preset applies to --method dis only, not {method!r}")
    io.check_output_dir(args.out)
    a = io.read_image(args.image_a)
    b = io.read_image(args.image_b)
    for name, img in ((args.image_a, a), (args.image_b, b)):
        h, w = img.shape[:2]
        if min(h, w) < MIN_FLOW_SIDE or h * w > MAX_IMAGE_PIXELS:
            raise ValueError(
                f"image {name} is {w}x{h}: flow needs at least {MIN_FLOW_SIDE}x{MIN_FLOW_SIDE} "
                f"and at most {MAX_IMAGE_PIXELS} pixels"
            )
    if a.shape != b.shape:
        raise ValueError(
            f"images must have the same size: {args.image_a} is {a.shape[1]}x{a.shape[0]}, "
            f"{args.image_b} is {b.shape[1]}x{b.shape[0]}"
        )
    estimator: Any
    if method == "pwc":
        from nudgeseg.perception.pwc import PWCFlow

        estimator = PWCFlow(args.weights)
    elif method in ("learned", "learned-rho"):
        from nudgeseg.perception.refine import LearnedFlow

        estimator = LearnedFlow(args.weights, flow="refined" if method == "learned" else "dis")
    else:
        from nudgeseg.perception.flow import DISConfig, DISFlow

        estimator = DISFlow(DISConfig() if args.preset is None else DISConfig(preset=args.preset))
    out = io.ensure_dir(args.out)
    t0 = time.perf_counter()
    result = estimator.estimate_images(a, b)
    seconds = time.perf_counter() - t0
    io.save_npy(out / "flow.npy", result.flow.astype(np.float32))
    io.save_npy(out / "uncertainty.npy", result.uncertainty.astype(np.float32))
    io.write_png(out / "flow.png", viz.flow_to_color(result.flow))
    io.write_png(out / "uncertainty.png", viz.colormap(result.uncertainty))
    mag = np.linalg.norm(result.flow, axis=-1)
    print(
        f"{method} flow {a.shape[1]}x{a.shape[0]} in {seconds:.2f} s: mean |flow| "
        f"{float(mag.mean()):.2f} px, max {float(mag.max()):.1f} px; mean uncertainty "
        f"{float(result.uncertainty.mean()):.3g}; written to {out}/flow.npy, "
        "uncertainty.npy, flow.png, uncertainty.png"
    )
    return 0


def add_parsers(subparsers: Any) -> None:
    """Add the ``train-flow`` and ``flow`` sub-commands to an argparse ``subparsers``."""
    p = subparsers.add_parser(
        "train-flow", help="train the learned flow (or the PWC-Net) on simulator pairs (resumable)"
    )
    p.add_argument(
        "--model",
        default="learned",
        choices=("learned", "pwc"),
        help="learned: DIS refined by a network (default); pwc: the compact PWC-Net",
    )
    p.add_argument("--out", required=True, help="weights file to write, e.g. weights.pt")
    p.add_argument(
        "--minutes",
        type=bounded_float("--minutes", 0.0, 10_000.0, lo_open=True),
        required=True,
        help="total training time, minutes (a resumed run continues up to this total)",
    )
    p.add_argument("--cache", default=None, help="folder of cached simulator pairs")
    p.add_argument(
        "--pairs",
        type=bounded_int("--pairs", 1, 1_000_000),
        default=None,
        help="simulator pairs to cache and use",
    )
    p.add_argument(
        "--batch-size",
        type=bounded_int("--batch-size", 1, 4096),
        default=None,
        help="pairs per training step",
    )
    p.add_argument(
        "--threads",
        type=bounded_int("--threads", 1, 1024),
        default=None,
        help="torch threads (default: the model's recipe, 2 for learned, 1 for pwc)",
    )
    p.add_argument(
        "--seed",
        type=bounded_int("--seed", 0, MAX_SEED),
        default=0,
        help="seed of sampling and initial weights",
    )
    p.add_argument(
        "--no-resume", action="store_true", help="start afresh even if <out>.ckpt exists"
    )
    p.add_argument(
        "--rho-head-from",
        default=None,
        metavar="WEIGHTS",
        help="the recipe's second stage: train only the full-resolution rho head on top of "
        "these learned-flow weights (the first stage's --out) and write --out",
    )
    p.set_defaults(func=cmd_train_flow)

    p = subparsers.add_parser("flow", help="optical flow and its uncertainty between two images")
    p.add_argument("image_a", help="reference image A (flow goes from A to B)")
    p.add_argument("image_b", help="moving image B, same size as A")
    p.add_argument("--method", default="pwc", choices=FLOW_METHODS, help="flow method")
    p.add_argument(
        "--weights", default=None, help="learned or PWC-Net weights (default: the shipped ones)"
    )
    p.add_argument(
        "--preset",
        default=None,
        choices=DIS_PRESETS,
        help=f"DIS preset (default {DISConfig().preset})",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=cmd_flow)
