"""check_robot passes the robots that implement the protocol and names what a broken one
gets wrong."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "perception"))
from fake_robot import FakeRobot  # noqa: E402

from nudgeseg.robot import check_robot  # noqa: E402
from nudgeseg.robot.check import RobotCheckError  # noqa: E402
from nudgeseg.robot.interface import Frame, NudgeReport  # noqa: E402
from nudgeseg.robot.recording import RecordingRobot  # noqa: E402
from nudgeseg.robot.replay import ReplayRobot  # noqa: E402


def test_the_fake_robot_conforms() -> None:
    assert check_robot(FakeRobot(n_blobs=2, seed=0)) == []


def test_a_replay_conforms(tmp_path: Path) -> None:
    fake = FakeRobot(n_blobs=2, seed=0)
    recorder = RecordingRobot(fake, tmp_path / "rec")
    assert check_robot(recorder) == []  # the recorder conforms too, and records the check
    assert check_robot(ReplayRobot(tmp_path / "rec"), raise_errors=True) == []


@pytest.mark.slow
def test_the_simulated_robot_conforms() -> None:
    from nudgeseg.robot.sim_robot import SimRobot
    from nudgeseg.sim.scene import make_world
    from nudgeseg.sim.world import CameraConfig, WorldConfig

    world, _ = make_world(
        "rocks", 0, count=3, config=WorldConfig(camera=CameraConfig(width=160, height=120))
    )
    try:
        assert check_robot(SimRobot(world, "arm", seed=0)) == []
    finally:
        world.close()


class _Broken(FakeRobot):
    """A robot that breaks most rules: a scaled pose, a repeated index, a camera that does
    not move, a float image and a nudge that reports a dict."""

    def observe(self) -> Any:
        f = super().observe()
        pose = f.pose.copy()
        pose[:3, :3] *= 2.0
        return Frame(f.image, f.intrinsics, pose, f.index)

    def move_camera(self, translation: Any, rotation: Any = None) -> Any:
        f = self.observe()
        return Frame(f.image, f.intrinsics, f.pose, f.index - 1)

    def nudge(self, point_px: Any, direction_px: Any, distance_m: float) -> Any:
        return {"contact": True}


class _FloatImage(FakeRobot):
    def nudge(self, point_px: Any, direction_px: Any, distance_m: float) -> Any:
        r = super().nudge(point_px, direction_px, distance_m)
        bad = np.zeros((10, 10, 3), np.float32)
        frame = Frame(r.frame.image, r.frame.intrinsics, r.frame.pose, 0)
        object.__setattr__(frame, "image", bad)  # past Frame's own validation
        return NudgeReport(frame, r.start_world, np.zeros(2), r.contact, -1.0, r.pushed_m)


def test_a_broken_robot_fails_naming_each_problem() -> None:
    problems = check_robot(_Broken(n_blobs=2, seed=0))
    text = "\n".join(problems)
    assert "observe(): the pose's rotation is not a rotation" in text
    assert "move_camera(): frame index" in text and "does not increase" in text
    assert "nudge() returned a dict, not a NudgeReport" in text
    assert len(problems) >= 4
    with pytest.raises(RobotCheckError) as info:
        check_robot(_Broken(n_blobs=2, seed=0), raise_errors=True)
    assert info.value.problems == problems


def test_a_bad_nudge_report_is_named_field_by_field() -> None:
    text = "\n".join(check_robot(_FloatImage(n_blobs=2, seed=0)))
    assert "nudge()'s frame: the frame's image is float32, not uint8" in text
    assert "not (H, W) grey" in text
    assert "the image is 10x10 but the intrinsics say 320x240" in text
    assert "end_world must be a finite (3,) point" in text
    assert "tracking_error_m must be a finite number >= 0" in text
    assert "nudge(): frame index 0 does not increase" in text


def test_a_camera_that_does_not_move_is_named() -> None:
    class Still(FakeRobot):
        def move_camera(self, translation: Any, rotation: Any = None) -> Any:
            f = Frame(self._last.image, self._last.intrinsics, self._last.pose, 1)
            return f

        def observe(self) -> Any:
            self._last = super().observe()
            return self._last

    problems = check_robot(Still(n_blobs=2, seed=0, noise_sigma=0.0))
    assert any("the view did not change" in p for p in problems), problems


def test_a_robot_that_raises_is_a_problem_not_a_crash() -> None:
    class Raises(FakeRobot):
        def move_camera(self, translation: Any, rotation: Any = None) -> Any:
            raise RuntimeError("arm e-stopped")

    assert check_robot(Raises(n_blobs=2)) == ["move_camera() raised RuntimeError: arm e-stopped"]
