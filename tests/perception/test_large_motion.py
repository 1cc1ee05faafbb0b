"""Recovery of motions DIS's pyramid misses (perception/large_motion.py), on synthetic
frames with a known motion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from images import texture

from nudgeseg.geometry import CameraIntrinsics
from nudgeseg.perception.flow import DISConfig, DISFlow
from nudgeseg.perception.large_motion import LargeMotionConfig, initial_flows
from nudgeseg.robot.interface import Frame

H, W = 240, 320
WHOLE = (slice(None), slice(None))


def fast_disc(shift: tuple[float, float], radius: int = 26, seed: int = 0):
    """A small textured disc on a textured table, moved by ``shift`` (much more than
    its size at DIS's coarsest level); returns the two frames and the disc's mask."""
    rng = np.random.default_rng(seed)
    table = texture(rng, (H, W), sigma=1.5).astype(np.float32)
    disc = texture(rng, (H, W), sigma=1.2).astype(np.float32)
    yy, xx = np.mgrid[0:H, 0:W]
    c = np.array([110.0, 100.0])

    def image(centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inside = (xx - centre[0]) ** 2 + (yy - centre[1]) ** 2 <= radius**2
        m = np.float32([[1, 0, centre[0] - c[0]], [0, 1, centre[1] - c[1]]])
        return np.where(inside, cv2.warpAffine(disc, m, (W, H)), table).astype(np.uint8), inside

    a, inside = image(c)
    b, _ = image(c + np.asarray(shift))
    return a, b, inside


def frame(img: np.ndarray, index: int) -> Frame:
    intr = CameraIntrinsics.from_fov(img.shape[1], img.shape[0], 60.0)
    return Frame(image=img, intrinsics=intr, pose=np.eye(4), index=index)


def interior_error(flow: np.ndarray, inside: np.ndarray, shift: tuple[float, float]):
    inner = cv2.erode(inside.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    return np.linalg.norm(flow[inner] - np.float32(shift), axis=1)


def test_a_small_object_moved_far_is_lost_by_dis_and_recovered() -> None:
    shift = (28.0, 12.0)
    a, b, inside = fast_disc(shift)
    plain = DISFlow(DISConfig(large_motion=False)).estimate_crop(frame(a, 0), frame(b, 1), WHOLE)
    recovered = DISFlow(DISConfig(large_motion=True)).estimate_crop(frame(a, 0), frame(b, 1), WHOLE)
    # DIS alone gives the table's motion (none) or noise over the disc ...
    assert np.median(interior_error(plain.flow, inside, shift)) > 10.0
    # ... the recovery the disc's motion, to well under a pixel, and a low rho there.
    err = interior_error(recovered.flow, inside, shift)
    assert np.median(err) < 0.5 and np.mean(err < 1.0) > 0.9
    inner = cv2.erode(inside.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    assert np.median(recovered.uncertainty[inner]) < 1.0
    # The table far from the disc keeps its zero flow.
    far = ~(cv2.dilate(inside.astype(np.uint8), np.ones((81, 81), np.uint8)) > 0)
    assert np.median(np.linalg.norm(recovered.flow[far], axis=1)) < 0.1


def test_a_motion_dis_follows_is_left_bit_for_bit() -> None:
    shift = (4.0, 2.0)
    a, b, _ = fast_disc(shift, radius=40)
    plain = DISFlow(DISConfig(large_motion=False)).estimate_crop(frame(a, 0), frame(b, 1), WHOLE)
    recovered = DISFlow(DISConfig(large_motion=True)).estimate_crop(frame(a, 0), frame(b, 1), WHOLE)
    assert np.array_equal(plain.flow, recovered.flow)
    assert np.array_equal(plain.uncertainty, recovered.uncertainty)


def test_a_recovery_leaves_the_next_call_as_it_would_be() -> None:
    # The recovery's calls with an initial flow use DIS objects of their own: the shared
    # one (which crashed on the next call of another size, OpenCV 5.0.0) is untouched.
    a, b, _ = fast_disc((28.0, 12.0))
    c, d, _ = fast_disc((3.0, 1.0), radius=30, seed=4)
    box = (slice(20, 200), slice(10, 250))
    dis = DISFlow(DISConfig(large_motion=True))
    dis.estimate_crop(frame(a, 0), frame(b, 1), WHOLE)
    after = dis.estimate_crop(frame(c, 2), frame(d, 3), box)
    fresh = DISFlow(DISConfig(large_motion=True)).estimate_crop(frame(c, 2), frame(d, 3), box)
    assert np.array_equal(after.flow, fresh.flow)


def test_initial_flows_is_none_without_a_solid_lost_area() -> None:
    a = texture(np.random.default_rng(3), (H, W))
    zero = np.zeros((H, W, 2), np.float32)
    rho = np.zeros((H, W), np.float32)
    rho[100:103, :] = 50.0  # a thin band, as occlusion beside a slow object: opened away
    assert initial_flows(a, a, zero, zero, rho) is None


def test_the_full_frame_estimate_does_not_recover() -> None:
    # The active step's camera move goes through estimate(); only the nudges' crops do.
    shift = (28.0, 12.0)
    a, b, _ = fast_disc(shift)
    plain = DISFlow(DISConfig(large_motion=False)).estimate_images(a, b)
    other = DISFlow(DISConfig(large_motion=True)).estimate_images(a, b)
    assert np.array_equal(plain.flow, other.flow)


@pytest.mark.parametrize(
    ("field", "value"),
    [("min_inliers", 2), ("ratio", 1.5), ("ransac_px", 0.0), ("features", 0), ("grow_px", -1)],
)
def test_config_rejects_bad_values_by_name(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        LargeMotionConfig(**{field: value})
