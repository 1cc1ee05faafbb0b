"""A conformance check of :class:`~nudgeseg.robot.interface.Robot` implementations.

Like Gymnasium's environment checker: :func:`check_robot` drives a robot through the
calls the NudgeSeg loop makes (observe, one camera move, one nudge) and says in plain
words what breaks the protocol, so an adapter for a real robot can be tried before the
method runs on it. The robot is moved and nudges once: run it on a scene that may be
disturbed (or on a fresh replay).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from nudgeseg.geometry import CameraIntrinsics
from nudgeseg.robot.interface import Frame, NudgeReport

CAMERA_MOVE_M = (0.02, 0.0, 0.0)  # the test camera move, camera frame, metres
NUDGE_DISTANCE_M = 0.01  # the test nudge's length, metres


class RobotCheckError(ValueError):
    """A robot failed :func:`check_robot`; ``problems`` lists every violation."""

    def __init__(self, problems: list[str]) -> None:
        self.problems = list(problems)
        super().__init__(
            f"the robot breaks the Robot protocol in {len(problems)} ways: " + "; ".join(problems)
        )


def _check_intrinsics(k: Any, where: str) -> list[str]:
    if not isinstance(k, CameraIntrinsics):
        return [f"{where}: intrinsics are a {type(k).__name__}, not a CameraIntrinsics"]
    out = []
    if k.width <= 0 or k.height <= 0:
        out.append(f"{where}: intrinsics image size {k.width}x{k.height} is not positive")
    if not (np.isfinite(k.fx) and np.isfinite(k.fy) and k.fx > 0 and k.fy > 0):
        out.append(f"{where}: focal lengths fx={k.fx}, fy={k.fy} must be positive")
    if not (-0.5 <= k.cx <= k.width - 0.5 and -0.5 <= k.cy <= k.height - 0.5):
        out.append(
            f"{where}: principal point ({k.cx}, {k.cy}) lies outside the {k.width}x{k.height} image"
        )
    return out


def _check_frame(frame: Any, where: str, intrinsics: Any) -> list[str]:
    """Problems of one frame; an empty list for a good one."""
    if frame is None:
        return [f"{where} returned None, not a Frame"]
    out = [] if isinstance(frame, Frame) else [f"{where} returned a {type(frame).__name__}"]
    img = getattr(frame, "image", None)
    if not isinstance(img, np.ndarray):
        out.append(f"{where}: the frame's image is a {type(img).__name__}, not a numpy array")
    else:
        if img.dtype != np.uint8:
            out.append(f"{where}: the frame's image is {img.dtype}, not uint8 grey levels")
        if img.ndim != 2:
            out.append(f"{where}: the frame's image has shape {img.shape}, not (H, W) grey")
    k = getattr(frame, "intrinsics", None)
    out += _check_intrinsics(k, where)
    if isinstance(img, np.ndarray) and isinstance(k, CameraIntrinsics):
        if img.shape[:2] != (k.height, k.width):
            out.append(
                f"{where}: the image is {img.shape[1]}x{img.shape[0]} but the intrinsics say "
                f"{k.width}x{k.height}"
            )
    if isinstance(k, CameraIntrinsics) and isinstance(intrinsics, CameraIntrinsics):
        if k != intrinsics:
            out.append(f"{where}: the frame's intrinsics differ from robot.intrinsics")
    out += _check_pose(getattr(frame, "pose", None), where)
    index = getattr(frame, "index", None)
    if not isinstance(index, int | np.integer):
        out.append(f"{where}: the frame's index is {index!r}, not an integer")
    return out


def _check_pose(pose: Any, where: str) -> list[str]:
    try:
        p = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError):
        return [f"{where}: the pose is not numeric"]
    if p.shape != (4, 4):
        return [f"{where}: the pose has shape {p.shape}, not (4, 4)"]
    if not np.all(np.isfinite(p)):
        return [f"{where}: the pose has non-finite entries"]
    out = []
    r = p[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        out.append(f"{where}: the pose's rotation is not a rotation (orthonormal, det +1)")
    if not np.allclose(p[3], [0.0, 0.0, 0.0, 1.0]):
        out.append(f"{where}: the pose's last row is {p[3].tolist()}, not [0, 0, 0, 1]")
    return out


def _index(frame: Any) -> int | None:
    i = getattr(frame, "index", None)
    return int(i) if isinstance(i, int | np.integer) else None


def _check_report(report: Any, previous: Any) -> list[str]:
    where = "nudge()"
    if not isinstance(report, NudgeReport):
        return [f"{where} returned a {type(report).__name__}, not a NudgeReport"]
    out = _check_frame(report.frame, f"{where}'s frame", previous.intrinsics)
    for name in ("start_world", "end_world"):
        v = np.asarray(getattr(report, name), dtype=np.float64)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            out.append(f"{where}: {name} must be a finite (3,) point in metres, got {v.tolist()}")
    if not isinstance(report.contact, bool | np.bool_):
        out.append(f"{where}: contact is a {type(report.contact).__name__}, not a bool")
    for name in ("tracking_error_m", "pushed_m"):
        v = getattr(report, name)
        if not isinstance(v, int | float | np.floating) or not np.isfinite(v) or v < 0:
            out.append(f"{where}: {name} must be a finite number >= 0, got {v!r}")
    return out


def _after(frame: Any, previous: Any, where: str) -> list[str]:
    """Frame-to-frame rules: the index increases."""
    i, j = _index(previous), _index(frame)
    if i is not None and j is not None and j <= i:
        return [f"{where}: frame index {j} does not increase (the previous frame was {i})"]
    return []


def check_robot(robot: Any, *, raise_errors: bool = False) -> list[str]:
    """Drive ``robot`` through observe, a camera move and a nudge; what breaks the protocol.

    Parameters
    ----------
    robot : the implementation to check (anything claiming to be a
        :class:`~nudgeseg.robot.interface.Robot`). It is moved by
        :data:`CAMERA_MOVE_M` and nudges once, from the image centre to the right,
        :data:`NUDGE_DISTANCE_M` metres.
    raise_errors : raise :class:`RobotCheckError` listing every problem instead of
        returning them.

    Returns
    -------
    One plain sentence per problem; empty when the robot conforms. Checked: frames are
    ``(H, W)`` uint8 with intrinsics of that size (and equal to ``robot.intrinsics``),
    poses are finite ``(4, 4)`` rigid transforms, frame indices increase, the camera
    move changes the view (image or pose), and a nudge returns a :class:`NudgeReport`
    with a good frame, finite ``(3,)`` tool positions, a bool contact and non-negative
    distances. An exception raised by a call is a problem, and stops the calls after it.
    """
    problems: list[str] = []

    def done() -> list[str]:
        if problems and raise_errors:
            raise RobotCheckError(problems)
        return problems

    for name in ("intrinsics", "observe", "move_camera", "nudge"):
        if not hasattr(robot, name):
            problems.append(f"the robot has no {name}")
    if problems:
        return done()
    k = robot.intrinsics
    problems += _check_intrinsics(k, "robot.intrinsics")

    def call(what: str, fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - any failure is a finding here
            problems.append(f"{what} raised {type(exc).__name__}: {exc}")
            return None

    f0 = call("observe()", robot.observe)
    if f0 is None:
        if not any(p.startswith("observe() raised") for p in problems):
            problems.append("observe() returned None, not a Frame")
        return done()
    problems += _check_frame(f0, "observe()", k)
    f1 = call("move_camera()", robot.move_camera, np.array(CAMERA_MOVE_M, dtype=np.float64))
    if f1 is None:
        if not any(p.startswith("move_camera() raised") for p in problems):
            problems.append("move_camera() returned None, not a Frame")
        return done()
    problems += _check_frame(f1, "move_camera()", k)
    problems += _after(f1, f0, "move_camera()")
    try:
        same_image = np.array_equal(np.asarray(f0.image), np.asarray(f1.image))
        same_pose = np.array_equal(np.asarray(f0.pose), np.asarray(f1.pose))
    except AttributeError:
        same_image = same_pose = False
    if same_image and same_pose:
        problems.append(
            "move_camera(): the view did not change (same image and same pose as before the "
            "move); the active step needs the parallax of a real move"
        )
    centre = np.array([(k.width - 1) / 2.0, (k.height - 1) / 2.0]) if k else np.zeros(2)
    report = call("nudge()", robot.nudge, centre, np.array([1.0, 0.0]), float(NUDGE_DISTANCE_M))
    if report is None and not any(p.startswith("nudge() raised") for p in problems):
        problems.append("nudge() returned None, not a NudgeReport")
    elif report is not None:
        problems += _check_report(report, f1)
        if isinstance(report, NudgeReport):
            problems += _after(report.frame, f1, "nudge()")
    return done()
