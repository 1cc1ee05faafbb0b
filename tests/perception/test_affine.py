"""AffineMotion: least-squares and RANSAC fits recover known motions."""

from __future__ import annotations

import numpy as np

from nudgeseg.perception.affine import MIN_SAMPLES, AffineMotion

# x' = A x + t: a 3 degree rotation, 2 % scale and a translation.
_ANGLE = np.deg2rad(3.0)
A = 1.02 * np.array([[np.cos(_ANGLE), -np.sin(_ANGLE)], [np.sin(_ANGLE), np.cos(_ANGLE)]])
T = np.array([4.0, -2.5])


def _samples(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(50, 250, (n, 2))
    return pts, pts @ A.T + T - pts


def test_least_squares_fit_recovers_the_motion_despite_outliers() -> None:
    pts, flow = _samples(200)
    bad = flow.copy()
    bad[:20] += 15.0  # smeared rim flow
    m = AffineMotion.fit(pts, bad)
    assert m.point_matrix is None and m.flow_coef is not None
    np.testing.assert_allclose(m.flow_at(pts[20:]), flow[20:], atol=1e-6)
    np.testing.assert_allclose(m.matrix(), np.column_stack([A, T]), atol=1e-9)


def test_ransac_fit_recovers_the_motion_and_its_inliers() -> None:
    pts, flow = _samples(200, seed=1)
    dst = pts + flow
    dst[:30] += (10.0, -8.0)
    m, inliers = AffineMotion.fit_ransac(
        pts.astype(np.float32), dst.astype(np.float32), threshold_px=1.0
    )
    assert m is not None and m.flow_coef is None
    assert not inliers[:30].any() and inliers[30:].all()
    np.testing.assert_allclose(m.matrix(), np.column_stack([A, T]), atol=1e-3)
    np.testing.assert_allclose(m.flow_at(pts[30:]), flow[30:], atol=1e-3)


def test_ransac_needs_enough_points() -> None:
    pts, flow = _samples(MIN_SAMPLES - 1)
    m, inliers = AffineMotion.fit_ransac(
        pts.astype(np.float32), (pts + flow).astype(np.float32), threshold_px=1.0
    )
    assert m is None and inliers.shape == (MIN_SAMPLES - 1,) and not inliers.any()


def test_gap_between_two_motions_is_their_flow_difference() -> None:
    pts, flow = _samples(50)
    ls = AffineMotion.fit(pts, flow)
    shifted = AffineMotion(point_matrix=np.column_stack([A, T + (3.0, 4.0)]))
    exact = AffineMotion(point_matrix=np.column_stack([A, T]))
    np.testing.assert_allclose(shifted.gap_at(exact, pts), 5.0, atol=1e-9)
    np.testing.assert_allclose(shifted.gap_at(ls, pts), 5.0, atol=1e-6)
    np.testing.assert_allclose(ls.gap_at(exact, pts), 0.0, atol=1e-6)
