"""The README's example adapter for a real arm (examples/arm_adapter.py) passes the
robot check and drives the method, with a stand-in for the arm's SDK built on the
simulator (the SDK sees world points, never pixels)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from nudgeseg.robot import check_robot
from nudgeseg.robot.recording import camera_json

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "arm_adapter.py"


def _adapter_class() -> type:
    spec = importlib.util.spec_from_file_location("arm_adapter", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.ArmAdapter  # type: ignore[no-any-return]


class _SimArmSDK:
    """What a real arm's SDK would offer, played by the simulator."""

    def __init__(self, robot) -> None:  # type: ignore[no-untyped-def]
        self.robot = robot

    def grab(self) -> np.ndarray:
        return self.robot.observe().image

    def move_camera(self, t: np.ndarray) -> None:
        self.robot.move_camera(t)

    def push(self, start: np.ndarray, end: np.ndarray) -> tuple[bool, float]:
        from nudgeseg.sim.tool import nudge

        d = (end - start)[:2]
        dist = float(np.linalg.norm(d))
        r = self.robot
        res = nudge(r.world, start[:2], d / dist, dist, config=r.body.tool, rng=r._rng)
        r.world.settle(max_s=r.body.settle_max_s)
        return res.contact, res.pushed_m


@pytest.mark.slow
def test_the_example_adapter_passes_the_check_and_runs_the_method(tmp_path: Path) -> None:
    from nudgeseg.perception.flow import DISFlow
    from nudgeseg.perception.loop import NudgeSegConfig, run_nudgeseg
    from nudgeseg.robot.sim_robot import SimRobot
    from nudgeseg.sim.scene import make_world
    from nudgeseg.sim.world import CameraConfig, WorldConfig

    config = WorldConfig(camera=CameraConfig(width=400, height=300))
    world, _ = make_world("rocks", 3, config=config)
    try:
        robot = SimRobot(world, "arm", seed=0)
        view = robot.observe()
        cam = tmp_path / "camera.json"
        frames = [{"index": 0, "taken_by": "observe", "pose": view.pose.tolist()}]
        cam.write_text(json.dumps(camera_json(view.intrinsics, view.table, frames)))
        adapter = _adapter_class()(_SimArmSDK(robot), str(cam))
        assert check_robot(adapter) == []
        # The check moved the camera; the adapter's pose followed the arm's.
        np.testing.assert_allclose(adapter.observe().pose, robot.observe().pose, atol=1e-9)
        cfg = NudgeSegConfig(max_nudges=3)
        result = run_nudgeseg(adapter, DISFlow(), config=cfg, seed=0)
        assert result.n_nudges >= 1 and result.labels.shape == (300, 400)
        assert any(s.contact for s in result.steps), "the adapter's pushes reach the pile"
    finally:
        world.close()
