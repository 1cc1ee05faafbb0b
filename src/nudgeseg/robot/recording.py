"""Recordings: everything a :class:`~nudgeseg.robot.interface.Robot` did, in a folder.

A recording is what lets NudgeSeg run off the simulator: a simulated or real robot is
wrapped in :class:`RecordingRobot`, and :class:`~nudgeseg.robot.replay.ReplayRobot`
plays the folder back later. Format ``nudgeseg-recording``, version 1::

    recording.json   {"format": "nudgeseg-recording", "version": 1, "frames": N,
                      "nudges": M, "labels": bool, "source": {...}}
    camera.json      {"intrinsics": {width, height, fx, fy, cx, cy}, "table": {normal,
                      offset}, "convention": ..., "frames": [{"index", "taken_by",
                      "pose" (4x4 camera-to-world), and for a camera move "translation"
                      (3,) and "rotation" (3x3), camera frame}]}
    nudges.jsonl     one JSON object per nudge: "step", "before", "after" (frame
                      indices), "point_px", "direction_px", "distance_m", "contact",
                      "start_world", "end_world", "tracking_error_m", "pushed_m", and
                      "support_height_m" for a push asked to start on top of a box
    frames/000000.png  grey uint8 frame, named by its index (6 digits)
    labels/000000.png  uint16 ground-truth labels of that frame, where known

Files are written atomically as the robot goes, so a recording cut short by a crash is
still a readable recording of the frames up to it.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from nudgeseg import io
from nudgeseg.geometry import CameraIntrinsics, TablePlane
from nudgeseg.robot.interface import Frame, NudgeReport, Robot

FORMAT = "nudgeseg-recording"  # the value of recording.json's "format"
VERSION = 1  # the format version this code writes and reads
TAKEN_BY = ("observe", "move_camera", "nudge")  # the Robot call that took a frame
CONVENTION = "pose = camera-to-world, OpenCV axes (x right, y down, z forward), metres"


class RecordingError(ValueError):
    """A recording folder that cannot be read; the message names the file and the problem."""


@dataclass(frozen=True)
class RecordedFrame:
    """One frame of a recording and the call that took it."""

    frame: Frame
    taken_by: str  # one of TAKEN_BY
    translation: NDArray[np.float64] | None = None  # (3,) camera move, camera frame, m
    rotation: NDArray[np.float64] | None = None  # (3, 3) camera move, camera frame


@dataclass(frozen=True)
class RecordedNudge:
    """One nudge of a recording: what was asked and what the robot reported."""

    step: int  # 0, 1, ... in the order made
    before: int  # index of the frame the nudge was decided in
    after: int  # index of the frame taken after it
    point_px: NDArray[np.float64]  # (2,) (u, v) start of the push, pixels
    direction_px: NDArray[np.float64]  # (2,) push direction in the image
    distance_m: float  # asked push length, metres
    contact: bool
    start_world: NDArray[np.float64]  # (3,) m
    end_world: NDArray[np.float64]  # (3,) m
    tracking_error_m: float
    pushed_m: float


@dataclass(frozen=True)
class Recording:
    """A recording read by :func:`load_recording`: frames in the order taken."""

    path: Path
    intrinsics: CameraIntrinsics
    table: TablePlane
    frames: tuple[RecordedFrame, ...]
    nudges: tuple[RecordedNudge, ...]
    labels: dict[int, NDArray[np.uint16]] = field(default_factory=dict)  # by frame index
    source: dict[str, Any] = field(default_factory=dict)  # who made it (free-form)

    def frame(self, index: int) -> RecordedFrame:
        """The recorded frame with index ``index``."""
        for f in self.frames:
            if f.frame.index == index:
                return f
        raise KeyError(f"no frame {index} in the recording {self.path}")


def camera_json(
    intrinsics: CameraIntrinsics,
    table: TablePlane,
    frames: list[dict[str, Any]],
    **extra: Any,
) -> dict[str, Any]:
    """The content of a ``camera.json`` (the one format, written by recordings and by
    ``nudgeseg calibrate``): intrinsics, the table plane in the world, the pose
    convention, the frame entries (``index``, ``taken_by``, ``pose``, ...) and any
    ``extra`` top-level keys, which readers ignore."""
    return {
        "intrinsics": intrinsics.to_dict(),
        "table": {"normal": list(table.normal), "offset": table.offset},
        "convention": CONVENTION,
        "frames": frames,
        **extra,
    }


def _nudge_json(step: int, before: int, report: NudgeReport, asked: dict[str, Any]) -> str:
    rec = {
        "step": step,
        "before": before,
        "after": report.frame.index,
        **asked,
        "contact": bool(report.contact),
        "start_world": np.asarray(report.start_world, dtype=np.float64).reshape(3),
        "end_world": np.asarray(report.end_world, dtype=np.float64).reshape(3),
        "tracking_error_m": float(report.tracking_error_m),
        "pushed_m": float(report.pushed_m),
    }
    return json.dumps(io.to_jsonable(rec))


class RecordingRobot:
    """Wraps any :class:`Robot` and records every frame and nudge it makes into ``out``.

    Parameters
    ----------
    robot : the robot to drive (and record).
    out : the recording folder; created, and must be empty or new.
    labels_of : ground-truth labels ``(H, W)`` uint16 of a frame index, where known (a
        simulator's :meth:`~nudgeseg.robot.sim_robot.SimOracle.labels`); evaluation only.
    source : free-form JSON-friendly description of where the frames came from.
    """

    def __init__(
        self,
        robot: Robot,
        out: str | Path,
        *,
        labels_of: Callable[[int], NDArray[np.uint16]] | None = None,
        source: dict[str, Any] | None = None,
    ) -> None:
        self.robot = robot
        self.out = Path(out)
        if self.out.is_dir() and any(self.out.iterdir()):
            raise ValueError(f"recording folder {self.out} is not empty; choose a new one")
        io.ensure_dir(self.out / "frames")
        if labels_of is not None:
            io.ensure_dir(self.out / "labels")
        self.labels_of = labels_of
        self.source = dict(source or {})
        self._frames: list[dict[str, Any]] = []
        self._nudge_lines: list[str] = []
        self._last: Frame | None = None
        self._table: TablePlane | None = None
        self._write_meta()

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The wrapped robot's intrinsics."""
        return self.robot.intrinsics

    def _write_meta(self) -> None:
        io.write_json(
            self.out / "camera.json",
            camera_json(self.robot.intrinsics, self._table or TablePlane(), self._frames),
        )
        io.write_json(
            self.out / "recording.json",
            {
                "format": FORMAT,
                "version": VERSION,
                "frames": len(self._frames),
                "nudges": len(self._nudge_lines),
                "labels": self.labels_of is not None,
                "source": self.source,
            },
        )

    def _keep(self, frame: Frame, taken_by: str, **extra: Any) -> Frame:
        name = f"{frame.index:06d}.png"
        io.write_png(self.out / "frames" / name, frame.image)
        if self.labels_of is not None:
            io.write_png(self.out / "labels" / name, self.labels_of(frame.index))
        self._table = frame.table
        self._frames.append(
            io.to_jsonable({"index": frame.index, "taken_by": taken_by, "pose": frame.pose})
            | io.to_jsonable(extra)
        )
        self._last = frame
        self._write_meta()
        return frame

    def observe(self) -> Frame:
        """The wrapped robot's frame, recorded."""
        return self._keep(self.robot.observe(), "observe")

    def move_camera(
        self,
        translation: NDArray[np.float64],
        rotation: NDArray[np.float64] | None = None,
    ) -> Frame:
        """The wrapped robot's camera move, recorded with the move asked for."""
        frame = self.robot.move_camera(translation, rotation)
        r = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        t = np.asarray(translation, dtype=np.float64).reshape(3)
        return self._keep(frame, "move_camera", translation=t, rotation=r)

    def nudge(
        self,
        point_px: NDArray[np.float64],
        direction_px: NDArray[np.float64],
        distance_m: float,
        *,
        support_height_m: float = 0.0,
    ) -> NudgeReport:
        """The wrapped robot's nudge, recorded with the nudge asked for and its report."""
        before = -1 if self._last is None else self._last.index
        if support_height_m:
            report = self.robot.nudge(
                point_px, direction_px, distance_m, support_height_m=support_height_m
            )
        else:
            report = self.robot.nudge(point_px, direction_px, distance_m)
        asked = {
            "point_px": np.asarray(point_px, dtype=np.float64).reshape(2),
            "direction_px": np.asarray(direction_px, dtype=np.float64).reshape(2),
            "distance_m": float(distance_m),
        }
        if support_height_m:
            asked["support_height_m"] = float(support_height_m)
        self._nudge_lines.append(_nudge_json(len(self._nudge_lines), before, report, asked))
        io.atomic_write_bytes(
            self.out / "nudges.jsonl", ("\n".join(self._nudge_lines) + "\n").encode()
        )
        self._keep(report.frame, "nudge")
        return report


# ---------------------------------------------------------------------- reading


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise RecordingError(f"{path}: not found (is {path.parent} a nudgeseg recording?)")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{path}: not readable JSON ({exc})") from None


def _array(path: Path, where: str, value: Any, shape: tuple[int, ...]) -> NDArray[np.float64]:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise RecordingError(f"{path}: {where} must be a finite array of shape {shape}")
    return a


def _field(path: Path, where: str, obj: dict[str, Any], key: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise RecordingError(f"{path}: {where + ' has ' if where else ''}no {key!r}")
    return obj[key]


def _intrinsics(path: Path, cam: dict[str, Any]) -> CameraIntrinsics:
    d = _field(path, "", cam, "intrinsics")
    try:
        k = CameraIntrinsics(
            int(d["width"]), int(d["height"]),
            float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
        )  # fmt: skip
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordingError(
            f"{path}: intrinsics need width, height, fx, fy, cx, cy ({type(exc).__name__}: {exc})"
        ) from None
    if k.width <= 0 or k.height <= 0 or k.fx <= 0 or k.fy <= 0:
        raise RecordingError(f"{path}: intrinsics must have positive size and focal lengths")
    return k


def _table(path: Path, cam: dict[str, Any]) -> TablePlane:
    d = cam.get("table")
    if d is None:
        return TablePlane()
    n = _array(path, "table normal", _field(path, "table", d, "normal"), (3,))
    off = _array(path, "table offset", _field(path, "table", d, "offset"), ())
    return TablePlane((float(n[0]), float(n[1]), float(n[2])), float(off))


def _frames(
    root: Path, cam: dict[str, Any], k: CameraIntrinsics, table: TablePlane
) -> list[RecordedFrame]:
    path = root / "camera.json"
    entries = _field(path, "", cam, "frames")
    if not isinstance(entries, list) or not entries:
        raise RecordingError(f"{path}: 'frames' must be a non-empty list")
    out: list[RecordedFrame] = []
    last = -1
    for n, e in enumerate(entries):
        where = f"frames[{n}]"
        index = _field(path, where, e, "index")
        if not isinstance(index, int) or index <= last:
            raise RecordingError(f"{path}: {where} index {index!r} does not increase")
        last = index
        taken_by = _field(path, where, e, "taken_by")
        if taken_by not in TAKEN_BY:
            raise RecordingError(f"{path}: {where} taken_by {taken_by!r} is not one of {TAKEN_BY}")
        pose = _array(path, f"{where} pose", _field(path, where, e, "pose"), (4, 4))
        img_path = root / "frames" / f"{index:06d}.png"
        if not img_path.is_file():
            raise RecordingError(f"{img_path}: missing (camera.json lists frame {index})")
        image = io.read_image(img_path)
        if image.shape != (k.height, k.width):
            raise RecordingError(
                f"{img_path}: frame is {image.shape[1]}x{image.shape[0]} but the intrinsics "
                f"(and the other frames) are {k.width}x{k.height}"
            )
        move: dict[str, NDArray[np.float64]] = {}
        if taken_by == "move_camera":
            move["translation"] = _array(path, f"{where} translation", e.get("translation"), (3,))
            move["rotation"] = _array(path, f"{where} rotation", e.get("rotation"), (3, 3))
        out.append(RecordedFrame(Frame(image, k, pose, index, table), taken_by, **move))
    return out


def _nudges(root: Path, indices: set[int]) -> list[RecordedNudge]:
    path = root / "nudges.jsonl"
    if not path.is_file():
        return []
    out: list[RecordedNudge] = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        where = f"line {n}"
        try:
            d = json.loads(line)
        except json.JSONDecodeError as exc:
            raise RecordingError(f"{path}: {where} is not JSON ({exc})") from None
        for key in ("before", "after"):
            i = _field(path, where, d, key)
            if i not in indices:
                raise RecordingError(
                    f"{path}: {where} names frame {i!r} as {key!r}, which is not in the recording"
                )
        try:
            out.append(
                RecordedNudge(
                    step=int(d.get("step", len(out))),
                    before=int(d["before"]),
                    after=int(d["after"]),
                    point_px=_array(path, f"{where} point_px", d.get("point_px"), (2,)),
                    direction_px=_array(path, f"{where} direction_px", d.get("direction_px"), (2,)),
                    distance_m=float(d["distance_m"]),
                    contact=bool(d["contact"]),
                    start_world=_array(path, f"{where} start_world", d.get("start_world"), (3,)),
                    end_world=_array(path, f"{where} end_world", d.get("end_world"), (3,)),
                    tracking_error_m=float(d.get("tracking_error_m", 0.0)),
                    pushed_m=float(d.get("pushed_m", 0.0)),
                )
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, RecordingError):
                raise
            raise RecordingError(f"{path}: {where} lacks or mangles {exc}") from None
    return out


def _labels(root: Path, frames: list[RecordedFrame]) -> dict[int, NDArray[np.uint16]]:
    out: dict[int, NDArray[np.uint16]] = {}
    for f in frames:
        p = root / "labels" / f"{f.frame.index:06d}.png"
        if not p.is_file():
            continue
        lab = io.read_labels(p)
        if lab.shape != f.frame.image.shape:
            raise RecordingError(
                f"{p}: labels are {lab.shape[1]}x{lab.shape[0]} but the frame is "
                f"{f.frame.image.shape[1]}x{f.frame.image.shape[0]}"
            )
        out[f.frame.index] = lab
    return out


@dataclass(frozen=True)
class CameraFile:
    """A ``camera.json`` read on its own by :func:`read_camera_json`."""

    intrinsics: CameraIntrinsics
    table: TablePlane  # in the world; z = 0 when absent
    poses: dict[int, NDArray[np.float64]]  # (4, 4) camera-to-world by frame index
    pose: NDArray[np.float64] | None = None  # (4, 4) a top-level "pose", where given


def read_camera_json(path: str | Path) -> CameraFile:
    """Read the intrinsics, table and frame poses of a ``camera.json`` (of a recording,
    of ``nudgeseg calibrate``, or of ``nudgeseg scene``, whose file has intrinsics only).

    Raises :class:`RecordingError` naming the file and the problem.
    """
    p = Path(path)
    cam = _read_json(p)
    if not isinstance(cam, dict):
        raise RecordingError(f"{p}: must be a JSON object")
    k = _intrinsics(p, cam)
    table = _table(p, cam)
    poses: dict[int, NDArray[np.float64]] = {}
    entries = cam.get("frames", [])
    if not isinstance(entries, list):
        raise RecordingError(f"{p}: 'frames' must be a list")
    for n, e in enumerate(entries):
        index = _field(p, f"frames[{n}]", e, "index")
        if not isinstance(index, int):
            raise RecordingError(f"{p}: frames[{n}] index {index!r} is not an integer")
        poses[index] = _array(p, f"frames[{n}] pose", _field(p, f"frames[{n}]", e, "pose"), (4, 4))
    pose = _array(p, "pose", cam["pose"], (4, 4)) if "pose" in cam else None
    return CameraFile(k, table, poses, pose)


def load_recording(path: str | Path) -> Recording:
    """Read and check a recording folder.

    Raises
    ------
    RecordingError
        A ``ValueError`` whose one-line message names the file and the problem: no such
        folder, a wrong format or version, camera.json without intrinsics, a missing or
        differently sized frame, a nudge naming a frame that is not there.
    """
    root = Path(path)
    if not root.is_dir():
        raise RecordingError(f"{root}: no such recording folder")
    meta_path = root / "recording.json"
    meta = _read_json(meta_path)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise RecordingError(f"{meta_path}: format is {got!r}, not {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise RecordingError(
            f"{meta_path}: version {meta.get('version')!r} is not supported (this nudgeseg "
            f"reads version {VERSION})"
        )
    cam = _read_json(root / "camera.json")
    if not isinstance(cam, dict):
        raise RecordingError(f"{root / 'camera.json'}: must be a JSON object")
    k = _intrinsics(root / "camera.json", cam)
    table = _table(root / "camera.json", cam)
    frames = _frames(root, cam, k, table)
    nudges = _nudges(root, {f.frame.index for f in frames})
    source = meta.get("source")
    return Recording(
        root,
        k,
        table,
        tuple(frames),
        tuple(nudges),
        _labels(root, frames),
        source if isinstance(source, dict) else {},
    )
