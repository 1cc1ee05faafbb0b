"""The checkerboard calibration scene: its corners are where the true camera sees them."""

from __future__ import annotations

import cv2
import numpy as np

from nudgeseg.geometry import project
from nudgeseg.sim.checkerboard import calibration_poses, render_checkerboard_views


def test_detected_corners_match_the_projected_true_corners() -> None:
    poses = calibration_poses(n=3)
    views = render_checkerboard_views(poses, board=(7, 5), square_m=0.035, seed=0)
    assert len(views.images) == 3 and views.images[0].shape == (600, 800)
    assert np.allclose(views.poses[-1], poses[-1])
    for img, pose in zip(views.images, views.poses, strict=True):
        ok, found = cv2.findChessboardCornersSB(img, (7, 5))
        assert ok
        uv, z = project(views.corners_world, views.intrinsics, pose)
        assert np.all(z > 0)
        c = found.reshape(-1, 2)
        # OpenCV may start from either end of a board of this symmetry.
        err = min(np.abs(c - uv).max(), np.abs(c[::-1] - uv).max())
        assert err < 0.5
