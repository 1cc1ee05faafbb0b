"""The motion segmenter protocol and the default DBSCAN segmenter on a crop."""

from __future__ import annotations

import cv2
import numpy as np

from nudgeseg.perception.cluster import homography_flow
from nudgeseg.perception.flow import DISConfig, DISFlow
from nudgeseg.perception.segmenter import DBSCANSegmenter, MotionSegmenter

H, W = 240, 320


def _drifting_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A textured disc pushed 6 px while the camera drifts by a homography."""
    rng = np.random.default_rng(3)

    def texture() -> np.ndarray:
        t = cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 2.0)
        return (255 * (t - t.min()) / (t.max() - t.min())).astype(np.uint8)

    table, obj = texture(), texture()
    yy, xx = np.mgrid[0:H, 0:W]
    in_a = (xx - 160) ** 2 + (yy - 120) ** 2 < 40**2
    in_b = (xx - 166) ** 2 + (yy - 117) ** 2 < 40**2
    a = np.where(in_a, obj, table)
    b = np.where(in_b, np.roll(obj, (-3, 6), axis=(0, 1)), table)
    hom = np.array([[1.0, 0.002, 1.5], [-0.002, 1.0, -1.0], [0.0, 0.0, 1.0]])
    b = cv2.warpPerspective(b, hom, (W, H), borderMode=cv2.BORDER_REFLECT)
    return a, b, in_a, hom


def test_a_crop_gives_the_whole_frame_segmentation_and_homography() -> None:
    a, b, truth, hom = _drifting_pair()
    flow = DISFlow(DISConfig(uncertainty="none")).estimate_images(a, b).flow
    segmenter = DBSCANSegmenter()
    assert isinstance(segmenter, MotionSegmenter)
    full = segmenter.segment(a, b, flow)
    roi = (slice(60, 190), slice(90, 240))
    crop = segmenter.segment(a, b, flow, roi=roi)
    assert crop.labels.shape == (H, W) and crop.residual_flow.shape == (H, W, 2)
    # The homography comes back in full-frame pixels: it is the table's motion.
    error = homography_flow(crop.homography, (H, W)) - homography_flow(hom, (H, W))
    assert np.abs(error).max() < 0.25
    np.testing.assert_allclose(crop.homography, full.homography, atol=1e-9)
    # Same object found; nothing outside the crop.
    assert crop.labels.max() == 1
    inter = ((crop.labels > 0) & (full.labels > 0)).sum()
    assert inter / (full.labels > 0).sum() > 0.97
    outside = np.ones((H, W), bool)
    outside[roi] = False
    assert not crop.labels[outside].any() and not crop.moving[outside].any()
    assert not crop.residual_flow[outside].any()
    # The table's drift is gone from the crop's residual flow as from the full one's.
    table = ~cv2.dilate(truth.view(np.uint8), np.ones((31, 31), np.uint8)).astype(bool)
    table[outside] = False
    assert np.median(np.linalg.norm(crop.residual_flow[table], axis=1)) < 0.2
