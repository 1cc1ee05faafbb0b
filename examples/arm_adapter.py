"""A NudgeSeg `Robot` for a real arm with a camera on its wrist, in about 50 lines.

Your SDK supplies three things: ``grab()`` returns the camera's grey (H, W) uint8 image;
``move_camera(t)`` moves the wrist camera by ``t`` (3,) metres in the camera's own frame
(OpenCV axes: x right, y down, z forward) and returns when the arm is at rest;
``push(start, end)`` drives the tool tip from ``start`` to ``end`` (world metres, on the
table plane) and returns ``(contact, pushed_m)``, from the arm's force or position error.
``camera.json`` comes from ``nudgeseg calibrate``. Test the adapter with
``nudgeseg.robot.check_robot(ArmAdapter(...))``, which must return ``[]``.
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import numpy as np
from numpy.typing import NDArray

from nudgeseg.geometry import CameraIntrinsics, image_direction_to_table, pixel_to_table
from nudgeseg.robot.interface import Frame, NudgeReport
from nudgeseg.robot.recording import read_camera_json


class ArmAdapter:
    """The `Robot` protocol on top of an arm SDK (``grab``, ``move_camera``, ``push``)."""

    def __init__(self, sdk, camera_json: str) -> None:  # noqa: ANN001
        self.sdk = sdk
        cam = read_camera_json(camera_json)
        self._intrinsics, self.table = cam.intrinsics, cam.table
        self.pose = np.asarray(cam.poses[min(cam.poses)], dtype=np.float64)
        self.index = -1

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    def observe(self) -> Frame:
        self.index += 1
        return Frame(self.sdk.grab(), self._intrinsics, self.pose.copy(), self.index, self.table)

    def move_camera(
        self, translation: NDArray[np.float64], rotation: NDArray[np.float64] | None = None
    ) -> Frame:
        step = np.eye(4)
        step[:3, 3] = translation
        if rotation is not None:
            step[:3, :3] = rotation
        self.sdk.move_camera(np.asarray(translation, dtype=np.float64))
        self.pose = self.pose @ step  # the camera moved in its own frame
        return self.observe()

    def nudge(
        self, point_px: NDArray[np.float64], direction_px: NDArray[np.float64], distance_m: float
    ) -> NudgeReport:
        k, pose, table = self._intrinsics, self.pose, self.table
        start = pixel_to_table(np.asarray(point_px)[None], k, pose, table)[0]
        d = image_direction_to_table(point_px, direction_px, k, pose, table)
        end = start + distance_m * d
        contact, pushed_m = self.sdk.push(start, end)
        return NudgeReport(self.observe(), start, end, bool(contact), 0.0, float(pushed_m))
