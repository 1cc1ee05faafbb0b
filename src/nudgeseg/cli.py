"""The ``nudgeseg`` command line."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _add_scene_args(p: argparse.ArgumentParser) -> None:
    from nudgeseg.cli_config import add_world_args
    from nudgeseg.robot.sim_robot import ROBOTS
    from nudgeseg.sim.objects import OBJECT_SETS

    p.add_argument(
        "--objects",
        default="rocks",
        help=f"object set ({', '.join(OBJECT_SETS)}) or an object folder",
    )
    p.add_argument("--seed", type=int, default=0, help="scene seed (object choice, count, pile)")
    p.add_argument("--count", type=int, default=None, help="number of objects (default: drawn)")
    p.add_argument("--robot", default="arm", choices=tuple(ROBOTS), help="embodiment")
    p.add_argument("--ycb-dir", default=None, help="folder of YCB objects (or $NUDGESEG_YCB_DIR)")
    add_world_args(p)
    p.add_argument(
        "--on-fault",
        choices=("retry", "raise"),
        default="retry",
        help="on a faulty scene: retry with the next attempt seed, or fail",
    )


def cmd_scene(args: argparse.Namespace) -> int:
    """Build a scene, take a frame, move the camera, take another; write ground truth."""
    from nudgeseg import io, viz
    from nudgeseg.cli_config import world_config_from_args
    from nudgeseg.robot.sim_robot import SimRobot
    from nudgeseg.sim.scene import make_world

    out = io.ensure_dir(args.out)
    t0 = time.perf_counter()
    world, faults = make_world(
        args.objects,
        args.seed,
        count=args.count,
        ycb_dir=args.ycb_dir,
        config=world_config_from_args(args),
        on_fault=args.on_fault,
    )
    for f in faults:
        print(f"retried: {f}", file=sys.stderr)
    robot = SimRobot(world, args.robot, seed=args.seed)
    f0 = robot.observe()
    f1 = robot.move_camera(np.array(args.camera_move, dtype=np.float64))
    oracle = robot.oracle
    flow, valid = oracle.flow(f0.index, f1.index)
    io.write_png(out / "frame0.png", f0.image)
    io.write_png(out / "frame1.png", f1.image)
    io.write_png(out / "labels0.png", oracle.labels(f0.index))
    io.write_png(out / "labels1.png", oracle.labels(f1.index))
    np.save(out / "depth0.npy", oracle.depth(f0.index))
    np.save(out / "depth1.npy", oracle.depth(f1.index))
    np.save(out / "flow01.npy", flow)
    io.write_png(out / "valid01.png", valid)
    io.write_json(
        out / "camera.json",
        {
            "intrinsics": f0.intrinsics.to_dict(),
            "K": f0.intrinsics.matrix,
            "convention": "pose = camera-to-world, OpenCV axes (x right, y down, z forward), m",
            "pose0": oracle.camera_pose(f0.index),
            "pose1": oracle.camera_pose(f1.index),
            "believed_pose0": f0.pose,
            "believed_pose1": f1.pose,
            "objects": args.objects,
            "seed": args.seed,
            "robot": args.robot,
            "instances": [g.name for g in world.groups],
            "glued": [g.glued for g in world.groups],
            "object_poses0": oracle.object_poses(f0.index),
            "retried_faults": faults,
        },
    )
    depth = oracle.depth(f0.index)
    sheet = viz.contact_sheet(
        [
            f0.image,
            f1.image,
            viz.labels_to_color(oracle.labels(f0.index)),
            viz.colormap(depth),
            viz.flow_to_color(np.where(valid[..., None], flow, 0)),
            (valid * 255).astype(np.uint8),
        ],
        ["frame 0", "frame 1 (camera moved)", "labels 0", "depth 0", "GT flow 0->1", "valid 0->1"],
    )
    io.write_png(out / "contact_sheet.png", sheet)
    print(
        f"scene {args.objects} seed {args.seed}: {len(world.groups)} instances "
        f"({sum(g.glued for g in world.groups)} glued), written to {out} "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    world.close()
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """Run one NudgeSeg trial end to end in the simulator and write its outputs."""
    from nudgeseg.cli_config import configs_from_args
    from nudgeseg.eval.trial import TrialSpec, run_trial

    world, method = configs_from_args(args)
    spec = TrialSpec(
        objects=args.objects,
        seed=args.seed,
        robot=args.robot,
        flow=args.flow,
        count=args.count,
        ycb_dir=args.ycb_dir,
        world=world,
        method=method,
    )
    print(
        f"nudgeseg run: {args.objects} seed {args.seed}, robot {args.robot}, flow {args.flow} "
        f"-> {args.out}",
        flush=True,
    )
    outcome = run_trial(spec, out=Path(args.out), progress=True)
    s = outcome.scores
    print(
        f"done in {outcome.seconds:.1f} s: {outcome.result.n_nudges} nudges, "
        f"{s.segments} segments for {s.objects} objects; IoU {s.iou:.3f}, DR50 {s.dr50:.2f}, "
        f"DR75 {s.dr75:.2f}, IoU_s {s.iou_s:.3f} ({outcome.result.termination})"
    )
    print(f"pictures: {args.out}/final.png, {args.out}/run.gif, {args.out}/step_*.png")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    parser = argparse.ArgumentParser(
        prog="nudgeseg",
        description="Segment unseen objects by nudging them (NudgeSeg, ICRA 2020).",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("scene", help="build a simulated scene and write frames and ground truth")
    _add_scene_args(p)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--camera-move",
        type=float,
        nargs=3,
        default=(0.03, 0.0, 0.0),
        metavar=("DX", "DY", "DZ"),
        help="camera translation in its own frame, m",
    )
    p.set_defaults(func=cmd_scene)

    from nudgeseg.cli_config import add_method_args
    from nudgeseg.perception.flow import FLOW_BACKENDS

    for name, hlp in (
        ("run", "run one NudgeSeg trial in the simulator"),
        ("demo", "run a trial with the defaults into ./nudgeseg-demo/"),
    ):
        p = sub.add_parser(name, help=hlp)
        _add_scene_args(p)
        p.add_argument(
            "--flow",
            default="dis",
            choices=tuple(FLOW_BACKENDS),
            help="flow backend: dis (default), pwc (learned) or oracle (ground truth)",
        )
        add_method_args(p, variants=True)
        if name == "run":
            p.add_argument("--out", required=True, help="output folder")
        else:
            p.set_defaults(out="nudgeseg-demo", seed=3)
        p.set_defaults(func=cmd_run)

    from nudgeseg.eval.cli_eval import add_parsers as add_eval_parsers

    add_eval_parsers(sub)
    from nudgeseg.train.cli_flow import add_parsers as add_flow_parsers

    add_flow_parsers(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``nudgeseg`` console script."""
    return run_command(build_parser().parse_args(argv))


def run_command(args: argparse.Namespace) -> int:
    """Run the sub-command of parsed arguments; its exit status.

    Bad input (a ``ValueError``, a bad object folder, a faulty scene, a missing file) is
    one line on stderr and status 2; Ctrl-C is status 130.
    """
    from nudgeseg.sim.objects import ObjectFolderError
    from nudgeseg.sim.world import SceneFault

    try:
        return int(args.func(args))
    except (ValueError, ObjectFolderError, SceneFault, FileNotFoundError) as exc:
        print(f"nudgeseg {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"nudgeseg {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
