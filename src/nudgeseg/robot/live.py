"""A person (or any robot not scripted against our API) as a :class:`Robot`, seen
through a camera.

:class:`LiveRobot` turns each call of the NudgeSeg loop into an instruction: a picture
written into a folder and a line printed (``move the camera by ...``; the current frame
with an arrow from where to push, in which direction and how far, in mm). It then waits
until the scene is still again after the motion (frame differencing on consecutive
frames: motion seen, then ``still_frames`` still frames), or for Enter with
``manual``, and hands the next frame back, converted to grey.

What a person does not report is taken as asked:

* after a camera move, the pose is the previous pose moved by the commanded
  translation and rotation (nobody measures where the camera went);
* after a nudge, the report says ``contact=True`` and ``pushed_m=distance_m`` (a person
  gives no contact feedback; they are told to push that far), with the tool's start and
  end where the push was asked to be on the table plane (zeros where the pixel does not
  see the table) and no tracking error.

The camera is anything :class:`cv2.VideoCapture` opens: a device index (``"0"``), a
stream URL, or an image-sequence pattern such as ``frames/%06d.png``. An image sequence
is read in order, one frame per read; with ``still_frames=0`` every call simply takes
the next frame, for a sequence whose frames are already at rest.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from nudgeseg import io, viz
from nudgeseg.geometry import CameraIntrinsics, TablePlane, pixel_to_table, project
from nudgeseg.robot.interface import Frame, NudgeReport

# The recording loader's parsing of camera.json, shared so that a recording's camera.json
# is a valid --camera-json and both refuse the same mistakes with the same words.
from nudgeseg.robot.recording import read_camera_json


class LiveCameraError(ValueError):
    """A camera or camera.json that cannot be used; the message names the problem."""


class CameraEnded(OSError):
    """The camera stopped delivering frames in the middle of a run."""


@dataclass(frozen=True)
class CameraSetup:
    """What ``--camera-json`` says about the camera before the first frame."""

    intrinsics: CameraIntrinsics
    table: TablePlane
    pose: NDArray[np.float64]  # (4, 4) camera-to-world of the first frame, m


def load_camera_json(path: str | Path) -> CameraSetup:
    """Read intrinsics, table plane and the first frame's pose from a ``camera.json``.

    The format is a recording's ``camera.json``: ``intrinsics`` (required), ``table``
    (default: ``z = 0``) and the first entry of ``frames`` for the pose; a top-level
    ``pose`` (4x4 camera-to-world) is read first where given, and without either the
    pose is the identity. Raises :class:`~nudgeseg.robot.recording.RecordingError` (a
    ``ValueError``) with one line naming the file and the problem.
    """
    cam = read_camera_json(path)
    if cam.pose is not None:
        pose = cam.pose
    elif cam.poses:
        pose = cam.poses[min(cam.poses)]
    else:
        pose = np.eye(4)
    return CameraSetup(cam.intrinsics, cam.table, pose)


@dataclass(frozen=True)
class StillnessConfig:
    """When the scene counts as still: frame differencing on consecutive frames."""

    still_frames: int = 10  # N: consecutive still frames that end a wait (0: no wait)
    diff_level: int = 12  # a pixel changed if its grey level moved by more than this
    moving_fraction: float = 0.002  # a frame moved if more than this fraction of pixels changed
    max_frames: int = 30 * 600  # give up after this many frames of waiting (10 min at 30 Hz)

    def __post_init__(self) -> None:
        if self.still_frames < 0:
            raise ValueError(f"--still-frames must be >= 0, got {self.still_frames}")
        if not 0.0 <= self.moving_fraction < 1.0:
            raise ValueError(f"moving_fraction must be in [0, 1), got {self.moving_fraction}")


def moved(a: NDArray[np.uint8], b: NDArray[np.uint8], config: StillnessConfig) -> bool:
    """Whether grey frame ``b`` differs from ``a`` by motion (not sensor noise)."""
    changed = np.abs(a.astype(np.int16) - b.astype(np.int16)) > config.diff_level
    return bool(changed.mean() > config.moving_fraction)


def _is_pattern(source: str) -> bool:
    return "%" in source


class Camera:
    """Grey uint8 frames from ``cv2.VideoCapture``; ``source`` is a device index, a
    stream URL or an image-sequence pattern (``frames/%06d.png``)."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.is_sequence = _is_pattern(source)
        self.count = 0  # frames read so far
        from cv2.utils import logging as cv_log

        level = cv_log.getLogLevel()
        cv_log.setLogLevel(cv_log.LOG_LEVEL_SILENT)  # its warnings would break the one line
        try:
            if source.isdigit():
                cap = cv2.VideoCapture(int(source))
            elif self.is_sequence:
                cap = cv2.VideoCapture(source, cv2.CAP_IMAGES)
            else:
                cap = cv2.VideoCapture(source)
            opened = cap.isOpened()
        finally:
            cv_log.setLogLevel(level)
        if not opened:
            if self.is_sequence:
                raise LiveCameraError(f"--camera {source}: no image file matches the pattern")
            raise LiveCameraError(f"--camera {source}: the camera or stream does not open")
        self._cap = cap

    def read(self) -> NDArray[np.uint8]:
        """The next frame, grey ``(H, W)`` uint8; :class:`CameraEnded` at the end."""
        ok, img = self._cap.read()
        if not ok or img is None:
            raise CameraEnded(
                f"--camera {self.source}: no frame after {self.count} frames "
                f"({'the sequence ended' if self.is_sequence else 'the stream stopped'})"
            )
        self.count += 1
        if img.ndim == 3:
            code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
            img = cv2.cvtColor(img, code)
        if img.dtype == np.uint16:  # 16-bit sources: keep the top byte
            img = np.right_shift(img, 8)
        return np.asarray(img, dtype=np.uint8)

    def close(self) -> None:
        """Release the capture."""
        self._cap.release()


class LiveRobot:
    """Implements :class:`~nudgeseg.robot.interface.Robot` with a person doing the moves.

    Parameters
    ----------
    camera : the :class:`Camera` (or its source string).
    setup : intrinsics, table plane and first pose (:func:`load_camera_json`).
    out : folder for the instruction pictures (``instruction.png``, the current one,
        and ``instruction_NN_CALL.png``, every one).
    stillness : when a wait ends.
    manual : wait for Enter (``prompt``) instead of watching for stillness.
    say : where instructions are printed.
    prompt : asks for Enter in ``manual`` mode (``input`` by default).

    The first frame is read at construction and checked against the intrinsics, so a
    camera of the wrong size is refused before anything is written.
    """

    def __init__(
        self,
        camera: Camera | str,
        setup: CameraSetup,
        out: str | Path,
        *,
        stillness: StillnessConfig | None = None,
        manual: bool = False,
        say: Callable[[str], None] = print,
        prompt: Callable[[str], str] = input,
    ) -> None:
        self.camera = camera if isinstance(camera, Camera) else Camera(camera)
        self.setup = setup
        self.out = Path(out)
        self.stillness = StillnessConfig() if stillness is None else stillness
        self.manual = manual
        self.say = say
        self.prompt = prompt
        try:
            first = self.camera.read()
        except CameraEnded:
            raise LiveCameraError(
                f"--camera {self.camera.source}: opens but delivers no frame"
            ) from None
        self._pending: NDArray[np.uint8] | None = self._checked(first)
        self._pose = np.asarray(setup.pose, dtype=np.float64).copy()
        self._last: Frame | None = None
        self._index = -1
        self._n_instructions = 0

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The intrinsics of ``--camera-json``."""
        return self.setup.intrinsics

    def _checked(self, img: NDArray[np.uint8]) -> NDArray[np.uint8]:
        k = self.setup.intrinsics
        if img.shape != (k.height, k.width):
            raise LiveCameraError(
                f"--camera {self.camera.source}: frame {self.camera.count - 1} is "
                f"{img.shape[1]}x{img.shape[0]} but the intrinsics of --camera-json are "
                f"{k.width}x{k.height}"
            )
        return img

    def _read(self) -> NDArray[np.uint8]:
        if self._pending is not None:
            img, self._pending = self._pending, None
            return img
        return self._checked(self.camera.read())

    def _wait(self, *, expect_motion: bool) -> NDArray[np.uint8]:
        """The frame that ends the wait: with ``expect_motion``, motion seen and then
        ``still_frames`` still frames; without, ``still_frames`` still frames."""
        cfg = self.stillness
        if self.manual:
            self.prompt("press Enter when done (and everything is at rest) ")
            return self._read()
        prev = self._read()
        if cfg.still_frames == 0:
            return prev
        seen = not expect_motion
        still = 0
        for _ in range(cfg.max_frames):
            img = self._read()
            if moved(prev, img, cfg):
                seen, still = True, 0
            elif seen:
                still += 1
                if still >= cfg.still_frames:
                    return img
            prev = img
        raise CameraEnded(
            f"--camera {self.camera.source}: no still scene after {cfg.max_frames} frames of "
            "waiting"
        )

    def _instruct(self, call: str, picture: NDArray[np.uint8], text: str) -> None:
        name = f"instruction_{self._n_instructions:02d}_{call}.png"
        self._n_instructions += 1
        io.write_png(self.out / name, picture)
        io.write_png(self.out / "instruction.png", picture)
        self.say(f"[{call}] {text} (picture: {self.out / name})")

    def _take(self, *, expect_motion: bool, pose: NDArray[np.float64]) -> Frame:
        image = self._wait(expect_motion=expect_motion)
        self._index += 1
        self._pose = pose
        frame = Frame(image, self.setup.intrinsics, pose.copy(), self._index, self.setup.table)
        self._last = frame
        return frame

    def _blank(self) -> NDArray[np.uint8]:
        k = self.setup.intrinsics
        return np.zeros((k.height, k.width), np.uint8) if self._last is None else self._last.image

    def observe(self) -> Frame:
        """Ask for the scene to be left alone, and take a frame at rest."""
        self._instruct(
            "observe",
            viz.overlay(self._blank(), text="hold still: taking a frame"),
            "keep the camera at its pose and the scene untouched; taking a frame",
        )
        return self._take(expect_motion=False, pose=self._pose)

    def move_camera(
        self,
        translation: NDArray[np.float64],
        rotation: NDArray[np.float64] | None = None,
    ) -> Frame:
        """Ask for the camera to be moved by ``translation`` (3,) m in its own frame
        (x right, y down, z forward) and ``rotation``; the new frame's pose is the
        previous pose moved by exactly that."""
        t = np.asarray(translation, dtype=np.float64).reshape(3)
        r = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        mm = ", ".join(f"{a} {1000 * v:+.0f} mm" for a, v in zip("xyz", t, strict=True))
        turn = "" if np.allclose(r, np.eye(3)) else " and rotate it as asked (see result)"
        text = f"move the camera by {mm} in the camera's frame (x right, y down){turn}"
        k = self.setup.intrinsics
        centre = np.array([k.cx, k.cy])
        arrow = (centre, t[:2]) if np.linalg.norm(t[:2]) > 0 else None
        self._instruct(
            "move_camera",
            viz.overlay(self._blank(), arrow=arrow, text=f"move camera: {mm}"),
            text,
        )
        step = np.eye(4)
        step[:3, :3] = r
        step[:3, 3] = t
        return self._take(expect_motion=True, pose=self._pose @ step)

    def _push_on_table(
        self,
        point: NDArray[np.float64],
        direction: NDArray[np.float64],
        distance_m: float,
        support_height_m: float = 0.0,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """Start and end of the push on the table, or on the plane ``support_height_m``
        above it (world, m), and its length in pixels."""
        k, table = self.setup.intrinsics, self.setup.table.above(support_height_m)
        unit = direction / max(float(np.linalg.norm(direction)), 1e-12)
        try:
            a, b = pixel_to_table(np.stack([point, point + 10.0 * unit]), k, self._pose, table)
        except ValueError:  # the pixel does not see the table: draw 60 px, report zeros
            return np.zeros(3), np.zeros(3), 60.0
        w = (b - a) / np.linalg.norm(b - a)
        end = a + distance_m * w
        uv, _ = project(end[None], k, self._pose)
        return a, end, float(np.linalg.norm(uv[0] - point))

    def nudge(
        self,
        point_px: NDArray[np.float64],
        direction_px: NDArray[np.float64],
        distance_m: float,
        *,
        support_height_m: float = 0.0,
    ) -> NudgeReport:
        """Ask for a push from ``point_px`` along ``direction_px`` by ``distance_m`` (from
        the surface ``support_height_m`` above the table, where that is not 0), wait
        until the hand has left and the scene is still, and report the push as asked."""
        p = np.asarray(point_px, dtype=np.float64).reshape(2)
        d = np.asarray(direction_px, dtype=np.float64).reshape(2)
        start, end, length_px = self._push_on_table(
            p, d, float(distance_m), float(support_height_m)
        )
        unit = d / max(float(np.linalg.norm(d)), 1e-12)
        mm = 1000.0 * float(distance_m)
        on = (
            f" on the surface {1000.0 * support_height_m:.0f} mm above the table (push what "
            "stands on it, not the surface)"
            if support_height_m
            else ""
        )
        text = (
            f"push from pixel ({p[0]:.0f}, {p[1]:.0f}){on} towards image direction "
            f"({unit[0]:+.2f}, {unit[1]:+.2f}) by {mm:.0f} mm, then take the hand out of view"
        )
        picture = viz.overlay(
            self._blank(), arrow=(p, d), arrow_length_px=max(length_px, 15.0),
            text=f"push {mm:.0f} mm along the arrow",
        )  # fmt: skip
        self._instruct("nudge", picture, text)
        frame = self._take(expect_motion=True, pose=self._pose)
        return NudgeReport(frame, start, end, True, 0.0, float(distance_m))

    def close(self) -> None:
        """Release the camera."""
        self.camera.close()
