"""Shared morphology helpers: disks, hole filling, opening, boxes and segment windows."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from nudgeseg.perception.morphology import (
    bounding_box,
    disk,
    fill_holes,
    holes,
    open_mask,
    segment_windows,
)


def test_disk_is_the_elliptic_element_of_side_2r_plus_1() -> None:
    for r in (0, 1, 2, 7):
        expected = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        np.testing.assert_array_equal(disk(r), expected)
    np.testing.assert_array_equal(disk(1), [[0, 1, 0], [1, 1, 1], [0, 1, 0]])
    assert not disk(3).flags.writeable  # cached, so callers must not edit it
    with pytest.raises(ValueError, match="radius_px"):
        disk(-1)


def test_holes_and_fill_holes() -> None:
    ring = np.zeros((20, 20), np.uint8)
    ring[4:12, 4:12] = 1
    ring[6:10, 6:10] = 0  # a hole
    ring[0:3, 15:20] = 1  # a patch on the border encloses nothing
    expected = np.zeros((20, 20), bool)
    expected[6:10, 6:10] = True
    np.testing.assert_array_equal(holes(ring), expected)
    np.testing.assert_array_equal(holes(ring > 0), expected)
    np.testing.assert_array_equal(fill_holes(ring), (ring > 0) | expected)
    # Background touching the array's edge is no hole, whatever encloses it elsewhere.
    open_ring = ring.copy()
    open_ring[6:10, 4:6] = 0
    open_ring[6:10, 0:4] = 0
    assert holes(open_ring[:, 5:]).sum() == 0


def test_open_mask_removes_thin_parts_only() -> None:
    m = np.zeros((30, 30), np.uint8)
    m[5:20, 5:20] = 1
    m[10, 20:28] = 1  # a one-pixel spur
    opened = open_mask(m, 1)
    assert not opened[10, 21:28].any() and opened[6:19, 6:19].all()
    assert open_mask(m, 0) is m


def test_bounding_box_is_grown_and_clipped() -> None:
    m = np.zeros((10, 12), bool)
    assert bounding_box(m) is None
    m[2:4, 9:11] = True
    assert bounding_box(m) == (slice(2, 4), slice(9, 11))
    assert bounding_box(m, margin_px=3) == (slice(0, 7), slice(6, 12))


def test_segment_windows_pads_clips_and_narrows() -> None:
    labels = np.zeros((10, 12), np.uint16)
    labels[1:3, 1:3] = 1
    labels[6:9, 8:12] = 3
    got = dict(segment_windows(labels, 2))
    assert got == {1: (slice(0, 5), slice(0, 5)), 3: (slice(4, 10), slice(6, 12))}
    area = (slice(5, 10), slice(6, 12))
    assert dict(segment_windows(labels, 1, area)) == {3: (slice(5, 10), slice(7, 12))}
    # The boxes are found first, so the caller may edit the labels while iterating.
    for _, box in segment_windows(labels):
        labels[box] = 0
    assert not labels.any()


def test_nonzero_in_the_box_is_numpys_nonzero() -> None:
    from nudgeseg.perception.morphology import nonzero_in_box

    rng = np.random.default_rng(5)
    masks = [np.zeros((30, 40), bool), np.ones((30, 40), bool)]
    for _ in range(6):
        m = np.zeros((30, 40), bool)
        r, c = rng.integers(0, 30), rng.integers(0, 40)
        m[r : r + rng.integers(1, 10), c : c + rng.integers(1, 12)] = True
        m &= rng.random(m.shape) < 0.7
        masks.append(m)
    for m in masks:
        got, want = nonzero_in_box(m), np.nonzero(m)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)
            assert g.dtype == w.dtype


def test_isin_labels_is_numpys_isin_on_label_images() -> None:
    from nudgeseg.perception.morphology import isin_labels

    rng = np.random.default_rng(6)
    lab = rng.integers(0, 9, size=(20, 30)).astype(np.uint16)
    for values in ([], [0], [3, 5], [8, 8, 2], [12], np.array([[1, 4], [4, 40]])):
        want = np.isin(lab, values)
        np.testing.assert_array_equal(isin_labels(lab, values), want)
    comp = rng.integers(0, 5, size=(7, 9)).astype(np.int32)
    np.testing.assert_array_equal(isin_labels(comp, {1, 2}), np.isin(comp, [1, 2]))
    assert not isin_labels(np.zeros((3, 3), np.uint16), [1]).any()
