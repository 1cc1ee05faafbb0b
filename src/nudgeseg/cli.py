"""The ``nudgeseg`` command line."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def _add_scene_args(p: argparse.ArgumentParser) -> None:
    from nudgeseg.cli_config import MAX_SEED, add_world_args, bounded_int
    from nudgeseg.robot.sim_robot import ROBOTS
    from nudgeseg.sim.objects import MAX_OBJECTS_PER_SCENE, OBJECT_SETS

    p.add_argument(
        "--objects",
        default="rocks",
        help=f"object set ({', '.join(OBJECT_SETS)}) or an object folder",
    )
    p.add_argument(
        "--seed",
        type=bounded_int("--seed", 0, MAX_SEED),
        default=0,
        help="scene seed (object choice, count, pile)",
    )
    p.add_argument(
        "--count",
        type=bounded_int("--count", 1, MAX_OBJECTS_PER_SCENE),
        default=None,
        help=f"number of objects, at most {MAX_OBJECTS_PER_SCENE} (default: drawn)",
    )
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
    from nudgeseg.sim.gl import require_renderer
    from nudgeseg.sim.objects import resolve_object_set
    from nudgeseg.sim.scene import make_world

    world_config = world_config_from_args(args)
    resolve_object_set(args.objects, ycb_dir=args.ycb_dir)
    cam = world_config.camera
    io.check_output_dir(args.out, need_bytes=_SCENE_BYTES_PER_PIXEL * cam.width * cam.height)
    require_renderer()
    t0 = time.perf_counter()
    world, faults = make_world(
        args.objects,
        args.seed,
        count=args.count,
        ycb_dir=args.ycb_dir,
        config=world_config,
        on_fault=args.on_fault,
    )
    out = io.ensure_dir(args.out)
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
    io.save_npy(out / "depth0.npy", oracle.depth(f0.index))
    io.save_npy(out / "depth1.npy", oracle.depth(f1.index))
    io.save_npy(out / "flow01.npy", flow)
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


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Estimate intrinsics and the table plane from checkerboard images; write camera.json."""
    from nudgeseg import io
    from nudgeseg.robot.calibrate import calibrate, parse_board, write_calibration
    from nudgeseg.robot.recording import read_camera_json

    board = parse_board(args.board)
    square_m = args.square_mm / 1000.0
    out = Path(args.out)
    if out.is_dir():
        raise ValueError(f"--out {out} is a folder; give the camera.json file to write")
    io.check_output_dir(out.parent if str(out.parent) else Path("."), what="--out's folder")
    fixed = read_camera_json(args.fix_intrinsics).intrinsics if args.fix_intrinsics else None
    images = [io.read_image(p) for p in args.images]
    table_view = len(images) - 1 if args.table_view is None else args.table_view
    if not 0 <= table_view < len(images):
        raise ValueError(f"--table-view {table_view} is not one of the images 0..{len(images) - 1}")
    cal = calibrate(
        images, board=board, square_m=square_m, table_view=table_view, intrinsics=fixed,
        model=args.intrinsics_model, names=list(args.images),
    )  # fmt: skip
    write_calibration(out, cal, board=board, square_m=square_m, images=list(args.images))
    k = cal.intrinsics
    fit = "given" if cal.model == "fixed" else f"{cal.model} model, rms {cal.rms_px:.2f} px"
    n = cal.table_camera.normal
    print(
        f"intrinsics ({fit}, {cal.views} view{'' if cal.views == 1 else 's'}): "
        f"fx {k.fx:.1f}, fy {k.fy:.1f}, cx {k.cx:.1f}, cy {k.cy:.1f} px; "
        f"table from {args.images[table_view]}: camera "
        f"{cal.camera_height_m * 1000:.1f} mm above it, normal in the camera frame "
        f"({n[0]:.3f}, {n[1]:.3f}, {n[2]:.3f}), rms {cal.table_rms_px:.2f} px; written to {out}"
    )
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """Run one NudgeSeg trial end to end in the simulator and write its outputs."""
    from nudgeseg import io
    from nudgeseg.cli_config import configs_from_args
    from nudgeseg.eval.trial import TrialSpec, run_trial
    from nudgeseg.sim.gl import require_renderer
    from nudgeseg.sim.objects import resolve_object_set

    world, method = configs_from_args(args)
    resolve_object_set(args.objects, ycb_dir=args.ycb_dir)
    out = Path(args.out)
    stale = _check_run_out(
        out, overwrite=args.overwrite, pixels=world.camera.width * world.camera.height,
        nudges=method.max_nudges,
    )  # fmt: skip
    record = getattr(args, "record", None)
    if record is not None:
        _check_record_dir(Path(record), out=out, pixels=world.camera.width * world.camera.height,
                          nudges=method.max_nudges)  # fmt: skip
    require_renderer()
    for path in stale:
        path.unlink()
    io.ensure_dir(out)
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
    outcome = run_trial(spec, out=out, progress=True, record=record)
    if outcome.write_error is not None:
        raise OSError(
            f"the trial ran but its files in {args.out} could not all be written: "
            f"{outcome.write_error}"
        )
    s = outcome.scores
    print(
        f"done in {outcome.seconds:.1f} s: {outcome.result.n_nudges} nudges, "
        f"{s.segments} segments for {s.objects} objects; IoU {s.iou:.3f}, DR50 {s.dr50:.2f}, "
        f"DR75 {s.dr75:.2f}, IoU_s {s.iou_s:.3f} ({outcome.result.termination})"
    )
    print(f"pictures: {args.out}/final.png, {args.out}/run.gif, {args.out}/step_*.png")
    if record is not None:
        print(f"recording: {record} (replay it with: nudgeseg segment {record} --out DIR)")
    return 0


def _check_record_dir(record: Path, *, out: Path, pixels: int, nudges: int) -> None:
    """Check ``--record`` before any work: a new or empty folder, writable, with room
    for every frame and its labels, and not ``--out``. Raises ValueError."""
    from nudgeseg import io

    if record.resolve() == out.resolve():
        raise ValueError(f"--record {record} is --out; give the recording its own folder")
    # Each frame: a grey PNG and a 16-bit label PNG (under 3 bytes a pixel together).
    io.check_output_dir(record, need_bytes=3 * pixels * (nudges + 2), what="--record")
    if record.is_dir() and any(record.iterdir()):
        raise ValueError(f"--record {record} is not empty; a recording needs a new folder")


def cmd_segment(args: argparse.Namespace) -> int:
    """Run NudgeSeg on a recording (replayed) and write its outputs."""
    import dataclasses

    from nudgeseg import io
    from nudgeseg.cli_config import method_config_from_args
    from nudgeseg.eval.segment import segment_recording
    from nudgeseg.robot.recording import load_recording

    recording = load_recording(args.recording)
    method = method_config_from_args(args)
    if args.max_nudges is None:
        # The recorded run's budget where known, else what was recorded: a replay
        # cannot nudge past its last recorded nudge.
        budget = recording.source.get("max_nudges")
        if not isinstance(budget, int) or budget < 1:
            budget = max(len(recording.nudges), 1)
        method = dataclasses.replace(method, max_nudges=budget)
    seed = args.seed
    if seed is None:
        recorded_seed = recording.source.get("seed")
        seed = recorded_seed if isinstance(recorded_seed, int) else 0
    out = Path(args.out)
    k = recording.intrinsics
    stale = _check_run_out(
        out, overwrite=args.overwrite, pixels=k.width * k.height, nudges=len(recording.nudges)
    )
    for path in stale:
        path.unlink()
    io.ensure_dir(out)
    print(
        f"nudgeseg segment: {args.recording} ({len(recording.frames)} frames, "
        f"{len(recording.nudges)} nudges), flow {args.flow}, seed {seed} -> {args.out}",
        flush=True,
    )
    o = segment_recording(recording, flow=args.flow, config=method, seed=seed, out=out)
    same = "the recorded nudges" if o.same_decisions else "nudges other than the recorded ones"
    print(
        f"done in {o.seconds:.1f} s: {o.result.n_nudges} nudges ({same}), "
        f"{o.summary()['segments']} segments ({o.result.termination})"
    )
    if o.scores is not None:
        s = o.scores
        print(
            f"against the recorded labels: {s.objects} objects; IoU {s.iou:.3f}, "
            f"DR50 {s.dr50:.2f}, DR75 {s.dr75:.2f}, IoU_s {s.iou_s:.3f}"
        )
    print(f"pictures: {args.out}/final.png, {args.out}/run.gif, {args.out}/step_*.png")
    return 0


def cmd_live(args: argparse.Namespace) -> int:
    """Run NudgeSeg on a live camera, instructing a person to make the moves."""
    from nudgeseg.cli_config import method_config_from_args
    from nudgeseg.eval.live import run_live
    from nudgeseg.robot.live import LiveRobot, StillnessConfig, load_camera_json

    setup = load_camera_json(args.camera_json)
    method = method_config_from_args(args)
    stillness = StillnessConfig(still_frames=args.still_frames)
    out = Path(args.out)
    k = setup.intrinsics
    # A new or empty folder: a live run cannot be redone, so nothing there is replaced.
    # Room for the run's files, its recording and an instruction picture a call (x2).
    _check_run_out(out, overwrite=False, pixels=2 * k.width * k.height, nudges=method.max_nudges)
    robot = LiveRobot(args.camera, setup, out, stillness=stillness, manual=args.manual)
    try:
        print(
            f"nudgeseg live: camera {args.camera}, flow {args.flow}, seed {args.seed}, "
            f"budget {method.max_nudges} nudges -> {args.out}",
            flush=True,
        )
        o = run_live(robot, out, flow=args.flow, config=method, seed=args.seed,
                     source={"camera": args.camera})  # fmt: skip
    finally:
        robot.close()
    print(
        f"done in {o.seconds:.1f} s: {o.result.n_nudges} nudges, "
        f"{o.summary(args.camera)['segments']} segments ({o.result.termination})"
    )
    print(f"pictures: {args.out}/final.png, {args.out}/run.gif; recording: {o.recording}")
    return 0


_SCENE_BYTES_PER_PIXEL = 40  # frames, labels, depth and flow .npy, contact sheet
_RUN_BYTES_PER_PIXEL = 12  # labels, final.png, run.gif, active_*.png (measured: ~8)
_STEP_BYTES_PER_PIXEL = 4  # one step_NN.png (1.7 MB at 800x600)
_SLACK_BYTES = 16_000_000

#: What ``nudgeseg run`` writes into its folder: ``--overwrite`` removes these, and only
#: these (a folder holding anything else is refused, so ``--out ~ --overwrite`` is safe).
RUN_OUTPUTS: tuple[str, ...] = (
    "labels.png", "gt_labels.png", "result.json", "steps.json", "active_uncertainty.png",
    "active_step.png", "final.png", "run.gif", "first.png", "step_*.png",
)  # fmt: skip


def _check_run_out(out: Path, *, overwrite: bool, pixels: int, nudges: int) -> list[Path]:
    """Check ``run``'s ``--out`` before any work; the files of an earlier ``run`` there
    that ``overwrite`` is to remove. Raises ValueError on a file, an unwritable folder,
    too little space, or a non-empty folder without ``overwrite``. Changes nothing."""
    import fnmatch

    from nudgeseg import io

    need = (_RUN_BYTES_PER_PIXEL + _STEP_BYTES_PER_PIXEL * nudges) * pixels + _SLACK_BYTES
    io.check_output_dir(out, need_bytes=need)
    if out.is_dir():
        present = sorted(p.name for p in out.iterdir())
        ours = [n for n in present if any(fnmatch.fnmatch(n, g) for g in RUN_OUTPUTS)]
        other = [n for n in present if n not in ours]
        if present and not overwrite:
            raise ValueError(
                f"--out {out} is not empty ({len(present)} entries, e.g. {present[0]}); "
                "give --overwrite to replace an earlier run there, or another folder"
            )
        if other:
            shown = ", ".join(other[:3]) + (", ..." if len(other) > 3 else "")
            raise ValueError(
                f"--out {out} holds files nudgeseg run did not write ({shown}); "
                "--overwrite replaces only an earlier run's files: choose another folder"
            )
        return [out / name for name in ours]
    return []


def _add_scene_parser(sub: Any) -> None:
    """The ``scene`` sub-command."""
    from nudgeseg.cli_config import bounded_float

    p = sub.add_parser("scene", help="build a simulated scene and write frames and ground truth")
    _add_scene_args(p)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--camera-move",
        nargs=3,
        default=(0.03, 0.0, 0.0),
        type=bounded_float("--camera-move", -1.0, 1.0),
        metavar=("DX", "DY", "DZ"),
        help="camera translation in its own frame, m",
    )
    p.set_defaults(func=cmd_scene)


def _add_calibrate_parser(sub: Any) -> None:
    """The ``calibrate`` sub-command."""
    from nudgeseg.cli_config import bounded_float, bounded_int

    p = sub.add_parser(
        "calibrate",
        help="intrinsics and table plane from images of a checkerboard on the table",
    )
    p.add_argument("images", nargs="+", help="grey or colour images of the board, one size")
    p.add_argument(
        "--board", required=True, help="inner corners COLSxROWS (a 10x7-square board: 9x6)"
    )
    p.add_argument(
        "--square-mm",
        required=True,
        type=bounded_float("--square-mm", 1.0, 500.0),
        help="side of a square, mm",
    )
    p.add_argument("--out", required=True, help="camera.json to write")
    p.add_argument(
        "--table-view",
        type=bounded_int("--table-view", 0, 10**6),
        default=None,
        help="index of the image whose board lies where the objects will be (default: last)",
    )
    p.add_argument(
        "--intrinsics-model",
        choices=("full", "simple"),
        default="full",
        help="full: fx, fy, cx, cy (3 images or more); simple: one focal length, principal "
        "point at the centre (1 image or more); distortion is zero in both",
    )
    p.add_argument(
        "--fix-intrinsics",
        metavar="FILE",
        default=None,
        help="use the intrinsics of this camera.json and fit only the table",
    )
    p.set_defaults(func=cmd_calibrate)


def _add_run_parsers(sub: Any) -> None:
    """The ``run`` and ``demo`` sub-commands."""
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
            help=(
                "flow backend: dis (default), learned (DIS refined by a network), pwc or "
                "oracle (ground truth)"
            ),
        )
        add_method_args(p, variants=True)
        if name == "run":
            p.add_argument("--out", required=True, help="output folder (new or empty)")
            p.add_argument(
                "--overwrite",
                action="store_true",
                help="replace an earlier run's files in --out (nothing else there is touched)",
            )
            p.add_argument(
                "--record",
                metavar="DIR",
                default=None,
                help="also write a recording of every frame and nudge into DIR (new or "
                "empty), which 'nudgeseg segment DIR' replays",
            )
        else:
            # The demo's own folder: a second demo replaces the first one's files.
            p.set_defaults(out="nudgeseg-demo", seed=3, overwrite=True)
        p.set_defaults(func=cmd_run)


def _add_segment_parser(sub: Any) -> None:
    """The ``segment`` sub-command (replay a recording)."""
    from nudgeseg.cli_config import MAX_SEED, add_method_args, bounded_int
    from nudgeseg.eval.segment import SEGMENT_FLOWS

    p = sub.add_parser(
        "segment", help="run NudgeSeg on a recording (nudgeseg run --record) by replaying it"
    )
    p.add_argument("recording", help="recording folder (format nudgeseg-recording, version 1)")
    p.add_argument("--out", required=True, help="output folder (new or empty)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an earlier run's files in --out (nothing else there is touched)",
    )
    p.add_argument(
        "--flow", default="dis", choices=SEGMENT_FLOWS, help="flow backend: dis, learned or pwc"
    )
    p.add_argument(
        "--seed",
        type=bounded_int("--seed", 0, MAX_SEED),
        default=None,
        help="seed of the method's random choices (default: the recorded run's, else 0)",
    )
    add_method_args(
        p, budget_help="nudge budget (default: the recorded run's, else the nudges recorded)",
        variants=True,
    )  # fmt: skip
    p.set_defaults(func=cmd_segment)


def _add_live_parser(sub: Any) -> None:
    """The ``live`` sub-command (a camera, a person nudging)."""
    from nudgeseg.cli_config import MAX_SEED, add_method_args, bounded_int
    from nudgeseg.eval.segment import SEGMENT_FLOWS

    p = sub.add_parser(
        "live", help="run NudgeSeg on a camera, with a person (or another robot) nudging"
    )
    p.add_argument(
        "--camera", required=True, metavar="SOURCE",
        help="what cv2.VideoCapture opens: a device index, a stream URL or an image-sequence "
        "pattern such as frames/%%06d.png",
    )  # fmt: skip
    p.add_argument(
        "--camera-json", required=True, metavar="FILE",
        help="intrinsics, table plane and first pose, as in a recording's camera.json",
    )  # fmt: skip
    p.add_argument("--out", required=True, help="output folder (new or empty)")
    p.add_argument(
        "--flow", default="dis", choices=SEGMENT_FLOWS, help="flow backend: dis, learned or pwc"
    )
    p.add_argument(
        "--seed",
        type=bounded_int("--seed", 0, MAX_SEED),
        default=0,
        help="seed of the method's random choices",
    )
    p.add_argument(
        "--still-frames", type=bounded_int("--still-frames", 0, 10_000), default=10,
        help="after motion, this many still frames end a wait; 0: no wait, every call takes "
        "the next frame (an image sequence whose frames are already at rest)",
    )  # fmt: skip
    p.add_argument(
        "--manual", action="store_true",
        help="wait for Enter after each instruction instead of watching for stillness",
    )  # fmt: skip
    add_method_args(p, variants=True)
    p.set_defaults(func=cmd_live)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    parser = argparse.ArgumentParser(
        prog="nudgeseg",
        description="Segment unseen objects by nudging them (NudgeSeg, ICRA 2020).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _add_scene_parser(sub)
    _add_calibrate_parser(sub)
    _add_run_parsers(sub)
    _add_segment_parser(sub)
    _add_live_parser(sub)
    from nudgeseg.eval.cli_eval import add_parsers as add_eval_parsers

    add_eval_parsers(sub)
    from nudgeseg.train.cli_flow import add_parsers as add_flow_parsers

    add_flow_parsers(sub)
    return parser


EXIT_OK = 0  # every requested piece of work is done
EXIT_FAILED = 1  # the work ran but some of it failed (trials, a disk that filled up, ...)
EXIT_BAD_INPUT = 2  # refused before any work: a bad option, folder, file or environment
EXIT_INTERRUPTED = 130  # Ctrl-C


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``nudgeseg`` console script; its exit status.

    0: all done; 1: some work failed (the summary says how much and where the errors
    are); 2: bad input, refused before any work; 130: interrupted.
    """
    from nudgeseg.sim.gl import set_aside_unknown_value

    # A MUJOCO_GL that ``import mujoco`` rejects must not break the commands that do not
    # render; those that do refuse it by name (nudgeseg.sim.gl.require_renderer).
    set_aside_unknown_value()
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a bad option (2, message printed)
        return exc.code if isinstance(exc.code, int) else EXIT_BAD_INPUT
    return run_command(args)


def run_command(args: argparse.Namespace) -> int:
    """Run the sub-command of parsed arguments; its exit status.

    Bad input (a ``ValueError``, a bad object folder, a faulty scene, a missing file, a
    renderer that does not work) is one line on stderr and status 2. An environment
    error during the work (a full or read-only disk, out of memory) is one line and
    status 1. Ctrl-C is status 130.
    """
    from nudgeseg.sim.objects import ObjectFolderError
    from nudgeseg.sim.world import SceneFault

    try:
        return int(args.func(args))
    except (ValueError, ObjectFolderError, SceneFault, FileNotFoundError) as exc:
        print(f"nudgeseg {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (OSError, MemoryError) as exc:
        what = "out of memory" if isinstance(exc, MemoryError) else _one_line(exc)
        print(f"nudgeseg {args.command}: failed: {type(exc).__name__}: {what}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"nudgeseg {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 400 else text[:397] + "..."


if __name__ == "__main__":
    sys.exit(main())
