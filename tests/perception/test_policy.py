"""Tests of the nudging policy (Sec. II-B-1, Eq. (5)) on flows with known covariances."""

from __future__ import annotations

import numpy as np
import pytest

from nudgeseg.perception.policy import (
    KAPPA_EPS,
    NoSegmentError,
    NudgeDecision,
    PolicyConfig,
    _sheared,
    boundary_point,
    choose_nudge,
    cluster_statistics,
)

H, W = 120, 200


def _choose(*args, **kwargs):  # type: ignore[no-untyped-def]
    """choose_nudge for the 20 x 20 px clusters of these tests (smaller than an object)."""
    kwargs.setdefault("min_area_px", 100)
    return choose_nudge(*args, **kwargs)


def _unit(angle_deg: float) -> np.ndarray:
    a = np.deg2rad(angle_deg)
    return np.array([np.cos(a), np.sin(a)])


def _paint(
    flow: np.ndarray,
    labels: np.ndarray,
    label: int,
    rows: slice,
    cols: slice,
    *,
    s_major: float,
    s_minor: float,
    angle_deg: float,
    mean: tuple[float, float] = (3.0, 1.0),
) -> None:
    """A cluster whose flow covariance is exactly s_major^2 e1 e1^T + s_minor^2 e2 e2^T.

    u = (-1)^row and w = (-1)^col over an even-sized block are zero-mean, unit-variance
    and uncorrelated, so Eq. (5) gives that covariance to rounding error.
    """
    e1 = _unit(angle_deg)
    e2 = np.array([-e1[1], e1[0]])
    r, c = np.mgrid[rows, cols]
    u = np.where(r % 2 == 0, 1.0, -1.0)[..., None]
    w = np.where(c % 2 == 0, 1.0, -1.0)[..., None]
    flow[rows, cols] = np.asarray(mean) + s_major * u * e1 + s_minor * w * e2
    labels[rows, cols] = label


def _three_clusters(kappa_2: float = 4.0, kappa_3: float = 1.44) -> tuple[np.ndarray, np.ndarray]:
    """Cluster 1 (bottom left) κ=16 along u; cluster 2 (top) κ=kappa_2 at 30 degrees;
    cluster 3 (bottom right) κ=kappa_3. The pile centre lies below cluster 2."""
    flow = np.zeros((H, W, 2), np.float32)
    labels = np.zeros((H, W), np.uint16)
    _paint(flow, labels, 1, slice(80, 100), slice(20, 40), s_major=4.0, s_minor=1.0, angle_deg=0)
    _paint(
        flow,
        labels,
        2,
        slice(10, 30),
        slice(90, 110),
        s_major=float(np.sqrt(kappa_2)),
        s_minor=1.0,
        angle_deg=30,
    )
    _paint(
        flow,
        labels,
        3,
        slice(80, 100),
        slice(160, 180),
        s_major=float(np.sqrt(kappa_3)),
        s_minor=1.0,
        angle_deg=-60,
    )
    return flow, labels


def test_cluster_statistics_recovers_known_covariance() -> None:
    flow, labels = _three_clusters()
    stats = {s.label: s for s in cluster_statistics(flow, labels)}
    assert sorted(stats) == [1, 2, 3]
    np.testing.assert_allclose(stats[1].covariance, np.diag([16.0, 1.0]), atol=1e-4)
    assert stats[1].kappa == pytest.approx(16.0, rel=1e-4)
    assert stats[2].kappa == pytest.approx(4.0, rel=1e-4)
    assert stats[3].kappa == pytest.approx(1.44, rel=1e-4)
    assert stats[2].lambda_max == pytest.approx(4.0, rel=1e-4)
    assert stats[2].lambda_min == pytest.approx(1.0, rel=1e-4)
    # v_max along the 30-degree axis, v_min perpendicular to it (up to sign).
    assert abs(stats[2].v_max @ _unit(30)) == pytest.approx(1.0, abs=1e-4)
    assert abs(stats[2].v_min @ _unit(120)) == pytest.approx(1.0, abs=1e-4)
    np.testing.assert_allclose(stats[2].mean_flow, [3.0, 1.0], atol=1e-5)
    np.testing.assert_allclose(stats[2].centroid, [99.5, 19.5])
    assert stats[2].area == 400


def test_constant_flow_has_kappa_one_not_nan() -> None:
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 2.0
    labels = np.zeros((H, W), np.uint16)
    labels[10:30, 10:30] = 1
    (s,) = cluster_statistics(flow, labels)
    assert s.lambda_min == pytest.approx(0.0, abs=1e-9)
    assert s.kappa == pytest.approx(1.0)
    assert np.isfinite(s.kappa)
    assert KAPPA_EPS > 0


def test_policy_picks_second_largest_kappa_along_v_min_into_pile() -> None:
    flow, labels = _three_clusters()
    config = PolicyConfig(tau_kappa=1.5, boundary_offset_px=5.0)
    d = _choose(flow, labels, config=config, rng=0)
    assert d.label == 2
    assert d.reason == "second_largest_kappa"
    assert d.kappa == pytest.approx(4.0, rel=1e-4)
    # v_min of cluster 2, signed towards the pile centre, which lies below it (+v).
    np.testing.assert_allclose(d.direction_px, _unit(120), atol=1e-4)
    assert d.direction_px[1] > 0

    mask = labels == 2
    centroid = np.array([99.5, 19.5])
    u, v = np.rint(d.point_px).astype(int)
    assert not mask[v, u], "the tool must start outside the segment"
    assert (d.point_px - centroid) @ d.direction_px < 0, "start on the far side"
    # Pushing along the direction enters the segment right after the offset.
    ts = np.arange(0.0, 12.0, 0.5)
    path = np.rint(d.point_px + ts[:, None] * d.direction_px).astype(int)
    inside = mask[path[:, 1], path[:, 0]]
    assert inside.any()
    assert ts[np.argmax(inside)] == pytest.approx(5.0, abs=1.5)


def test_policy_falls_back_to_largest_kappa_when_kappa_star_is_noise() -> None:
    flow, labels = _three_clusters(kappa_2=1.21, kappa_3=1.44)
    d = _choose(flow, labels, config=PolicyConfig(tau_kappa=1.5), rng=0)
    assert d.label == 1
    assert d.reason == "largest_kappa_fallback"
    assert d.kappa == pytest.approx(16.0, rel=1e-4)
    assert abs(d.direction_px @ np.array([0.0, 1.0])) == pytest.approx(1.0, abs=1e-4)
    # Cluster 1 sits at the bottom left; the pile centre is above it, so the push is -v.
    assert d.direction_px[1] < 0


def test_policy_with_a_single_cluster_nudges_it() -> None:
    flow, labels = _three_clusters()
    labels[labels != 1] = 0
    d = _choose(flow, labels, config=PolicyConfig(), rng=0)
    assert (d.label, d.reason) == (1, "single_cluster")
    np.testing.assert_allclose(np.linalg.norm(d.direction_px), 1.0)


def test_random_policy_is_reproducible_and_uniform_over_clusters() -> None:
    flow, labels = _three_clusters()
    config = PolicyConfig(kind="random")
    a = _choose(flow, labels, config=config, rng=7)
    b = _choose(flow, labels, config=config, rng=np.random.default_rng(7))
    assert a.label == b.label and a.reason == "random"
    np.testing.assert_array_equal(a.direction_px, b.direction_px)
    rng = np.random.default_rng(1)
    chosen = {_choose(flow, labels, config=config, rng=rng).label for _ in range(40)}
    assert chosen == {1, 2, 3}


def test_small_segments_are_not_nudged() -> None:
    flow, labels = _three_clusters()
    with pytest.raises(NoSegmentError):
        _choose(flow, labels, min_area_px=1000)
    with pytest.raises(NoSegmentError):
        _choose(flow, np.zeros_like(labels))


def test_boundary_point_of_a_square() -> None:
    mask = np.zeros((H, W), bool)
    mask[40:60, 40:60] = True
    p = boundary_point(mask, np.array([49.5, 49.5]), np.array([1.0, 0.0]), offset_px=4.0)
    np.testing.assert_allclose(p, [35.5, 49.5], atol=0.6)


@pytest.mark.parametrize(
    ("flow_fn", "labels_fn", "name"),
    [
        (lambda f: np.where(np.arange(W)[None, :, None] == 3, np.nan, f), lambda x: x, "flow"),
        (lambda f: f[..., :1], lambda x: x, "flow"),
        (lambda f: f[:-1], lambda x: x, "flow"),
        (lambda f: f, lambda x: x.astype(np.float32), "labels"),
        (lambda f: f, lambda x: x[..., None], "labels"),
    ],
)
def test_bad_inputs_name_the_argument(flow_fn, labels_fn, name) -> None:  # type: ignore[no-untyped-def]
    flow, labels = _three_clusters()
    with pytest.raises(ValueError, match=name):
        _choose(flow_fn(flow), labels_fn(labels))
    with pytest.raises(ValueError, match=name):
        cluster_statistics(flow_fn(flow), labels_fn(labels))


def test_bad_config_and_mask_raise() -> None:
    with pytest.raises(ValueError, match="kind"):
        PolicyConfig(kind="greedy")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="tau_kappa"):
        PolicyConfig(tau_kappa=0.5)


def test_with_shear_tied_a_segment_touching_a_tied_neighbour_is_pushed_along_the_contact() -> None:
    """Two boxes side by side touching along a vertical line (x = 100), a third just
    above the left box and a large fourth further down: the left box is pushed along
    the line it shares with the right one, from the end where the tool lands on the
    table (below it), not from the pile's far side (above it, on the third box)."""
    labels = np.zeros((H, W), np.uint16)
    labels[30:70, 60:100] = 1
    labels[30:70, 100:140] = 2
    labels[5:28, 60:100] = 3  # touches 1 too, but was seen apart from it
    labels[80:118, :] = 4  # pulls the pile's centre down
    eigen = NudgeDecision(1, 4.0, np.array([50.0, 50.0]), np.array([1.0, 0.0]), "x", 0.005)
    config = PolicyConfig(shear_tied=True, boundary_offset_px=5.0)
    d = _sheared(eigen, labels, frozenset({(1, 2)}), config)
    assert d.reason == "x_sheared" and d.label == 1
    np.testing.assert_allclose(d.direction_px, [0.0, -1.0], atol=1e-6)
    assert 70 <= d.point_px[1] < 80
    assert labels[int(round(d.point_px[1])), int(round(d.point_px[0]))] == 0
    # With the third box gone, the push goes towards the pile's centre (down).
    labels[labels == 3] = 0
    down = _sheared(eigen, labels, frozenset({(1, 2)}), config)
    np.testing.assert_allclose(down.direction_px, [0.0, 1.0], atol=1e-6)
    # Seen apart from every neighbour: the paper's rule's push stands.
    assert _sheared(eigen, labels, frozenset(), config) is eigen
    assert _sheared(eigen, labels, frozenset({(2, 4)}), config) is eigen
    with pytest.raises(ValueError, match="shear_reach_px"):
        PolicyConfig(shear_reach_px=0)
