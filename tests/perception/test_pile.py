"""Pile finding and the first nudge (Sec. II-A, Eq. 1) on constructed uncertainty maps."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from nudgeseg.perception.pile import (
    PileConfig,
    PileEstimate,
    PileNotFoundError,
    find_pile,
    rho_in_view,
    rho_threshold,
)

H, W = 300, 400


def rho_map(seed: int = 0) -> tuple[np.ndarray, list[np.ndarray]]:
    """Low-noise background with three rho blobs of increasing strength."""
    rng = np.random.default_rng(seed)
    rho = np.abs(rng.normal(0.1, 0.05, (H, W))).astype(np.float32)
    masks = []
    for (cx, cy, ax, ay, ang), level in zip(
        [(120, 120, 40, 20, 30), (250, 110, 25, 25, 0), (200, 200, 50, 18, -20)],
        [2.0, 3.0, 6.0],
        strict=True,
    ):
        m = np.zeros((H, W), np.uint8)
        cv2.ellipse(m, (cx, cy), (ax, ay), ang, 0, 360, 1, -1)
        rho[m > 0] = level + rng.normal(0, 0.2, int(m.sum()))
        masks.append(m > 0)
    return rho, masks


def point_in_mask(mask: np.ndarray, uv: np.ndarray) -> bool:
    u, v = int(round(uv[0])), int(round(uv[1]))
    return 0 <= v < mask.shape[0] and 0 <= u < mask.shape[1] and bool(mask[v, u])


def test_find_pile_finds_blobs_hull_and_chosen_blob() -> None:
    rho, masks = rho_map()
    est = find_pile(rho)
    assert isinstance(est, PileEstimate)
    assert est.blobs.dtype == np.uint16 and est.blobs.shape == (H, W)
    assert est.blobs.max() == 3
    for m in masks:
        found = np.unique(est.blobs[m])
        found = found[found > 0]
        assert found.size == 1  # each true blob is one found blob
        assert (est.blobs[m] == found[0]).mean() > 0.95
        assert (est.blobs == found[0]).sum() == pytest.approx(m.sum(), rel=0.1)
    assert not est.blobs[~np.logical_or.reduce(masks)].any()
    # C({O}) contains every blob, and is convex: the hull of the true blobs.
    assert est.hull[est.blobs > 0].all()
    true_hull = np.zeros((H, W), np.uint8)
    pts = np.argwhere(np.logical_or.reduce(masks))[:, ::-1].astype(np.int32)
    cv2.fillConvexPoly(true_hull, cv2.convexHull(pts), 1)
    iou = (est.hull & (true_hull > 0)).sum() / (est.hull | (true_hull > 0)).sum()
    assert iou > 0.95
    # kappa = argmax_k E(rho(O_k)): the strongest (third) blob.
    assert est.chosen_blob == int(np.bincount(est.blobs[masks[2]]).argmax())
    assert est.blob_mean_rho[est.chosen_blob - 1] == pytest.approx(6.0, abs=0.1)


def test_first_point_is_farthest_hull_point_of_chosen_blob_and_push_enters_pile() -> None:
    rho, _ = rho_map()
    est = find_pile(rho)
    chosen = est.blobs == est.chosen_blob
    # N_1 is on the hull of the chosen blob ...
    poly = est.chosen_hull_polygon.astype(np.float32).reshape(-1, 1, 2)
    assert abs(cv2.pointPolygonTest(poly, tuple(map(float, est.first_point)), True)) < 1.0
    # ... and is the blob's point farthest from its centroid (Eq. 1).
    vs, us = np.nonzero(chosen)
    centroid = np.array([us.mean(), vs.mean()])
    np.testing.assert_allclose(est.blob_centroid, centroid)
    farthest = np.hypot(us - centroid[0], vs - centroid[1]).max()
    assert np.linalg.norm(est.first_point - centroid) == pytest.approx(farthest, abs=1.0)
    # The direction is a unit vector into the pile: a step along it stays in C({O})
    # and gets closer to the pile's centre.
    d = est.first_direction
    assert np.linalg.norm(d) == pytest.approx(1.0)
    assert np.dot(d, est.pile_centroid - est.first_point) > 0
    for step in (5.0, 20.0):
        assert point_in_mask(est.hull, est.first_point + step * d)
    # Going the other way leaves the chosen blob (N_1 is on its outside).
    assert not point_in_mask(chosen, est.first_point - 5.0 * d)


def test_direction_target_blob_points_at_blob_centroid() -> None:
    rho, _ = rho_map()
    est = find_pile(rho, config=PileConfig(direction_target="blob"))
    to_centroid = est.blob_centroid - est.first_point
    np.testing.assert_allclose(est.first_direction, to_centroid / np.linalg.norm(to_centroid))


def test_threshold_is_robust_and_small_blobs_are_dropped() -> None:
    rho, masks = rho_map()
    thr = rho_threshold(rho)
    assert 0.5 <= thr < 2.0  # above the noise floor, below the weakest blob
    small = rho.copy()
    small[10:16, 300:306] = 9.0  # 36 px speck, below min_blob_area
    est = find_pile(small)
    assert est.blobs.max() == 3 and not est.blobs[10:16, 300:306].any()
    est = find_pile(small, config=PileConfig(min_blob_area=20, open_radius_px=0))
    assert est.blobs.max() == 4


def test_no_blob_raises_pile_not_found() -> None:
    rho = np.abs(np.random.default_rng(0).normal(0.1, 0.05, (H, W))).astype(np.float32)
    with pytest.raises(PileNotFoundError, match="no blob"):
        find_pile(rho)
    assert issubclass(PileNotFoundError, ValueError)
    with pytest.raises(PileNotFoundError):
        find_pile(np.zeros((H, W), np.float32))


def test_find_pile_rejects_bad_inputs() -> None:
    rho, _ = rho_map()
    rho[0, 0] = np.nan
    with pytest.raises(ValueError, match="uncertainty has 1 non-finite"):
        find_pile(rho)
    with pytest.raises(ValueError, match="uncertainty must be a non-empty 2-D"):
        find_pile(np.zeros((H, W, 2), np.float32))
    with pytest.raises(ValueError, match="uncertainty must be a"):
        find_pile([[0.0]])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="direction_target"):
        PileConfig(direction_target="table")  # type: ignore[arg-type]


def test_rho_in_view_drops_the_band_that_leaves_the_view() -> None:
    # The camera moved 30 px left: the right band's flow leaves the view, and there the
    # flow's round trip fails (high rho) although nothing stands out of the table.
    rho, blobs = rho_map(3)
    h, w = rho.shape
    flow = np.zeros((h, w, 2), np.float32)
    flow[..., 0] = 30.0
    rho = rho.copy()
    rho[:, w - 40 :] = 5.0
    in_view = rho_in_view(flow, rho, margin_px=16.0)
    assert not in_view[:, w - 46 :].any() and not in_view[:16].any()
    np.testing.assert_array_equal(in_view[20:-20, 20 : w - 50], rho[20:-20, 20 : w - 50])
    # With the band ignored (PileConfig.ignore_out_of_view, the default) the pile is
    # the blobs; without, the band becomes part of it.
    assert PileConfig().ignore_out_of_view
    with_band = find_pile(rho).hull
    without = find_pile(in_view).hull
    assert with_band[:, w - 30 :].any() and not without[:, w - 30 :].any()
    truth = np.any(blobs, axis=0)
    assert (without & truth).sum() > 0.9 * truth.sum()
    with pytest.raises(ValueError, match="flow must have spatial shape"):
        rho_in_view(flow[:-1], rho)
