"""Flow clustering (Sec. II-B, Eqs. 2-4), camera compensation and halo removal."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from sklearn.cluster import DBSCAN

from nudgeseg.perception.cluster import (
    ClusterConfig,
    MotionSegmentation,
    cluster_flow,
    compensate_camera_motion,
    homography_flow,
    motion_mask,
    neighbour_graph,
    refine_segments,
    segment_motion,
)
from nudgeseg.perception.flow import DISConfig, DISFlow

H, W = 240, 320


def texture(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
    t = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), sigma)
    t = (t - t.min()) / (t.max() - t.min())
    return (255 * t).astype(np.uint8)


def disc(c: tuple[float, float], r: float, shape: tuple[int, int] = (H, W)) -> np.ndarray:
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    return (xx - c[0]) ** 2 + (yy - c[1]) ** 2 < r * r


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def polar_flow(mask: np.ndarray, magnitude: float, angle_deg: float) -> np.ndarray:
    flow = np.zeros(mask.shape + (2,), np.float32)
    a = np.deg2rad(angle_deg)
    flow[mask] = (magnitude * np.cos(a), magnitude * np.sin(a))
    return flow


def disc_pair(seed: int, sigma: float = 1.5, shift: tuple[int, int] = (8, 3), noise: float = 2.0):
    """Textured disc translated by ``shift`` over a textured table; frames a, b, disc in a."""
    rng = np.random.default_rng(seed)
    bg = texture(rng, (H, W), sigma)
    obj = texture(rng, (H, W), sigma)
    c, r = (W / 2, H / 2), 40
    in_a = disc(c, r)
    in_b = disc((c[0] + shift[0], c[1] + shift[1]), r)
    a = np.where(in_a, obj, bg).astype(np.float64)
    b = np.where(in_b, np.roll(obj, shift[::-1], axis=(0, 1)), bg).astype(np.float64)
    a += rng.normal(0, noise, a.shape)
    b += rng.normal(0, noise, b.shape)
    return np.clip(a, 0, 255).astype(np.uint8), np.clip(b, 0, 255).astype(np.uint8), in_a


def best_segment(labels: np.ndarray, truth: np.ndarray) -> np.ndarray:
    counts = np.bincount(labels[truth], minlength=int(labels.max()) + 1)
    counts[0] = 0
    return labels == counts.argmax() if counts.max() > 0 else np.zeros_like(truth)


def test_two_blobs_moving_apart_become_two_segments_and_background_none() -> None:
    left = np.zeros((H, W), bool)
    right = np.zeros((H, W), bool)
    left[80:160, 80:160] = True
    right[80:160, 160:240] = True  # touching: only the flow tells them apart
    flow = polar_flow(left, 5.0, 180.0) + polar_flow(right, 5.0, 0.0)
    labels = cluster_flow(flow)
    assert labels.dtype == np.uint16 and labels.shape == (H, W)
    assert labels.max() == 2
    assert not labels[~(left | right)].any()
    seg_l, seg_r = best_segment(labels, left), best_segment(labels, right)
    assert not np.array_equal(seg_l, seg_r)
    assert iou(seg_l, left) > 0.95 and iou(seg_r, right) > 0.95


def test_labels_are_ordered_by_area_and_small_segments_dropped() -> None:
    big, small, tiny = disc((80, 120), 50), disc((240, 120), 25), disc((240, 30), 6)
    flow = polar_flow(big, 4.0, 30.0) + polar_flow(small, 4.0, -90.0) + polar_flow(tiny, 4, 90)
    labels = cluster_flow(flow, min_area_px=200)
    assert labels.max() == 2
    assert labels[120, 80] == 1 and labels[120, 240] == 2
    assert not labels[tiny].any()


@pytest.mark.parametrize(
    ("angle_a", "angle_b", "n_segments"),
    [(179.0, -179.0, 1), (-1.0, 1.0, 1), (0.0, 90.0, 2), (170.0, -150.0, 2)],
)
def test_angle_criterion_wraps_around_pi(angle_a: float, angle_b: float, n_segments: int) -> None:
    a = np.zeros((H, W), bool)
    b = np.zeros((H, W), bool)
    a[80:160, 100:160] = True
    b[80:160, 160:220] = True  # adjacent halves of one rectangle
    flow = polar_flow(a, 3.0, angle_a) + polar_flow(b, 3.0, angle_b)
    labels = cluster_flow(flow, config=ClusterConfig(compensate_camera=False))
    assert labels.max() == n_segments
    assert (labels[a | b] > 0).mean() > 0.98


def test_magnitude_criterion_splits_equal_directions() -> None:
    a = np.zeros((H, W), bool)
    b = np.zeros((H, W), bool)
    a[80:160, 100:160] = True
    b[80:160, 160:220] = True
    flow = polar_flow(a, 3.0, 45.0) + polar_flow(b, 6.0, 45.0)
    assert cluster_flow(flow).max() == 2
    assert cluster_flow(flow, config=ClusterConfig(tau_m=3.5)).max() == 1


def test_a_relative_magnitude_bound_keeps_a_fast_rolling_body_whole() -> None:
    # A disc rolling fast: flow 12 px at its leading edge falling to 6 px at its trailing
    # edge, 6 px over 60 px, i.e. 0.4 px between lattice neighbours 4 px apart. Eq. (3)'s
    # fixed bound admits that, but not the 1.2 px steps of a flow field twice as steep.
    body = disc((W / 2, H / 2), 30)
    xx = np.mgrid[0:H, 0:W][1].astype(np.float32)
    flow = np.zeros((H, W, 2), np.float32)
    speed = 9.0 + 0.2 * (xx - W / 2)  # 3 px (trailing) to 15 px (leading)
    flow[..., 0] = np.where(body, speed, 0.0)
    steep = flow.copy()
    steep[..., 0] = np.where(body, 9.0 + 0.3 * (xx - W / 2), 0.0)  # 1.2 px per 4 px
    fixed = ClusterConfig(compensate_camera=False, second_pass_grid_step=None)
    assert cluster_flow(flow, config=fixed).max() == 1
    assert cluster_flow(steep, config=fixed).max() != 1  # cut into bands, or all noise
    relative = ClusterConfig(compensate_camera=False, second_pass_grid_step=None, tau_m_rel=0.1)
    whole = cluster_flow(steep, config=relative)
    assert whole.max() == 1 and (whole[body] > 0).mean() > 0.95
    with pytest.raises(ValueError, match="tau_m_rel"):
        ClusterConfig(tau_m_rel=-0.1)
    # The second pass on a lattice of stride 2 sees steps of 0.6 px: Eq. (3) as printed
    # holds between its neighbours, and the body is one cluster again.
    finer = cluster_flow(
        steep, config=ClusterConfig(compensate_camera=False, second_pass_grid_step=2)
    )
    assert finer.max() == 1 and (finer[body] > 0).mean() > 0.95


def test_the_second_pass_finds_a_thin_moving_object_and_keeps_the_first_pass_clusters() -> None:
    # A bar 4 px wide (880 px) is one lattice column at stride 4: each sample has 4
    # neighbours within tau_d, fewer than min_samples, so the first pass calls it noise.
    # At stride 2 it is two columns wide and dense enough.
    bar = np.zeros((H, W), bool)
    bar[10:230, 251:255] = True
    body = disc((110, 120), 45)
    flow = polar_flow(bar, 3.0, 90.0) + polar_flow(body, 4.0, 0.0)
    plain = ClusterConfig(compensate_camera=False, second_pass_grid_step=None)
    first = cluster_flow(flow, config=plain)
    assert first.max() == 1 and not first[bar].any()
    both = cluster_flow(flow, config=dataclasses.replace(plain, second_pass_grid_step=2))
    assert both.max() == 2
    np.testing.assert_array_equal(both == 1, first == 1)  # the first pass's cluster as it was
    assert iou(both == 2, bar) > 0.9
    # Isolated only: a second-pass cluster next to a first-pass one is dropped.
    near = polar_flow(bar, 3.0, 90.0) + polar_flow(disc((205, 120), 45), 4.0, 0.0)
    isolated = dataclasses.replace(plain, second_pass_grid_step=2, second_pass_isolated=True)
    assert cluster_flow(near, config=isolated).max() == 1
    assert (
        cluster_flow(near, config=dataclasses.replace(isolated, second_pass_isolated=False)).max()
        == 2
    )
    for bad in (0, 9):
        with pytest.raises(ValueError, match="second_pass_grid_step"):
            ClusterConfig(second_pass_grid_step=bad)


def test_the_second_pass_skips_only_leftovers_too_small_for_a_cluster() -> None:
    # Two bars of 480 px, 6 px apart (closer than tau_d = 8.5: DBSCAN can link them) hold
    # 960 px together: kept. The same bars 20 px apart, and a speck, cannot give a
    # cluster of 800 px: dropped before the second pass.
    from nudgeseg.perception.cluster import _linkable_parts

    near = np.zeros((H, W), bool)
    near[20:140, 40:44] = True
    near[20:140, 50:54] = True
    far = np.zeros((H, W), bool)
    far[20:140, 200:204] = True
    far[20:140, 224:228] = True
    speck = np.zeros((H, W), bool)
    speck[200:210, 100:110] = True
    kept = _linkable_parts(near | far | speck, tau_d=8.5, min_area=800)
    assert kept is not None
    np.testing.assert_array_equal(kept, near)
    assert _linkable_parts(far | speck, tau_d=8.5, min_area=800) is None


def test_neighbour_graph_is_exactly_the_conjunction_of_eqs_2_to_4() -> None:
    rng = np.random.default_rng(0)
    step = 4
    cfg = ClusterConfig(tau_d=10.0, tau_m=1.0, tau_a=0.5, min_samples=4)
    cells = rng.choice(20 * 20, size=150, replace=False)
    rows, cols = np.divmod(cells, 20)
    mag = rng.uniform(2, 4, rows.size)
    ang = rng.uniform(-np.pi, np.pi, rows.size)
    graph = neighbour_graph(rows, cols, mag, ang, step=step, config=cfg)

    xy = step * np.stack([cols, rows], axis=1).astype(float)
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    da = np.abs(ang[:, None] - ang[None])
    da = np.minimum(da, 2 * np.pi - da)
    brute = (dist < cfg.tau_d) & (np.abs(mag[:, None] - mag[None]) < cfg.tau_m) & (da <= cfg.tau_a)
    np.fill_diagonal(brute, False)
    stored = graph.toarray() > 0
    np.testing.assert_array_equal(stored, brute)
    np.testing.assert_allclose(graph.toarray()[brute], dist[brute])
    assert np.all(graph.diagonal() == 0) and graph.nnz == brute.sum() + rows.size

    # DBSCAN on the sparse graph equals DBSCAN on the dense matrix where non-neighbours
    # are infinitely far apart.
    sparse_labels = DBSCAN(eps=cfg.tau_d, min_samples=4, metric="precomputed").fit(graph)
    dense = np.where(brute, dist, 1e9)
    np.fill_diagonal(dense, 0.0)
    dense_labels = DBSCAN(eps=cfg.tau_d, min_samples=4, metric="precomputed").fit(dense)
    np.testing.assert_array_equal(
        sparse_labels.core_sample_indices_, dense_labels.core_sample_indices_
    )
    np.testing.assert_array_equal(sparse_labels.labels_ == -1, dense_labels.labels_ == -1)


def test_dbscan_on_the_graph_gives_the_labels_of_scikit_learns_fit() -> None:
    """The graph's rows are DBSCAN's neighbourhoods, so scikit-learn's expansion run on
    them directly gives what DBSCAN.fit gives: cluster numbers, border points, noise."""
    from nudgeseg.perception.cluster import _dbscan_fit, _dbscan_on_graph

    rng = np.random.default_rng(3)
    for trial in range(12):
        cfg = ClusterConfig(tau_d=10.0, tau_m=0.6, tau_a=0.4, min_samples=int(3 + trial % 6))
        cells = rng.choice(30 * 30, size=400, replace=False)
        rows, cols = np.divmod(cells, 30)
        # a few patches of similar motion among random ones: clusters, borders, noise
        mag = np.where(cols < 15, 3.0, 5.0) + rng.normal(0.0, 0.3, rows.size)
        ang = np.where(rows < 15, 0.2, 1.2) + rng.normal(0.0, 0.15, rows.size)
        graph = neighbour_graph(rows, cols, mag, ang, step=4, config=cfg)
        direct, fitted = _dbscan_on_graph(graph, cfg), _dbscan_fit(graph, cfg)
        np.testing.assert_array_equal(direct, fitted)
        assert direct.max() >= 1 and (direct == -1).any()  # several clusters, and noise


def test_homography_only_flow_yields_no_segments_and_object_on_top_is_found() -> None:
    hom = np.array([[1.0, 0.004, 2.0], [-0.003, 1.002, -1.5], [1e-5, -2e-5, 1.0]])
    drift = homography_flow(hom, (H, W))
    assert np.abs(drift).max() > 2.0  # a real drift: it would be clustered uncompensated
    residual, fitted = compensate_camera_motion(drift)
    assert np.abs(residual).max() < 0.05
    np.testing.assert_allclose(fitted, hom, atol=1e-4)
    assert cluster_flow(drift).max() == 0
    assert cluster_flow(drift, config=ClusterConfig(compensate_camera=False)).max() > 0

    obj = disc((200, 100), 35)
    flow = drift + polar_flow(obj, 6.0, 20.0)
    labels = cluster_flow(flow)
    assert labels.max() == 1
    assert iou(labels > 0, obj) > 0.95


def test_compensation_leaves_pure_object_motion_unchanged() -> None:
    obj = disc((160, 120), 50)
    flow = polar_flow(obj, 7.0, -60.0)
    residual, hom = compensate_camera_motion(flow, config=ClusterConfig())
    np.testing.assert_array_equal(hom, np.eye(3))
    np.testing.assert_array_equal(residual, flow)


def test_motion_mask_rejects_flow_that_the_images_contradict() -> None:
    """A flow that claims motion where the image did not change (a halo) is not motion."""
    rng = np.random.default_rng(0)
    img = texture(rng, (H, W), 1.5)
    claimed = disc((160, 120), 50)
    flow = polar_flow(claimed, 6.0, 0.0)
    assert not motion_mask(img, img.copy(), flow).any()
    assert motion_mask(img, img.copy(), flow, config=ClusterConfig(halo_removal=False))[
        claimed
    ].all()


def test_halo_removal_puts_the_mask_on_the_object() -> None:
    ious_on, ious_off = [], []
    dis = DISFlow(DISConfig(uncertainty="none"))
    for seed in range(2):
        a, b, truth = disc_pair(seed)
        flow = dis.estimate_images(a, b).flow
        on = segment_motion(a, b, flow)
        # "Off" is the plain flow-magnitude mask, unrefined (refinement alone also pulls
        # the segment back onto the disc).
        off = segment_motion(a, b, flow, config=ClusterConfig(halo_removal=False, refine_band_px=0))
        assert isinstance(on, MotionSegmentation)
        ious_on.append(iou(best_segment(on.labels, truth), truth))
        ious_off.append(iou(best_segment(off.labels, truth), truth))
        # Without halo removal the segment takes in table around the disc.
        assert (best_segment(off.labels, truth) & ~truth).sum() > 0.1 * truth.sum()
    assert min(ious_on) > 0.88
    assert np.mean(ious_on) > np.mean(ious_off) + 0.03
    assert all(x > y for x, y in zip(ious_on, ious_off, strict=True))


def test_segment_motion_under_camera_drift_finds_only_the_object() -> None:
    a, b, truth = disc_pair(3, sigma=2.0, shift=(6, -3))
    hom = np.array([[1.0, 0.002, 1.5], [-0.002, 1.0, -1.0], [0.0, 0.0, 1.0]])
    b = cv2.warpPerspective(b, hom, (W, H), borderMode=cv2.BORDER_REFLECT)
    flow = DISFlow(DISConfig(uncertainty="none")).estimate_images(a, b).flow
    seg = segment_motion(a, b, flow)
    induced_error = homography_flow(seg.homography, (H, W)) - homography_flow(hom, (H, W))
    assert np.abs(induced_error).max() < 0.25
    assert seg.labels.max() == 1
    assert iou(seg.labels > 0, truth) > 0.85
    # The table's drift is gone from the residual flow.
    table = ~cv2.dilate(truth.view(np.uint8), np.ones((31, 31), np.uint8)).astype(bool)
    assert np.median(np.linalg.norm(seg.residual_flow[table], axis=1)) < 0.2


def test_refine_segments_grows_a_shrunken_segment_to_the_object() -> None:
    a, b, truth = disc_pair(1)
    flow = np.zeros((H, W, 2), np.float32)
    flow[truth] = (8, 3)
    core = cv2.erode(truth.view(np.uint8), np.ones((15, 15), np.uint8)).astype(np.uint16)
    refined = refine_segments(a, b, flow, core)
    assert iou(refined > 0, truth) > iou(core > 0, truth) + 0.1
    assert iou(refined > 0, truth) > 0.9


def test_refinement_keeps_a_face_that_moved_differently_from_the_rest() -> None:
    # A body whose lower quarter moved 3 px less than the rest (a rock tilting under the
    # tool): the first affine motion explains only the rest; the second motion (an
    # option, off by default), fitted to what the first leaves out, keeps the face.
    rng = np.random.default_rng(4)
    bg, obj = texture(rng, (H, W), 1.5), texture(rng, (H, W), 1.5)
    body = disc((W / 2, H / 2), 45)
    face = body & (np.arange(H)[:, None] > H / 2 + 22)
    rest = body & ~face
    a = np.where(body, obj, bg)
    b = bg.copy()
    flow = np.zeros((H, W, 2), np.float32)
    for part, (dx, dy) in ((rest, (8, 3)), (face, (5, 3))):
        moved = np.roll(part, (dy, dx), axis=(0, 1))
        b[moved] = np.roll(obj, (dy, dx), axis=(0, 1))[moved]
        flow[part] = (dx, dy)
    labels = body.astype(np.uint16)
    one = refine_segments(a, b, flow, labels, config=ClusterConfig(refine_second_motion=False))
    two = refine_segments(a, b, flow, labels, config=ClusterConfig(refine_second_motion=True))
    assert (one[face] > 0).mean() < 0.5  # the single motion cuts the face off
    assert (two[face] > 0).mean() > 0.9
    assert iou(two > 0, body) > 0.9
    assert not two[~cv2.dilate(body.view(np.uint8), np.ones((7, 7), np.uint8)).view(bool)].any()


def test_cluster_inputs_are_validated() -> None:
    flow = np.zeros((H, W, 2), np.float32)
    flow[3, 4, 0] = np.nan
    with pytest.raises(ValueError, match="flow has 1 non-finite"):
        cluster_flow(flow)
    with pytest.raises(ValueError, match=r"flow must have shape \(H, W, 2\)"):
        cluster_flow(np.zeros((H, W, 3), np.float32))
    with pytest.raises(ValueError, match="valid must have dtype bool"):
        cluster_flow(np.zeros((H, W, 2), np.float32), valid=np.ones((H, W), np.uint8))
    img = np.zeros((H, W), np.uint8)
    with pytest.raises(ValueError, match="moving_image must have spatial shape"):
        segment_motion(img, img[:, :-1], np.zeros((H, W, 2), np.float32))
    with pytest.raises(ValueError, match="reference_image must be non-empty"):
        segment_motion(img[:0], img[:0], np.zeros((0, W, 2), np.float32))
    with pytest.raises(ValueError, match="flow must have spatial shape"):
        motion_mask(img, img, np.zeros((H, W - 1, 2), np.float32))
    with pytest.raises(ValueError, match="tau_d must exceed grid_step"):
        ClusterConfig(tau_d=4.0, grid_step=4)
    with pytest.raises(ValueError, match="patch_radius_px"):
        ClusterConfig(patch_radius_px=-1)


def test_no_motion_gives_empty_labels() -> None:
    img = texture(np.random.default_rng(5), (H, W), 2.0)
    seg = segment_motion(img, img.copy(), np.zeros((H, W, 2), np.float32))
    assert seg.labels.dtype == np.uint16 and not seg.labels.any() and not seg.moving.any()


def _plain(**kwargs: object) -> ClusterConfig:
    """Flow-magnitude mask, no photometric tests: the images do not matter."""
    return ClusterConfig(halo_removal=False, refine_band_px=0, **kwargs)  # type: ignore[arg-type]


def test_a_cluster_of_two_blended_motions_is_split_at_the_blend() -> None:
    # Two touching boxes, one moving right, one moving down, with the flow blended
    # linearly across a 32 px band between them, as a dense flow smears a motion edge:
    # DBSCAN chains through the band, the affine test cuts the cluster in two.
    flow = np.zeros((H, W, 2), np.float32)
    left, right = np.zeros((H, W), bool), np.zeros((H, W), bool)
    left[70:170, 60:160] = True
    right[70:170, 160:260] = True
    xs = np.arange(W, dtype=np.float32)
    t = np.clip((xs - 144.0) / 32.0, 0.0, 1.0)[None, :].repeat(H, 0)
    both = left | right
    flow[..., 0][both] = (8.0 * (1 - t))[both]
    flow[..., 1][both] = (8.0 * t)[both]
    img = np.zeros((H, W), np.uint8)
    unsplit = segment_motion(img, img, flow, config=_plain(max_motions=1)).labels
    assert unsplit.max() == 1
    labels = segment_motion(img, img, flow, config=_plain()).labels
    assert labels.max() == 2
    for truth in (left, right):
        assert iou(best_segment(labels, truth), truth) > 0.85


def test_one_rotating_body_is_not_split() -> None:
    # A rigid rotation by 4 degrees about the box centre is one affine motion, although
    # its flow direction varies across the box by far more than tau_a.
    flow = np.zeros((H, W, 2), np.float32)
    box = np.zeros((H, W), bool)
    box[60:180, 80:240] = True
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    a = np.deg2rad(4.0)
    cx, cy = 160.0, 120.0
    dx = (np.cos(a) - 1) * (xx - cx) - np.sin(a) * (yy - cy) + 3.0
    dy = np.sin(a) * (xx - cx) + (np.cos(a) - 1) * (yy - cy)
    flow[box] = np.stack([dx, dy], -1)[box]
    img = np.zeros((H, W), np.uint8)
    labels = segment_motion(img, img, flow, config=_plain(tau_a=np.pi)).labels
    assert labels.max() == 1
    assert iou(labels == 1, box) > 0.95


def test_parts_of_a_cluster_that_do_not_touch_become_separate_segments() -> None:
    # Two boxes moving alike, 2 px apart: their nearest grid points are 8 px apart,
    # closer than tau_d, so DBSCAN joins them into one cluster, but no moving pixel
    # connects them.
    a, b = np.zeros((H, W), bool), np.zeros((H, W), bool)
    a[80:160, 60:150] = True
    b[80:160, 152:242] = True
    flow = polar_flow(a | b, 6.0, 20.0)
    img = np.zeros((H, W), np.uint8)
    labels = segment_motion(img, img, flow, config=_plain()).labels
    assert labels.max() == 2
    assert iou(best_segment(labels, a), a) > 0.9 and iou(best_segment(labels, b), b) > 0.9
    # Switched off (not in the paper), the two pieces stay one segment.
    joined = segment_motion(img, img, flow, config=_plain(split_disconnected=False)).labels
    assert joined.max() == 1 and iou(joined == 1, a | b) > 0.9


def test_a_given_homography_replaces_the_fit() -> None:
    # Camera drift as a pure translation of 2 px; the object moves 8 px more.
    obj = disc((160, 120), 40)
    flow = np.full((H, W, 2), 2.0, np.float32)
    flow[obj] += (8.0, 0.0)
    img = np.zeros((H, W), np.uint8)
    shift = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, 2.0], [0.0, 0.0, 1.0]])
    seg = segment_motion(img, img, flow, homography=shift, config=_plain())
    np.testing.assert_allclose(seg.homography, shift)
    assert iou(seg.labels > 0, obj) > 0.9
    np.testing.assert_allclose(seg.residual_flow[obj].mean(axis=0), (8.0, 0.0), atol=1e-4)
    # Without compensation the whole table would move and be one segment.
    none = segment_motion(img, img, flow, homography=np.eye(3), config=_plain())
    assert (none.labels > 0).mean() > 0.9
    with pytest.raises(ValueError, match="homography"):
        segment_motion(img, img, flow, homography=np.eye(2))
