"""A simulated robot (arm or quadrotor) on the MuJoCo tabletop, and its oracle.

:class:`SimRobot` implements :class:`~nudgeseg.robot.interface.Robot`: its frames carry
no ground truth. Ground truth is recorded beside each frame and reached only through
:class:`SimOracle`, which evaluation code takes from :attr:`SimRobot.oracle`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from nudgeseg.geometry import (
    CameraIntrinsics,
    image_direction_to_table,
    pixel_to_table,
    rotation_about,
)
from nudgeseg.robot.interface import Frame, NudgeReport
from nudgeseg.sim.groundtruth import FrameTruth, ground_truth_flow
from nudgeseg.sim.tool import EMBODIMENTS, ToolConfig, nudge
from nudgeseg.sim.world import SceneFault, TabletopWorld


@dataclass(frozen=True)
class EmbodimentConfig:
    """How a robot carries its camera and tool."""

    name: str = "arm"  # 'arm' (eye-in-hand, precise) or 'quadrotor' (hovering body)
    tool: ToolConfig = field(default_factory=ToolConfig)
    drift_translation_m: float = 0.0  # camera position drift per frame (std per axis), m
    drift_rotation_deg: float = 0.0  # camera orientation drift per frame (std), degrees
    settle_max_s: float = 2.0  # time allowed for objects to come to rest after a nudge, s


ROBOTS: dict[str, EmbodimentConfig] = {
    "arm": EmbodimentConfig("arm", EMBODIMENTS["arm"]),
    "quadrotor": EmbodimentConfig(
        "quadrotor", EMBODIMENTS["quadrotor"], drift_translation_m=0.003, drift_rotation_deg=0.3
    ),
}


def embodiment(name: str) -> EmbodimentConfig:
    """Look up a registered embodiment by name."""
    if name not in ROBOTS:
        raise ValueError(f"unknown robot {name!r}: choose one of {sorted(ROBOTS)}")
    return ROBOTS[name]


class SimOracle:
    """Ground truth of the frames a :class:`SimRobot` took. For evaluation only."""

    def __init__(self, intrinsics: CameraIntrinsics) -> None:
        self._intrinsics = intrinsics
        self._truth: list[FrameTruth] = []

    def _record(self, truth: FrameTruth) -> None:
        self._truth.append(truth)

    def _get(self, index: int) -> FrameTruth:
        if not 0 <= index < len(self._truth):
            raise IndexError(f"no frame {index}: {len(self._truth)} frames were taken")
        return self._truth[index]

    def labels(self, index: int) -> NDArray[np.uint16]:
        """Instance labels of frame ``index``."""
        return self._get(index).labels

    def depth(self, index: int) -> NDArray[np.float32]:
        """Depth of frame ``index``, metres."""
        return self._get(index).depth

    def camera_pose(self, index: int) -> NDArray[np.float64]:
        """True camera-to-world pose of frame ``index``."""
        return self._get(index).camera_pose

    def object_poses(self, index: int) -> NDArray[np.float64]:
        """``(K, 4, 4)`` object poses when frame ``index`` was taken."""
        return self._get(index).object_poses

    def truth(self, index: int) -> FrameTruth:
        """Everything recorded for frame ``index``."""
        return self._get(index)

    def flow(self, i: int, j: int) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        """Ground-truth flow from frame ``i`` to frame ``j`` and its validity mask."""
        return ground_truth_flow(self._get(i), self._get(j), self._intrinsics)

    @property
    def num_frames(self) -> int:
        """How many frames were taken."""
        return len(self._truth)


class SimRobot:
    """A robot with a monochrome camera and a nudging tool on a :class:`TabletopWorld`.

    The robot keeps a *viewing pose*; every frame is taken from it, after the tool has
    left the view and the objects are at rest. A quadrotor's camera hovers: each frame's
    true pose is the viewing pose plus a random drift, while the frame reports the
    viewing pose it believes it holds.
    """

    def __init__(
        self,
        world: TabletopWorld,
        body: EmbodimentConfig | str = "arm",
        *,
        seed: int | np.random.Generator | None = None,
    ) -> None:
        self.world = world
        self.body = embodiment(body) if isinstance(body, str) else body
        self._rng = np.random.default_rng(seed)
        self._view_pose = world.config.camera.viewing_pose()
        self.oracle = SimOracle(world.intrinsics)
        self.frames: list[Frame] = []  # every frame taken, in order (frame.index = position)
        self._last_frame: Frame | None = None

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The camera's intrinsics."""
        return self.world.intrinsics

    def _true_pose(self) -> NDArray[np.float64]:
        b = self.body
        pose = self._view_pose.copy()
        if b.drift_translation_m > 0:
            pose[:3, 3] += self._rng.normal(0.0, b.drift_translation_m, 3)
        if b.drift_rotation_deg > 0:
            axis = self._rng.normal(size=3)
            ang = np.deg2rad(self._rng.normal(0.0, b.drift_rotation_deg))
            pose[:3, :3] = rotation_about(axis, ang) @ pose[:3, :3]
        return pose

    def observe(self) -> Frame:
        """Take a frame from the viewing pose."""
        pose = self._true_pose()
        r = self.world.render(pose)
        image = self.world.sensor(r.gray, self._rng)
        index = self.oracle.num_frames
        self.oracle._record(FrameTruth(r.labels, r.depth, pose, self.world.object_poses()))
        self._last_frame = Frame(
            image, self.intrinsics, self._view_pose.copy(), index, self.world.table
        )
        self.frames.append(self._last_frame)
        return self._last_frame

    def move_camera(
        self,
        translation: NDArray[np.float64],
        rotation: NDArray[np.float64] | None = None,
    ) -> Frame:
        """Move the viewing pose by a camera-frame delta and take a frame."""
        t = np.asarray(translation, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError(f"camera translation must be a finite 3-vector, got {t.tolist()}")
        r = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6):
            raise ValueError(f"camera rotation must be a 3x3 rotation matrix, got {r.tolist()}")
        delta = np.eye(4)
        delta[:3, :3], delta[:3, 3] = r, t
        new = self._view_pose @ delta
        if new[2, 3] <= 0.02:
            raise ValueError(
                f"camera move would put the camera under the table (z = {new[2, 3]:.3f} m)"
            )
        self._view_pose = new
        return self.observe()

    def nudge(
        self,
        point_px: NDArray[np.float64],
        direction_px: NDArray[np.float64],
        distance_m: float,
        *,
        support_height_m: float = 0.0,
    ) -> NudgeReport:
        """Nudge at an image point along an image direction, then take a frame.

        The image point and direction are mapped onto the table plane with the pose the
        robot believes it has (planar-table assumption); with ``support_height_m`` onto
        the plane that high above the table instead (the top of a box the push starts
        on), and the tool pushes its usual height above that plane.
        """
        frame = self._last_frame if self._last_frame is not None else self.observe()
        p = np.asarray(point_px, dtype=np.float64).reshape(-1)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise ValueError(f"nudge point_px must be a finite (u, v), got {p.tolist()}")
        tool = self.body.tool
        support = float(support_height_m)
        top = tool.approach_height_m - tool.push_height_m - 0.01
        if not (np.isfinite(support) and 0.0 <= support <= top):
            raise ValueError(
                f"nudge support_height_m must be in [0, {top:.3f}] metres, got {support_height_m}"
            )
        plane = frame.table if support == 0.0 else frame.table.above(support)
        start = pixel_to_table(p, frame.intrinsics, frame.pose, plane)[0]
        direction = image_direction_to_table(p, direction_px, frame.intrinsics, frame.pose, plane)
        push = nudge(
            self.world,
            start[:2],
            direction[:2],
            distance_m,
            config=tool,
            rng=self._rng,
            push_height_m=None if support == 0.0 else tool.push_height_m + support,
        )
        self.world.settle(max_s=self.body.settle_max_s)
        try:
            self.world.check_on_table_and_in_view(self._view_pose)
        except SceneFault:
            # The frame is still taken: an object pushed out of view is part of the
            # outcome, and evaluation sees it in the ground truth.
            pass
        after = self.observe()
        return NudgeReport(
            after, push.start, push.end, push.contact, push.tracking_rms_m, push.pushed_m
        )
