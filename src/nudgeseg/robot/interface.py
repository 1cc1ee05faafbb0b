"""The one robot interface that the NudgeSeg loop drives.

A simulated robot, a real robot and a recorded camera sequence all implement
:class:`Robot`. Observations carry no ground truth: ground truth lives behind the
separate :class:`Oracle` accessor, which only evaluation code and oracle method
variants (named as such) are handed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from nudgeseg.geometry import CameraIntrinsics, TablePlane


@dataclass(frozen=True)
class Frame:
    """One monochrome camera frame as a robot delivers it.

    ``image`` is ``(H, W)`` uint8 grey levels; ``pose`` the ``(4, 4)`` camera-to-world
    transform (OpenCV axes, metres) the robot believes it had; ``index`` increases by one
    with every frame the robot takes, so an oracle can look the frame up.
    """

    image: NDArray[np.uint8]
    intrinsics: CameraIntrinsics
    pose: NDArray[np.float64]
    index: int
    table: TablePlane = field(default_factory=TablePlane)

    def __post_init__(self) -> None:
        img = self.image
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 2:
            raise ValueError(
                "Frame.image must be a (H, W) uint8 array, got "
                f"{type(img).__name__} {getattr(img, 'dtype', '?')} {getattr(img, 'shape', '?')}"
            )
        if img.shape != (self.intrinsics.height, self.intrinsics.width):
            raise ValueError(
                f"Frame.image shape {img.shape} does not match intrinsics "
                f"({self.intrinsics.height}, {self.intrinsics.width})"
            )
        if np.asarray(self.pose).shape != (4, 4):
            raise ValueError(f"Frame.pose must be (4, 4), got {np.asarray(self.pose).shape}")


@dataclass(frozen=True)
class NudgeReport:
    """What a robot reports after a nudge, and the frame it took at rest afterwards."""

    frame: Frame
    start_world: NDArray[np.float64]  # (3,) where the tool tip was placed before the push, m
    end_world: NDArray[np.float64]  # (3,) where the tool tip ended the push, m
    contact: bool  # whether the tool touched anything during the push
    tracking_error_m: float  # RMS distance between commanded and actual tip path, m
    # How far the tool was driven on after its first contact, m (0 without contact). A
    # real arm knows it from its force or position error; with contact and no motion
    # seen, the push was too short or the object too smooth to see move.
    pushed_m: float = 0.0


@runtime_checkable
class Robot(Protocol):
    """A camera-carrying robot that can move its camera and nudge objects on a table."""

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The camera's intrinsics."""
        ...

    def observe(self) -> Frame:
        """Take a frame at rest from the current viewing pose."""
        ...

    def move_camera(
        self,
        translation: NDArray[np.float64],
        rotation: NDArray[np.float64] | None = None,
    ) -> Frame:
        """Move the camera by ``translation`` (3,) metres and ``rotation`` (3, 3), both in
        the camera's own frame, wait for rest, and take a frame."""
        ...

    def nudge(
        self,
        point_px: NDArray[np.float64],
        direction_px: NDArray[np.float64],
        distance_m: float,
        *,
        support_height_m: float = 0.0,
    ) -> NudgeReport:
        """Push the tool from image point ``point_px`` (u, v) along the image direction
        ``direction_px``, ``distance_m`` metres on the table beyond the first contact (a
        robot without contact sensing pushes ``distance_m`` from the start), retract,
        leave the view, and take a frame from the viewing pose.

        ``support_height_m`` (an addition beyond the paper) is the height above the
        table of the surface the push starts on: the image point and direction are
        lifted onto the plane that high (the top of a box, instead of the table), and
        the tool pushes at its usual height above it, so that it moves what stands on
        the box rather than the box. The loop asks for it only when its target stands
        on something (``NudgeSegConfig.support``), and never of a robot whose ``nudge``
        does not take the keyword: such a robot always pushes from the table."""
        ...


class Oracle(Protocol):
    """Ground truth for frames a simulated robot has taken. Evaluation only."""

    def labels(self, index: int) -> NDArray[np.uint16]:
        """Instance labels ``(H, W)`` of frame ``index``; 0 is table or background."""
        ...

    def depth(self, index: int) -> NDArray[np.float32]:
        """Depth along the optical axis ``(H, W)`` of frame ``index``, metres."""
        ...

    def flow(self, i: int, j: int) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        """Ground-truth flow ``(H, W, 2)`` from frame ``i`` to ``j`` and its validity mask."""
        ...

    def camera_pose(self, index: int) -> NDArray[np.float64]:
        """True camera-to-world pose of frame ``index``."""
        ...
