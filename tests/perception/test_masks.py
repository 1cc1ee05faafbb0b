"""Tests of mask propagation, Algorithm 1 and hypothesis comparison (Sec. II-B-2, II-C)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nudgeseg.perception import masks
from nudgeseg.perception.masks import (
    MaskConfig,
    MotionEvidence,
    Refinement,
    SegmentEvent,
    SegmentHistory,
    forward_map,
    iou_matrix,
    join_convex,
    mean_iou,
    merge_by_motion,
    overlap_matrix,
    relabel_sequential,
    rim_contact,
    solidity,
    warp_flow,
    warp_labels,
    warp_mask,
)

H, W = 100, 140
CFG = MaskConfig(tau_h=0.5, open_radius_px=2)
AREA = 50  # the smallest object of these small test frames, pixels


def refine_hypothesis(*args, **kwargs):  # type: ignore[no-untyped-def]
    kwargs.setdefault("min_area_px", AREA)
    return masks.refine_hypothesis(*args, **kwargs)


def refine(*args, **kwargs):  # type: ignore[no-untyped-def]
    kwargs.setdefault("min_area_px", AREA)
    return masks.refine(*args, **kwargs)


def regularize(*args, **kwargs):  # type: ignore[no-untyped-def]
    kwargs.setdefault("min_area_px", AREA)
    return masks.regularize(*args, **kwargs)


def _box(r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[r0:r1, c0:c1] = True
    return m


def _labels(*masks: np.ndarray) -> np.ndarray:
    out = np.zeros((H, W), np.uint16)
    for k, m in enumerate(masks, start=1):
        out[m] = k
    return out


def _const_flow(dx: float, dy: float) -> np.ndarray:
    f = np.zeros((H, W, 2), np.float32)
    f[..., 0], f[..., 1] = dx, dy
    return f


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


# ------------------------------------------------------------------------ warping


def test_warp_labels_moves_a_square_by_a_known_flow() -> None:
    labels = _labels(_box(20, 40, 30, 50))
    out = warp_labels(labels, _const_flow(7.0, -5.0))
    np.testing.assert_array_equal(out, _labels(_box(15, 35, 37, 57)))
    assert out.dtype == np.uint16
    # Sub-pixel flow goes to the nearest pixel.
    out = warp_labels(labels, _const_flow(2.4, 1.6))
    np.testing.assert_array_equal(out, _labels(_box(22, 42, 32, 52)))


def test_warp_labels_moves_only_by_the_flow_at_each_pixel_and_crops() -> None:
    a, b = _box(20, 40, 10, 30), _box(20, 40, 60, 80)
    flow = np.zeros((H, W, 2), np.float32)
    flow[a] = (-15.0, 0.0)  # a leaves the image on the left
    out = warp_labels(_labels(a, b), flow)
    np.testing.assert_array_equal(out == 2, b)
    np.testing.assert_array_equal(out == 1, _box(20, 40, 0, 15))


def test_warp_labels_fills_splatting_holes_of_a_stretching_flow() -> None:
    labels = _labels(_box(30, 60, 40, 70))
    cols = np.arange(W, dtype=np.float32)[None, :]
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 0.3 * (cols - 55.0)  # stretches by 1.3 around u = 55
    raw = warp_labels(labels, flow, close_radius_px=0)
    filled = warp_labels(labels, flow, close_radius_px=1)
    expected = _box(30, 60, int(np.ceil(55 - 1.3 * 15)), int(55 + 1.3 * 15) + 1)
    assert (raw[expected] == 0).sum() > 50, "splatting alone leaves holes"
    # Closing fills them, except in the outermost rows (a radius-1 disk is a cross).
    assert (filled[31:59, 37:73] == 1).all(), "closing fills them"
    assert _iou(filled == 1, expected) > 0.95


def test_a_forward_map_warps_as_the_flow_it_was_made_from() -> None:
    """One map per step serves every warp: the same labels and masks as the flow
    itself, collisions included, and the closing of splat holes."""
    rng = np.random.default_rng(3)
    flow = rng.normal(0.0, 0.6, (H, W, 2)).astype(np.float32)
    flow[20:60, 30:80] += (6.3, -2.4)  # one body slides over the other
    lab = _labels(_box(20, 60, 30, 80), _box(40, 90, 80, 120))
    fmap = forward_map(flow)
    for close in (0, 1, 2):
        by_flow = warp_labels(lab, flow, close_radius_px=close)
        np.testing.assert_array_equal(warp_labels(lab, fmap, close_radius_px=close), by_flow)
        np.testing.assert_array_equal(
            warp_mask(lab == 2, fmap, close_radius_px=close),
            warp_mask(lab == 2, flow, close_radius_px=close),
        )
    # Where both land, the faster body wins, as it did without the map.
    both = warp_mask(lab == 1, fmap, close_radius_px=0) & warp_mask(
        lab == 2, fmap, close_radius_px=0
    )
    assert both.sum() > 30 and (warp_labels(lab, fmap, close_radius_px=0)[both] == 1).all()
    with pytest.raises(ValueError, match=r"forward map has shape \(100, 140\)"):
        warp_labels(lab[:50], fmap)


def test_warp_flow_puts_each_vector_where_it_points() -> None:
    flow = _const_flow(3.0, 0.0)
    moved, valid = warp_flow(flow)
    assert not valid[:, :3].any() and valid[:, 3:].all()
    np.testing.assert_array_equal(moved[valid], np.tile([3.0, 0.0], (int(valid.sum()), 1)))


# ------------------------------------------------------------------- comparisons


def test_mean_iou_identical_disjoint_permuted_and_extra() -> None:
    a, b, c = _box(10, 30, 10, 30), _box(10, 30, 50, 70), _box(60, 90, 10, 40)
    h1 = _labels(a, b)
    assert mean_iou(h1, h1) == 1.0
    assert mean_iou(h1, _labels(c)) == 0.0
    assert mean_iou(h1, _labels(b, a)) == 1.0  # label values do not matter
    assert mean_iou(h1, _labels(a, b, c)) == pytest.approx(2.0 / 3.0)  # extra segment = 0
    empty = np.zeros((H, W), np.uint16)
    assert mean_iou(empty, empty) == 1.0 and mean_iou(h1, empty) == 0.0
    shifted = _labels(_box(10, 30, 15, 35))
    assert mean_iou(_labels(a), shifted) == pytest.approx(300 / 500)
    iou, la, lb = iou_matrix(h1, _labels(b))
    assert (la, lb) == ([1, 2], [1]) and iou[1, 0] == 1.0 and iou[0, 0] == 0.0


def test_iou_and_overlap_matrices_differ_only_in_the_denominator() -> None:
    a = _labels(_box(0, 10, 0, 10), _box(50, 60, 50, 60))  # 100 px each
    b = _labels(_box(0, 10, 5, 25))  # 200 px, shares 50 px with a's first segment
    iou, la, lb = iou_matrix(a, b)
    ov, la2, lb2 = overlap_matrix(a, b)
    assert (la, lb) == (la2, lb2) == ([1, 2], [1])
    np.testing.assert_allclose(iou, [[50 / 250], [0.0]])
    np.testing.assert_allclose(ov, [[50 / 100], [0.0]])


def test_overlap_is_relative_to_the_smaller_mask() -> None:
    big, small = _box(10, 50, 10, 50), _box(20, 30, 20, 30)
    ov, _, _ = overlap_matrix(_labels(big), _labels(small))
    assert ov[0, 0] == 1.0


def test_relabel_sequential_keeps_order() -> None:
    labels = np.zeros((H, W), np.uint16)
    labels[:5], labels[10:15], labels[20:25] = 7, 3, 12
    out = relabel_sequential(labels)
    assert set(np.unique(out)) == {0, 1, 2, 3}
    assert out[0, 0] == 2 and out[10, 0] == 1 and out[20, 0] == 3


# ------------------------------------------------------------------- Algorithm 1


def test_matching_cluster_updates_the_segment() -> None:
    old = _box(20, 50, 20, 50)
    new = _box(22, 52, 22, 52)  # the same object, measured again after it moved
    ref = refine_hypothesis(_labels(old), _labels(new), config=CFG, step=3)
    np.testing.assert_array_equal(ref.labels == 1, new)  # the 2-px rim is opened away
    (e,) = ref.events
    assert (e.action, e.parents, e.cluster, e.step, e.area) == ("updated", (1,), 1, 3, 900)


def test_uncovered_part_that_did_not_move_is_split_off() -> None:
    left, right = _box(20, 50, 20, 50), _box(20, 50, 50, 80)
    propagated = _labels(left | right)  # an under-segmented pair
    clusters = _labels(left)  # the next nudge moved only the left object
    ref = refine_hypothesis(propagated, clusters, config=CFG)
    assert ref.labels.max() == 2
    np.testing.assert_array_equal(ref.labels == 1, left)
    # The remainder is opened (radius 2), which only rounds its four corners.
    assert ((ref.labels == 2) <= right).all() and (right & (ref.labels != 2)).sum() <= 12
    assert [(e.action, e.parents) for e in ref.events] == [("updated", (1,)), ("split", (1,))]

    # With the flow: the left object moved 6 px, the right one not at all -> split too.
    flow = np.zeros((H, W, 2), np.float32)
    flow[left] = (6.0, 0.0)
    out = refine(propagated, clusters, config=CFG, flow=flow)
    assert out.max() == 2 and _iou(out == 2, right) > 0.98


def test_uncovered_part_that_moved_with_the_cluster_stays() -> None:
    left, right = _box(20, 50, 20, 50), _box(20, 50, 50, 80)
    hole = _box(30, 36, 30, 36)
    flow = np.zeros((H, W, 2), np.float32)
    flow[left | right] = (6.0, 0.0)
    # The clustering caught only the left part (with a hole) of an object that moved whole.
    out = refine(_labels(left | right), _labels(left & ~hole), config=CFG, flow=flow)
    assert out.max() == 1
    np.testing.assert_array_equal(out == 1, left | right)
    # As printed (moved_with off): the uncovered right part is split off all the same.
    printed = dataclasses.replace(CFG, moved_with=False)
    out = refine(_labels(left | right), _labels(left & ~hole), config=printed, flow=flow)
    assert out.max() == 2 and _iou(out == 2, right) > 0.98


def test_cluster_overlapping_nothing_is_new_and_untouched_segments_are_kept() -> None:
    old_a, old_b = _box(10, 40, 10, 40), _box(60, 90, 10, 40)
    fresh = _box(20, 50, 90, 120)
    ref = refine_hypothesis(_labels(old_a, old_b), _labels(fresh), config=CFG)
    np.testing.assert_array_equal(ref.labels == 1, old_a)
    np.testing.assert_array_equal(ref.labels == 2, old_b)
    np.testing.assert_array_equal(ref.labels == 3, fresh)
    assert [e.action for e in ref.events] == ["kept", "kept", "created"]
    assert ref.events[2].parents == ()


def test_weak_overlap_creates_a_segment_that_takes_its_pixels() -> None:
    old = _box(20, 50, 20, 50)
    fresh = _box(20, 50, 44, 80)  # overlaps old by 6/30 of the smaller mask < τ_H
    ref = refine_hypothesis(_labels(old), _labels(fresh), config=CFG)
    np.testing.assert_array_equal(ref.labels == 1, old & ~fresh)
    np.testing.assert_array_equal(ref.labels == 2, fresh)
    assert [e.action for e in ref.events] == ["kept", "created"]


def test_cluster_spanning_two_known_segments_does_not_merge_them() -> None:
    a, b = _box(20, 50, 20, 50), _box(20, 50, 50, 80)
    cluster = _box(18, 52, 18, 82)  # both pushed together this time
    ref = refine_hypothesis(_labels(a, b), _labels(cluster), config=CFG)
    assert ref.labels.max() == 2
    # Each keeps its own pixels plus the cluster's pixels nearest to it.
    assert (ref.labels[a] == 1).all() and (ref.labels[b] == 2).all()
    assert _iou(ref.labels == 1, a) > 0.8 and _iou(ref.labels == 2, b) > 0.8
    assert ((ref.labels > 0) == cluster).all()
    assert [(e.action, e.parents) for e in ref.events] == [("updated", (1,)), ("updated", (2,))]
    # As printed (divide_clusters off): the cluster updates the segment it overlaps most
    # (a tie here, so the lower label) and takes all its pixels; b keeps nothing.
    printed = dataclasses.replace(CFG, divide_clusters=False)
    ref = refine_hypothesis(_labels(a, b), _labels(cluster), config=printed)
    np.testing.assert_array_equal(ref.labels, _labels(cluster))
    assert [(e.action, e.parents) for e in ref.events] == [("updated", (1,))]


def test_cluster_does_not_absorb_a_solid_part_of_another_segment() -> None:
    a, b, c = _box(20, 50, 10, 40), _box(20, 50, 40, 70), _box(20, 50, 70, 100)
    # Segment 2 is an under-segmented pair b + c; the nudge moved a and b together.
    ref = refine_hypothesis(_labels(a, b | c), _labels(a | b), config=CFG)
    assert ref.labels.max() == 3
    assert _iou(ref.labels == 1, a) == 1.0
    assert _iou(ref.labels == 2, b) == 1.0
    assert _iou(ref.labels == 3, c) > 0.98  # opened remainder: rounded corners only
    assert [(e.action, e.parents) for e in ref.events] == [
        ("updated", (1,)),
        ("updated", (2,)),
        ("split", (2,)),
    ]


def test_two_clusters_in_one_segment_split_it() -> None:
    left, right = _box(20, 50, 20, 50), _box(20, 50, 50, 80)
    ref = refine_hypothesis(_labels(left | right), _labels(left, right), config=CFG)
    assert ref.labels.max() == 2
    assert sorted(e.action for e in ref.events) == ["split", "updated"]
    assert all(e.parents == (1,) for e in ref.events)


def test_small_clusters_and_remainders_are_dropped() -> None:
    old = _box(20, 50, 20, 50)
    speck = _box(70, 75, 100, 105)  # 25 px < min_area_px
    out = refine(_labels(old), _labels(speck), config=CFG)
    np.testing.assert_array_equal(out, _labels(old))


def test_history_follows_a_segment_to_the_step_that_created_it() -> None:
    history = SegmentHistory()
    left, right = _box(20, 50, 20, 50), _box(20, 50, 50, 80)
    empty = np.zeros((H, W), np.uint16)
    r0 = refine_hypothesis(empty, _labels(left | right), config=CFG, step=0)
    r1 = refine_hypothesis(r0.labels, _labels(left), config=CFG, step=1)
    history.add(r0.events)
    history.add(r1.events)
    assert [e.action for e in history.at(1)] == ["updated", "split"]
    origin = history.origin(1, 2)
    assert origin is not None and (origin.step, origin.action) == (0, "created")
    assert history.origin(1, 99) is None


@pytest.mark.parametrize(
    ("propagated", "clusters", "name"),
    [
        (np.zeros((H, W), np.uint16), np.zeros((H, W + 1), np.uint16), "new_clusters"),
        (-np.ones((H, W), np.int32), np.zeros((H, W), np.uint16), "propagated"),
        (np.zeros((H, W), np.float32), np.zeros((H, W), np.uint16), "propagated"),
        (np.zeros((H, W, 1), np.uint16), np.zeros((H, W), np.uint16), "propagated"),
    ],
)
def test_refine_bad_inputs_name_the_argument(propagated, clusters, name) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=name):
        refine(propagated, clusters)


def test_other_bad_inputs_name_the_argument() -> None:
    labels = _labels(_box(20, 50, 20, 50))
    bad_flow = _const_flow(1.0, 0.0)
    bad_flow[5, 5, 0] = np.nan
    with pytest.raises(ValueError, match="flow"):
        warp_labels(labels, bad_flow)
    with pytest.raises(ValueError, match="flow"):
        warp_labels(labels, np.zeros((H, W, 3), np.float32))
    with pytest.raises(ValueError, match="flow"):
        refine(labels, labels, flow=bad_flow)
    with pytest.raises(ValueError, match="labels_b"):
        mean_iou(labels, labels[:-1])
    with pytest.raises(ValueError, match="tau_h"):
        MaskConfig(tau_h=1.5)


# ------------------------------------------- remainders, merging, regularisation


def test_uncovered_part_with_unreliable_flow_stays_with_its_segment() -> None:
    left, right = _box(20, 50, 20, 50), _box(20, 50, 50, 80)
    flow = np.zeros((H, W, 2), np.float32)
    flow[left] = (6.0, 0.0)
    # The flow on the right part failed (say, its round trip missed): no evidence that
    # it did not move with the left, so it is not split off.
    valid = ~right
    out = refine(_labels(left | right), _labels(left), config=CFG, flow=flow, flow_valid=valid)
    assert out.max() == 1
    np.testing.assert_array_equal(out == 1, left | right)
    # With the same flow marked valid, the static right part is split off.
    assert refine(_labels(left | right), _labels(left), config=CFG, flow=flow).max() == 2


def test_uncovered_part_that_rotated_with_the_cluster_stays() -> None:
    body = _box(20, 60, 20, 100)
    covered = _box(20, 60, 20, 60)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    a = np.deg2rad(6.0)
    flow = np.zeros((H, W, 2), np.float32)
    # Rotation about the body's left end: the uncovered right end moves 3x the covered
    # part's median flow and in another direction, as the cluster's affine motion says.
    flow[..., 0] = (np.cos(a) - 1) * (xx - 20) - np.sin(a) * (yy - 40)
    flow[..., 1] = np.sin(a) * (xx - 20) + (np.cos(a) - 1) * (yy - 40)
    out = refine(_labels(body), _labels(covered), config=CFG, flow=flow)
    assert out.max() == 1
    np.testing.assert_array_equal(out == 1, body)


def _created(labels: np.ndarray) -> Refinement:
    events = tuple(
        SegmentEvent(
            label=k, action="created", parents=(), cluster=k, area=int((labels == k).sum())
        )
        for k in range(1, int(labels.max()) + 1)
    )
    return Refinement(labels=labels.astype(np.uint16), events=events)


def test_two_halves_of_one_rigid_motion_merge() -> None:
    top, bottom = _box(20, 45, 30, 90), _box(45, 70, 30, 90)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    a = np.deg2rad(5.0)
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 4.0 + (np.cos(a) - 1) * (xx - 60) - np.sin(a) * (yy - 45)
    flow[..., 1] = np.sin(a) * (xx - 60) + (np.cos(a) - 1) * (yy - 45)
    merged, ev = merge_by_motion(_created(_labels(top, bottom)), flow, config=CFG)
    assert merged.labels.max() == 1
    np.testing.assert_array_equal(merged.labels == 1, top | bottom)
    assert merged.events[0].area == int((top | bottom).sum())
    assert not ev.distinct


def test_two_parts_of_a_body_whose_flow_is_not_affine_merge_with_the_seam_band() -> None:
    """One body, cut at x = 60, whose flow grows with the square of x (not affine): each
    part's affine model of its whole interior misses at the cut, by more than the
    one-body bound, so by default the parts stay apart (no evidence either way). Models
    fitted within seam_band_px of the cut agree there, and the parts merge."""
    left, right = _box(20, 60, 20, 60), _box(20, 60, 60, 110)
    xx = np.mgrid[0:H, 0:W][1].astype(np.float32)
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 2.0 + 0.01 * (xx - 20) ** 2
    whole, ev = merge_by_motion(_created(_labels(left, right)), flow, config=CFG)
    assert whole.labels.max() == 2 and not ev.is_distinct(1, 2)
    band = dataclasses.replace(CFG, seam_band_px=12)
    seam, _ = merge_by_motion(_created(_labels(left, right)), flow, config=band)
    assert seam.labels.max() == 1
    np.testing.assert_array_equal(seam.labels == 1, left | right)
    with pytest.raises(ValueError, match="seam_band_px"):
        MaskConfig(seam_band_px=0)


def test_join_convex_joins_the_parts_of_a_convex_whole_unless_the_nudges_kept_them_apart() -> None:
    """A can lying on its side, cut into its lid (an ellipse) and its label (a rectangle
    the lid bites into): the union is convex, more than either part, so the two segments
    are joined. Two boxes of different heights side by side make an L: kept apart.
    Strong evidence of two bodies, or weak evidence of a whole nudge, keeps even the
    can's parts apart; off (None) nothing changes."""
    yy, xx = np.mgrid[0:H, 0:W]
    lid = ((yy - 40) / 20.0) ** 2 + ((xx - 30) / 10.0) ** 2 <= 1
    label = _box(20, 61, 30, 100) & ~lid
    cut = _labels(lid, label)
    cfg = dataclasses.replace(CFG, join_solidity=0.85)
    joined = join_convex(cut, MotionEvidence(), config=cfg)
    assert joined.max() == 1
    np.testing.assert_array_equal(joined == 1, lid | label)
    low, high = _box(40, 60, 20, 50), _box(10, 60, 50, 80)
    ell = _labels(low, high)
    assert solidity(low | high) < 0.85 < min(solidity(low), solidity(high))
    np.testing.assert_array_equal(join_convex(ell, MotionEvidence(), config=cfg), ell)
    for ev in (
        MotionEvidence(distinct={(1, 2)}),
        MotionEvidence(history={1: (1,), 2: (0,)}, n_nudges=1),
        MotionEvidence(apart={(1, 2): 1.0}),
    ):
        np.testing.assert_array_equal(join_convex(cut, ev, config=cfg), cut)
    assert join_convex(cut, MotionEvidence(apart={(1, 2): 0.5}), config=cfg).max() == 1
    off = dataclasses.replace(CFG, join_solidity=None)
    np.testing.assert_array_equal(join_convex(cut, MotionEvidence(), config=off), cut)
    with pytest.raises(ValueError, match="join_solidity"):
        MaskConfig(join_solidity=1.5)


def test_join_contact_joins_a_ragged_sliver_lying_along_its_object_but_not_a_neighbour() -> None:
    """A box whose top edge the clustering cut off as a ragged sliver (a 2 px strip with
    teeth), the two seen moving in the same nudge: the union is less convex than the
    box, so the solidity rule leaves them apart, but most of the sliver's rim lies along
    the box, so join_contact joins them. Not without a nudge that moved both, nor with
    any evidence of two bodies. Two boxes side by side (an L) touch along one side of
    the smaller: kept apart."""
    body = _box(20, 60, 20, 80)
    sliver = _box(18, 20, 20, 80)
    for c in range(20, 80, 6):
        sliver[14:18, c : c + 3] = True
    cut = _labels(body, sliver)
    solid = dataclasses.replace(CFG, join_solidity=0.85)
    assert solidity(body | sliver) < solidity(body)  # the solidity rule fails ...
    np.testing.assert_array_equal(join_convex(cut, MotionEvidence(), config=solid), cut)
    assert rim_contact(body, sliver, reach_px=CFG.adjacency_px) >= 0.5  # ... contact holds
    cfg = dataclasses.replace(solid, join_contact=0.4)
    together = MotionEvidence(history={1: (0, 1), 2: (-1, 1)}, n_nudges=2)
    assert solidity(body | sliver) >= cfg.join_contact_solidity
    joined = join_convex(cut, together, config=cfg)
    assert joined.max() == 1
    np.testing.assert_array_equal(joined == 1, body | sliver)
    low, high = _box(40, 60, 20, 50), _box(10, 60, 50, 80)
    assert rim_contact(low, high, reach_px=CFG.adjacency_px) < 0.4
    ell = _labels(low, high)
    np.testing.assert_array_equal(join_convex(ell, together, config=cfg), ell)
    for ev in (
        MotionEvidence(),  # never seen moving in one nudge
        MotionEvidence(history={1: (1, 1), 2: (0, 1)}, n_nudges=2),
        MotionEvidence(distinct={(1, 2)}, history=together.history, n_nudges=2),
        MotionEvidence(apart={(1, 2): 1.0}, history=together.history, n_nudges=2),
    ):
        np.testing.assert_array_equal(join_convex(cut, ev, config=cfg), cut)
    # the addition switched off (join_solidity None) switches the contact rule off too
    off = dataclasses.replace(cfg, join_solidity=None)
    np.testing.assert_array_equal(join_convex(cut, together, config=off), cut)
    assert rim_contact(np.zeros((H, W), bool), body, reach_px=3) == 0.0
    with pytest.raises(ValueError, match="join_contact"):
        MaskConfig(join_contact=0.0)


def test_join_edge_joins_an_object_cut_where_the_image_shows_no_edge() -> None:
    """An L-shaped object of one uniform grey on a textured table, cut into its two
    arms: the union is too concave for the solidity rule, but the cut crosses no image
    edge while both arms' rims lie on the table's edge, and the arms moved together in
    a nudge, so join_edge_grad joins them. The same L made of two objects of different
    greys (an edge along the cut) stays apart, as do the arms with evidence of two
    bodies, never seen moving together, seen together less often than
    join_edge_together asks, or without the image."""
    rng = np.random.default_rng(3)
    table = rng.integers(0, 256, (H, W)).astype(np.uint8)
    low, high = _box(40, 60, 20, 50), _box(10, 60, 50, 80)
    cut = _labels(low, high)
    one = table.copy()
    one[low | high] = 120
    two = one.copy()
    two[high] = 170
    together = MotionEvidence(history={1: (1, 0, 1), 2: (1, -1, 1)}, n_nudges=3)
    solid = dataclasses.replace(CFG, join_solidity=0.85, join_edge_grad=None)
    assert solidity(low | high) < 0.85
    np.testing.assert_array_equal(join_convex(cut, together, config=solid, image=one), cut)
    cfg = dataclasses.replace(solid, join_edge_grad=3.0)
    joined = join_convex(cut, together, config=cfg, image=one)
    assert joined.max() == 1
    np.testing.assert_array_equal(joined == 1, low | high)
    np.testing.assert_array_equal(join_convex(cut, together, config=cfg, image=two), cut)
    np.testing.assert_array_equal(join_convex(cut, together, config=cfg), cut)
    for kept in (
        MotionEvidence(distinct={(1, 2)}, history=together.history, n_nudges=3),
        MotionEvidence(history={1: (1, 0, 1), 2: (-1, -1, -1)}, n_nudges=3),
    ):
        np.testing.assert_array_equal(join_convex(cut, kept, config=cfg, image=one), cut)
    twice = dataclasses.replace(cfg, join_edge_together=3)
    np.testing.assert_array_equal(join_convex(cut, together, config=twice, image=one), cut)
    # the weaker rim's gradient bounds the cut's too: on a blank table nothing joins
    blank = np.full((H, W), 120, np.uint8)
    np.testing.assert_array_equal(join_convex(cut, together, config=cfg, image=blank), cut)
    with pytest.raises(ValueError, match=r"image has shape \(10, 10\)"):
        join_convex(cut, together, config=cfg, image=np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="join_edge_grad"):
        MaskConfig(join_edge_grad=0.0)
    with pytest.raises(ValueError, match="join_edge_together"):
        MaskConfig(join_edge_together=-1)


def test_neighbours_that_moved_differently_stay_apart_for_good() -> None:
    a, b = _box(20, 60, 20, 60), _box(20, 60, 60, 100)
    flow = np.zeros((H, W, 2), np.float32)
    flow[a] = (6.0, 0.0)
    flow[b] = (2.0, 3.0)
    step1, ev = merge_by_motion(_created(_labels(a, b)), flow, config=CFG)
    assert step1.labels.max() == 2 and ev.is_distinct(1, 2)
    # Next nudge: both pushed together, exactly alike. The evidence comes along through
    # the parents and keeps them apart.
    together = np.zeros((H, W, 2), np.float32)
    together[a | b] = (5.0, 1.0)
    events = tuple(
        SegmentEvent(label=k, action="split", parents=(k,), cluster=k, area=1600) for k in (1, 2)
    )
    step2, ev2 = merge_by_motion(
        Refinement(step1.labels, events), together, evidence=ev, config=CFG
    )
    assert step2.labels.max() == 2 and ev2.is_distinct(1, 2)
    # Without the evidence they would have merged.
    fresh, _ = merge_by_motion(Refinement(step1.labels, events), together, config=CFG)
    assert fresh.labels.max() == 1


def test_a_segment_that_stayed_while_its_neighbour_moved_never_merges_with_it() -> None:
    a, b = _box(20, 60, 20, 60), _box(20, 60, 60, 100)
    # Nudge 1: only a moves (b's pixels are not even a segment yet, i.e. they stayed).
    alone = np.zeros((H, W, 2), np.float32)
    alone[a] = (6.0, 0.0)
    r1, ev = merge_by_motion(_created(_labels(a)), alone, config=CFG)
    assert ev.history[1] == (1,)
    # Nudge 2: both pushed alike; b is new, with "stayed" in nudge 1.
    together = np.zeros((H, W, 2), np.float32)
    together[a | b] = (5.0, 1.0)
    events = (
        SegmentEvent(label=1, action="updated", parents=(1,), cluster=1, area=1600),
        SegmentEvent(label=2, action="created", parents=(), cluster=2, area=1600),
    )
    unweighed = dataclasses.replace(CFG, weigh_evidence=False)
    r2, ev2 = merge_by_motion(
        Refinement(_labels(a, b), events), together, evidence=ev, config=unweighed
    )
    assert r2.labels.max() == 2
    assert ev2.history == {1: (1, 1), 2: (masks.ASSUMED_STAYED, 1)} and ev2.is_distinct(1, 2)
    # Weighed, b's "stayed" in nudge 1 is an assumption (its pixels may have moved unseen):
    # weak evidence, which this one-body nudge outvotes at weight 0.5 but not at 1.
    r2, _ = merge_by_motion(Refinement(_labels(a, b), events), together, evidence=ev, config=CFG)
    assert r2.labels.max() == 1
    firm = dataclasses.replace(CFG, assumed_apart_weight=1.0)
    r2, _ = merge_by_motion(Refinement(_labels(a, b), events), together, evidence=ev, config=firm)
    assert r2.labels.max() == 2
    # Two established segments with no such record merge when they move as one; with
    # merge_new_only they are left alone.
    kept = tuple(dataclasses.replace(e, action="updated", parents=(e.label,)) for e in events)
    no_record = MotionEvidence(set(), {1: (-1,), 2: (-1,)}, 1)
    out, _ = merge_by_motion(
        Refinement(_labels(a, b), kept), together, evidence=no_record, config=CFG
    )
    assert out.labels.max() == 1
    strict = dataclasses.replace(CFG, merge_new_only=True)
    out, _ = merge_by_motion(
        Refinement(_labels(a, b), kept), together, evidence=no_record, config=strict
    )
    assert out.labels.max() == 2


def _split_events(*labels: int) -> tuple[SegmentEvent, ...]:
    return tuple(
        SegmentEvent(label=k, action="split", parents=(k,), cluster=k, area=1600) for k in labels
    )


def test_weighed_evidence_a_marginal_gap_is_outvoted_a_large_one_is_not() -> None:
    a, b = _box(20, 60, 20, 60), _box(20, 60, 60, 100)
    together = np.zeros((H, W, 2), np.float32)
    together[a | b] = (5.0, 1.0)
    # Tolerance 1.5 + 0.15 * 6 = 2.4 px: a gap of 2.8 px is just above it (weak), one of
    # 6.3 px is above twice it (strong).
    for b_flow, merges in (((3.2, 0.0), True), ((0.5, 3.0), False)):
        flow = np.zeros((H, W, 2), np.float32)
        flow[a] = (6.0, 0.0)
        flow[b] = b_flow
        step1, ev = merge_by_motion(_created(_labels(a, b)), flow, config=CFG)
        assert step1.labels.max() == 2
        assert ev.is_distinct(1, 2)  # either way they were seen to move differently
        assert ((1, 2) in ev.distinct) is not merges  # only the large gap is strong
        step2, ev2 = merge_by_motion(
            Refinement(step1.labels, _split_events(1, 2)), together, evidence=ev, config=CFG
        )
        assert bool(step2.labels.max() == 1) is merges
        if not merges:
            assert ev2.same == {(1, 2): 1}  # the one-body nudge was counted, and overruled
    # Unweighed, the marginal gap vetoes for good, as before.
    unweighed = dataclasses.replace(CFG, weigh_evidence=False)
    flow = np.zeros((H, W, 2), np.float32)
    flow[a], flow[b] = (6.0, 0.0), (3.2, 0.0)
    step1, ev = merge_by_motion(_created(_labels(a, b)), flow, config=unweighed)
    step2, _ = merge_by_motion(
        Refinement(step1.labels, _split_events(1, 2)), together, evidence=ev, config=unweighed
    )
    assert step2.labels.max() == 2


def test_weak_evidence_outweighs_as_many_one_body_nudges() -> None:
    ev = MotionEvidence(apart={(1, 2): 1.0}, same={(1, 2): 1}, history={1: (1,), 2: (1,)})
    assert ev.blocks_merge(1, 2, assumed_weight=0.5)  # a tie keeps them apart
    ev.same[(1, 2)] = 2
    assert not ev.blocks_merge(2, 1, assumed_weight=0.5)
    # An observed "stayed" against "moved" is strong whatever the votes.
    ev.history[2] = (0,)
    assert ev.blocks_merge(1, 2, assumed_weight=0.5)


def test_motion_evidence_follows_the_parents() -> None:
    ev = MotionEvidence({(1, 2)})
    events = [
        SegmentEvent(label=1, action="updated", parents=(2,), cluster=1, area=100),
        SegmentEvent(label=2, action="kept", parents=(1,), cluster=0, area=100),
        SegmentEvent(label=3, action="created", parents=(), cluster=2, area=100),
    ]
    carried = ev.carried(events)
    assert carried.is_distinct(1, 2) and carried.is_distinct(2, 1)
    assert not carried.is_distinct(1, 3) and not carried.is_distinct(2, 3)
    # The weighed tallies come along the same way; a segment without parents has none.
    tallies = MotionEvidence(apart={(1, 2): 0.3}, same={(1, 2): 1}).carried(events)
    assert tallies.apart == {(1, 2): 0.3} and tallies.same == {(1, 2): 1}


def test_regularize_fills_holes_drops_specks_and_keeps_order() -> None:
    big = _box(20, 60, 20, 60)
    hole = _box(35, 40, 35, 40)
    other = _box(20, 60, 70, 110)
    speck = _box(80, 85, 20, 25)  # 25 px < min_area_px
    labels = _labels(big & ~hole, other, speck)
    out = regularize(_created(labels), config=CFG)
    assert out.labels.max() == 2 and [e.label for e in out.events] == [1, 2]
    assert (out.labels[hole] == 1).all()  # the hole is filled
    assert _iou(out.labels == 1, big) > 0.97  # the opening only rounds the corners
    assert _iou(out.labels == 2, other) > 0.97
    assert not out.labels[speck].any()
    assert out.events[0].area == int((out.labels == 1).sum())
    # A hole that another segment fills is that segment's, not the surrounding one's.
    inner = _labels(big & ~hole, hole)
    kept = regularize(_created(inner), config=MaskConfig(smooth_radius_px=0), min_area_px=10)
    assert (kept.labels[hole] == 2).all()
    # Switched off (as in the paper), the hypothesis passes unchanged.
    off = regularize(_created(labels), config=dataclasses.replace(CFG, regularize=False))
    np.testing.assert_array_equal(off.labels, labels)


def test_warp_flow_moves_only_the_given_sources() -> None:
    flow = _const_flow(3.0, 0.0)
    sources = _box(10, 20, 10, 20)
    out, valid = warp_flow(flow, sources=sources)
    np.testing.assert_array_equal(valid, _box(10, 20, 13, 23))
    np.testing.assert_array_equal(out[valid], np.tile([3.0, 0.0], (100, 1)))
    assert not out[~valid].any()


def test_history_names_the_segments_that_merging_made_and_their_descendants() -> None:
    def ev(label: int, parents: tuple[int, ...], step: int) -> SegmentEvent:
        return SegmentEvent(label, "updated" if parents else "created", parents, 0, 100, step)

    history = SegmentHistory()
    history.add([ev(1, (), 0), ev(2, (), 0), ev(3, (), 0)])
    history.add([ev(1, (1, 2), 1), ev(2, (3,), 1)])  # 1 and 2 merged into 1
    assert history.merged() == {1}
    history.add([ev(1, (2,), 2), ev(2, (1,), 2), ev(3, (1,), 2)])  # renumbered, split
    assert history.merged() == {2, 3}
    assert SegmentHistory().merged() == set()
