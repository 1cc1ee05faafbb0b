"""Tests of the snap of the final masks onto the image's edges (snap.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy import ndimage

from nudgeseg.perception.loop import ADDITIONS, NudgeSegConfig
from nudgeseg.perception.snap import EdgeSnapConfig, segment_cores, snap_to_edges

H, W = 120, 160


def _table(seed: int = 0) -> np.ndarray:
    """A textured table: smoothed noise around grey 80 (contrast ~ +- 15)."""
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, 1.0, (H, W)).astype(np.float32)
    noise = cv2.GaussianBlur(noise, (0, 0), 1.5)
    noise *= 15.0 / noise.std()
    return np.clip(80 + noise, 0, 255).astype(np.float32)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.count_nonzero(a & b) / np.count_nonzero(a | b))


def _object_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A bright printed box on the table and a segment shifted 4 px to the right of it
    (4 px of the box's left rim missing, 4 px of table bled over on the right)."""
    img = _table()
    box = np.zeros((H, W), bool)
    box[40:80, 50:110] = True
    rng = np.random.default_rng(1)
    img[box] = 190 + rng.normal(0.0, 6.0, int(box.sum()))
    labels = np.zeros((H, W), np.uint16)
    labels[40:80, 54:114] = 7
    return np.clip(img, 0, 255).astype(np.uint8), labels, box


def test_a_shifted_segment_snaps_onto_its_object() -> None:
    img, labels, box = _object_scene()
    out = snap_to_edges(img, labels)
    seg = out == 7
    assert set(np.unique(out)) == {0, 7}  # no label invented, none lost
    assert _iou(labels == 7, box) < 0.88
    assert _iou(seg, box) >= 0.97
    # Both errors are repaired: the missing rim joins, the table bled over leaves.
    assert np.count_nonzero(seg[:, 50:54] & box[:, 50:54]) >= 0.9 * 40 * 4
    assert np.count_nonzero(seg[:, 110:114]) <= 0.1 * 40 * 4


def test_cores_and_far_pixels_keep_their_labels() -> None:
    img, labels, box = _object_scene()
    cfg = EdgeSnapConfig(core_px=5, reach_px=6.0)
    out = snap_to_edges(img, labels, config=cfg)
    core = segment_cores(labels, cfg.core_px)
    assert core.any()
    np.testing.assert_array_equal(out[core], labels[core])
    far = ndimage.distance_transform_edt(labels == 0) > cfg.reach_px
    assert np.all(out[far] == 0)
    # With a band of 2 px the walker cannot reach the 4 missing px of the rim.
    narrow = snap_to_edges(img, labels, config=EdgeSnapConfig(core_px=5, reach_px=2.0))
    assert not np.any(narrow[:, 50:52] == 7)


def test_the_border_between_two_segments_moves_onto_the_intensity_step() -> None:
    img = _table()
    img[40:80, 40:80] = 200.0  # a bright object ...
    img[40:80, 80:120] = 40.0  # ... touching a dark one at column 80
    labels = np.zeros((H, W), np.uint16)
    labels[40:80, 40:84] = 1  # the border drawn 4 px into the dark object
    labels[40:80, 84:120] = 2
    out = snap_to_edges(img.astype(np.uint8), labels)
    assert np.all(out[45:75, 41:80] == 1)
    assert np.all(out[45:75, 80:119] == 2)


def test_a_thin_segment_keeps_its_innermost_pixels() -> None:
    img = _table()
    img[30:90, 78:82] = 220.0  # a 4 px wide bright bar
    labels = np.zeros((H, W), np.uint16)
    labels[30:90, 78:82] = 3
    core = segment_cores(labels, 5)
    assert core.any() and np.all(labels[core] == 3)
    out = snap_to_edges(img.astype(np.uint8), labels)
    assert _iou(out == 3, labels == 3) >= 0.9


def test_segment_cores_are_the_cross_erosion_of_each_segment() -> None:
    rng = np.random.default_rng(3)
    labels = np.zeros((H, W), np.uint16)
    for k in range(1, 6):  # overlapping rectangles; the later ones cover the earlier
        y, x = rng.integers(0, H - 30), rng.integers(0, W - 30)
        labels[y : y + rng.integers(15, 30), x : x + rng.integers(15, 30)] = k
    for core_px in (0, 2, 4):
        expect = np.zeros((H, W), bool)
        for k in np.unique(labels[labels > 0]):
            if core_px == 0:
                eroded = labels == k
            else:
                eroded = ndimage.binary_erosion(labels == k, iterations=core_px)
            if eroded.any():  # segments too thin for the erosion are the fallback's
                expect |= eroded
            else:
                expect |= segment_cores(np.where(labels == k, k, 0), core_px)
        np.testing.assert_array_equal(segment_cores(labels, core_px), expect)


def test_off_or_empty_changes_nothing() -> None:
    img, labels, _ = _object_scene()
    off = snap_to_edges(img, labels, config=EdgeSnapConfig(enabled=False))
    np.testing.assert_array_equal(off, labels)
    assert off is not labels
    empty = np.zeros_like(labels)
    np.testing.assert_array_equal(snap_to_edges(img, empty), empty)


def test_bad_inputs_name_the_argument() -> None:
    img, labels, _ = _object_scene()
    with pytest.raises(ValueError, match="labels"):
        snap_to_edges(img, labels[:, :-1])
    with pytest.raises(ValueError, match="image"):
        snap_to_edges(img.astype(np.float32) + 0.5, labels)
    with pytest.raises(ValueError, match="core_px"):
        EdgeSnapConfig(core_px=-1)
    with pytest.raises(ValueError, match="reach_px"):
        EdgeSnapConfig(reach_px=float("nan"))
    with pytest.raises(ValueError, match="beta"):
        EdgeSnapConfig(beta=0.0)


def test_the_paper_config_does_not_snap() -> None:
    assert "snap-edges" in ADDITIONS
    assert NudgeSegConfig().edge_snap.enabled
    assert not NudgeSegConfig.paper().edge_snap.enabled
    assert not NudgeSegConfig().without("snap-edges").edge_snap.enabled
