"""The belief over the pile, the exploring policy, raised pixels and the scaled camera move."""

from __future__ import annotations

import numpy as np
import pytest

from nudgeseg.geometry import CameraIntrinsics, look_at
from nudgeseg.perception.belief import BeliefConfig, PileBelief
from nudgeseg.perception.cluster import homography_flow
from nudgeseg.perception.loop import NudgeSegConfig, camera_move
from nudgeseg.perception.masks import SegmentEvent
from nudgeseg.perception.pile import find_pile, raised_mask
from nudgeseg.perception.policy import ExplorePolicy, PolicyConfig, PolicyView
from nudgeseg.perception.termination import TerminationConfig
from nudgeseg.robot.interface import Frame

H, W = 160, 240
SMALL = TerminationConfig(unexplained_min_area_px=100)


def _box(v0: int, v1: int, u0: int, u1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[v0:v1, u0:u1] = True
    return m


def _ev(label: int, action: str, parents: tuple[int, ...]) -> SegmentEvent:
    return SegmentEvent(label, action, parents, cluster=1 if action != "kept" else 0, area=500)  # type: ignore[arg-type]


# ------------------------------------------------------------------ confirmations


def test_a_segment_is_confirmed_once_it_moved_as_one_body_after_it_was_revealed() -> None:
    b = PileBelief.empty((H, W))
    b._confirm([_ev(1, "created", ())])
    assert b.confirmations == {1: 0} and b.confirmed() == frozenset()
    b._confirm([_ev(1, "kept", (1,))])  # did not move: no test passed
    assert b.confirmed() == frozenset()
    b._confirm([_ev(2, "updated", (1,))])  # moved as one body, renumbered to 2
    assert b.confirmations == {2: 1} and b.confirmed() == {2}
    # A split, or a merge of two segments, puts the result back in question.
    b._confirm([_ev(1, "updated", (2,)), _ev(2, "split", (2,))])
    assert b.confirmed() == frozenset()
    b.confirmations = {1: 3, 2: 3}
    b._confirm([_ev(1, "updated", (1, 2))])
    assert b.confirmations == {1: 0}
    strict = PileBelief.empty((H, W), BeliefConfig(confirm_moves=2))
    strict.confirmations = {1: 1}
    assert strict.confirmed() == frozenset()


def test_with_confirm_isolated_reveal_a_convex_segment_revealed_touching_none_is_confirmed() -> (
    None
):
    labels = np.zeros((H, W), np.uint16)
    labels[_box(20, 60, 20, 60)] = 1  # a box on its own
    labels[_box(20, 60, 100, 180)] = 2  # an L of two boxes pushed as one: not convex
    labels[_box(60, 100, 100, 130)] = 2
    labels[_box(100, 140, 20, 60)] = 3  # touches 4, never seen apart from it
    labels[_box(100, 140, 61, 90)] = 4
    events = [_ev(k, "created", ()) for k in (1, 2, 3, 4)]
    seen_apart = frozenset({1, 2})

    def confirmed(config: BeliefConfig, independent: frozenset[int] | None) -> frozenset[int]:
        b = PileBelief.empty((H, W), config)
        b.observe(labels, events, labels, contact=True, independent=independent)
        return b.confirmed()

    off = BeliefConfig(confirm_isolated_reveal=False)
    assert confirmed(off, seen_apart) == frozenset()  # off: a reveal is no test
    on = BeliefConfig()  # the default: on, solidity bound 0.92
    assert confirmed(on, seen_apart) == {1}
    assert confirmed(on, None) == frozenset()  # no evidence of independence: none
    lax = BeliefConfig(confirm_isolated_reveal=True, isolated_min_solidity=0.0)
    assert confirmed(lax, seen_apart) == {1, 2}
    with pytest.raises(ValueError, match="isolated_min_solidity"):
        BeliefConfig(isolated_min_solidity=1.5)


def test_with_confirm_isolated_later_a_segment_told_apart_from_its_neighbour_is_confirmed() -> None:
    """A box revealed touching another it was not seen apart from is not confirmed by
    its reveal; once a later nudge, which moved neither, finds it apart from all it
    touches (the neighbour was told apart from it), ``confirm_isolated_later`` counts
    its reveal then. The non-convex L beside it stays unconfirmed either way."""
    labels = np.zeros((H, W), np.uint16)
    labels[_box(20, 60, 20, 60)] = 1
    labels[_box(20, 60, 61, 100)] = 2  # touches 1
    labels[_box(100, 140, 100, 180)] = 3  # an L, apart from both
    labels[_box(60, 100, 100, 130)] = 3

    def confirmed(later: bool) -> frozenset[int]:
        b = PileBelief.empty((H, W), BeliefConfig(confirm_isolated_later=later))
        created = [_ev(k, "created", ()) for k in (1, 2, 3)]
        b.observe(labels, created, labels, contact=True, independent=frozenset({3}))
        assert b.confirmed() == frozenset()
        kept = [_ev(k, "kept", (k,)) for k in (1, 2, 3)]
        b.observe(labels, kept, labels, contact=True, independent=frozenset({1, 2, 3}))
        return b.confirmed()

    assert confirmed(False) == frozenset()
    assert confirmed(True) == {1, 2}


def test_a_disruptive_nudge_puts_the_segments_near_its_lost_flow_back_in_question() -> None:
    b = PileBelief.empty((H, W))
    labels = np.zeros((H, W), np.uint16)
    labels[_box(20, 60, 20, 60)] = 1
    labels[_box(100, 140, 150, 190)] = 2
    b.confirmations = {1: 2, 2: 2}
    lost = _box(60, 90, 20, 60)  # just below segment 1
    events = [_ev(1, "kept", (1,)), _ev(2, "kept", (2,))]
    b.observe(
        np.zeros((H, W), np.uint16),
        events,
        labels,
        contact=True,
        lost=lost,
        lost_px=1200,
        min_area_px=800,
    )
    assert b.confirmations == {1: 0, 2: 2}


def test_pushes_that_touch_something_and_show_no_motion_grow_longer_up_to_a_cap() -> None:
    b = PileBelief.empty((H, W), BeliefConfig(retry_distance_factor=2.0, max_retry_factor=4.0))
    none = np.zeros((H, W), np.uint16)
    for want in (2.0, 4.0, 4.0):
        b.observe(none, [], none, contact=True)
        assert b.retry_factor == want
    moving = none.copy()
    moving[_box(10, 20, 10, 20)] = 1
    b.observe(moving, [], none, contact=True)
    assert b.retry_factor == 1.0 and b.moved[15, 15]
    b.observe(none, [], none, contact=True)
    b.observe(none, [], none, contact=False)  # touched nothing: re-aim, not longer
    assert b.retry_factor == 1.0


# ------------------------------------------------------------------ unexplored regions


def test_unexplored_is_the_raised_unmoved_pile_and_a_region_tried_enough_is_explained() -> None:
    pile = _box(20, 140, 20, 220)
    raised = _box(30, 70, 30, 80) | _box(90, 130, 150, 200)
    b = PileBelief.empty((H, W), BeliefConfig(max_region_attempts=2), raised=raised)
    labels = np.zeros((H, W), np.uint16)
    regions = b.unexplored(pile, labels, config=SMALL)
    assert len(regions) == 2 and all(not (r & ~raised).any() for r in regions)
    # The first raised part moved: it is explored.
    b.moved |= _box(30, 70, 30, 80)
    (left,) = b.unexplored(pile, labels, config=SMALL)
    assert left[110, 175]
    # Pushes that moved none of it count; after two it is explained.
    for k in range(2):
        assert b.unexplored(pile, labels, config=SMALL), k
        b.record_attempt(left, np.array([1.0, 0.0]), np.zeros((H, W), bool))
    assert b.unexplored(pile, labels, config=SMALL) == []
    np.testing.assert_array_equal(b.tried_directions(left), [[1.0, 0.0], [1.0, 0.0]])
    # A push that moved most of a region is no failed attempt.
    c = PileBelief.empty((H, W), raised=raised)
    c.record_attempt(left, np.array([0.0, 1.0]), left)
    assert c.tried == []


def test_without_raised_pixels_the_whole_unmoved_pile_is_one_region() -> None:
    pile = _box(20, 140, 20, 220)
    (region,) = PileBelief.empty((H, W)).unexplored(pile, np.zeros((H, W), np.uint16), config=SMALL)
    assert region.sum() > 0.8 * pile.sum()


# ------------------------------------------------------------------ the exploring policy


def _view(labels: np.ndarray, belief: PileBelief, unexplored: tuple[np.ndarray, ...]) -> PolicyView:
    rho = np.zeros((H, W), np.float32)
    rho[_box(20, 140, 20, 220) & ~_box(24, 136, 24, 216)] = 5.0
    pile = find_pile(rho)
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = np.random.default_rng(0).normal(0, 0.3, (H, W))
    flow[..., 1] = np.random.default_rng(1).normal(0, 0.1, (H, W))
    return PolicyView(
        labels,
        flow,
        np.ones((H, W), bool),
        pile,
        1,
        100,
        belief=belief,
        unexplored=unexplored,
        pile_mask=pile.hull,
    )


def test_the_exploring_policy_pushes_what_it_has_not_seen_move_and_stops_when_all_is_known() -> (
    None
):
    policy = ExplorePolicy(PolicyConfig(distance_m=0.005))
    rng = np.random.default_rng(0)
    labels = np.zeros((H, W), np.uint16)
    labels[_box(30, 70, 30, 80)] = 1
    labels[_box(90, 130, 150, 200)] = 2
    b = PileBelief.empty((H, W))
    region = _box(90, 130, 40, 90)
    d = policy.choose(_view(labels, b, (region,)), rng)
    assert d is not None and d.reason == "explore_unmoved" and d.region is region
    u, v = np.rint(d.point_px).astype(int)
    assert not region[v, u]  # from outside the region, towards the pile's centre ...
    pv, pu = np.nonzero(_box(20, 140, 20, 220))
    assert (np.array([pu.mean(), pv.mean()]) - d.point_px) @ d.direction_px > 0
    # ... and through the region.
    ahead = d.point_px + np.arange(1, 60)[:, None] * d.direction_px
    assert region[np.rint(ahead[:, 1]).astype(int), np.rint(ahead[:, 0]).astype(int)].any()
    # No unexplored part: the unconfirmed segment, never the confirmed one.
    b.confirmations = {1: 1, 2: 0}
    d = policy.choose(_view(labels, b, ()), rng)
    assert d is not None and d.label == 2
    # Everything confirmed and explored: nothing to learn.
    b.confirmations = {1: 1, 2: 1}
    assert policy.choose(_view(labels, b, ()), rng) is None
    # Longer pushes after misses.
    b.confirmations, b.retry_factor = {1: 0}, 2.0
    d = policy.choose(_view(labels, b, ()), rng)
    assert d is not None and d.distance_m == pytest.approx(0.010)


def test_with_nothing_segmented_and_nothing_unexplored_the_pile_is_pushed_again() -> None:
    d = ExplorePolicy().choose(
        _view(np.zeros((H, W), np.uint16), PileBelief.empty((H, W)), ()), np.random.default_rng(0)
    )
    assert d is not None and d.reason == "no_segment_pile_retry"


# ------------------------------------------------------------------ raised pixels


def test_raised_pixels_are_those_whose_flow_leaves_the_table_homography() -> None:
    hom = np.array([[1.0, 0.01, 6.0], [0.0, 1.02, -2.0], [0.0, 1e-5, 1.0]])
    flow = homography_flow(hom, (H, W)).copy()
    box = _box(50, 90, 100, 150)
    flow[box] += np.array([3.0, -1.0], np.float32)  # parallax of something above the table
    rho = np.zeros((H, W), np.float32)
    raised = raised_mask(flow, rho, min_parallax_px=1.5, max_rho=2.0)
    assert (raised & box).sum() >= 0.95 * box.sum()
    assert not (raised & ~box).any()
    rho[box] = 9.0  # flow that failed its round trip is no evidence
    assert not raised_mask(flow, rho, min_parallax_px=1.5, max_rho=2.0).any()


# ------------------------------------------------------------------ the camera move


def test_the_camera_move_is_scaled_to_the_distance_to_the_table() -> None:
    k = CameraIntrinsics(width=W, height=H, fx=200.0, fy=200.0, cx=W / 2, cy=H / 2)
    pose = look_at([0.0, -0.3, 0.4], [0.0, 0.0, 0.0])  # 0.5 m from the table point seen
    frame = Frame(np.zeros((H, W), np.uint8), k, pose, 0)
    t = camera_move(frame, NudgeSegConfig(camera_translation_m=(0.03, 0.0, 0.0)))
    np.testing.assert_allclose(t, [0.125 * 0.5, 0.0, 0.0], atol=1e-9)
    fixed = NudgeSegConfig(camera_translation_m=(0.0, 0.02, 0.0), camera_baseline_ratio=None)
    np.testing.assert_allclose(camera_move(frame, fixed), [0.0, 0.02, 0.0])
    up = Frame(np.zeros((H, W), np.uint8), k, look_at([0, 0, 0.4], [0, 0, 1.0]), 0)
    np.testing.assert_allclose(camera_move(up, NudgeSegConfig()), [0.03, 0.0, 0.0])
    with pytest.raises(ValueError, match="camera_baseline_ratio"):
        NudgeSegConfig(camera_baseline_ratio=0.0)


def test_a_move_confirms_only_a_stable_mask_of_the_pushed_or_an_independent_segment() -> None:
    prev = np.zeros((H, W), np.uint16)
    prev[_box(20, 60, 20, 60)] = 1
    prev[_box(20, 60, 100, 140)] = 2
    prev[_box(100, 140, 20, 60)] = 3
    now = prev.copy()
    now[_box(60, 80, 100, 140)] = 2  # segment 2 grew by half: its mask is not stable
    events = [_ev(1, "updated", (1,)), _ev(2, "updated", (2,)), _ev(3, "updated", (3,))]
    b = PileBelief.empty((H, W))
    b.observe(
        np.zeros((H, W), np.uint16),
        events,
        now,
        contact=True,
        previous=prev,
        target=1,
        independent=frozenset(),
    )
    assert b.confirmations == {1: 1, 2: 0, 3: 0}  # 3 moved, but only along with the others
    b.observe(
        np.zeros((H, W), np.uint16),
        events,
        now,
        contact=True,
        previous=now,
        target=1,
        independent=frozenset({3}),
    )
    assert b.confirmations == {1: 2, 2: 0, 3: 1}


def test_a_belief_cropped_and_pasted_back_changes_only_inside_the_crop() -> None:
    raised = _box(30, 70, 30, 80) | _box(90, 130, 150, 200)
    b = PileBelief.empty((H, W), raised=raised)
    b.moved |= _box(10, 20, 10, 20)  # outside the crop: must stay
    b.record_attempt(_box(90, 130, 150, 200), np.array([1.0, 0.0]), np.zeros((H, W), bool))
    b.confirmations = {1: 1}
    box = (slice(25, 150), slice(25, 230))
    part = b.crop(box)
    assert part.moved.shape == (125, 205) and part.tried[0].region.shape == (125, 205)
    # One step's worth of news, on the crop: a segment moved, the retry grew.
    part.moved[10:20, 10:20] = True
    part.confirmations, part.retry_factor = {1: 2, 2: 0}, 2.0
    b.paste(part, box)
    assert b.moved[10:20, 10:20].all() and b.moved[35:45, 35:45].all()
    assert b.moved.sum() == 200
    np.testing.assert_array_equal(b.tried[0].region, _box(90, 130, 150, 200))
    np.testing.assert_array_equal(b.raised, raised)
    assert b.confirmations == {1: 2, 2: 0} and b.retry_factor == 2.0


def test_unexplored_regions_reach_the_edge_of_the_frame() -> None:
    """Worked out on the candidates' box, the regions are those of the whole frame,
    also where the pile touches the image border."""
    pile = _box(0, 140, 0, 220)
    raised = _box(0, 60, 0, 90) | _box(90, 140, 150, 220)
    labels = np.zeros((H, W), np.uint16)
    labels[20:50, 60:90] = 1
    b = PileBelief.empty((H, W), raised=raised)
    regions = b.unexplored(pile, labels, config=SMALL)
    from nudgeseg.perception.termination import unexplained_regions

    whole = unexplained_regions(pile & raised, labels, config=SMALL)
    assert len(regions) == len(whole) == 2
    for r, w in zip(regions, whole, strict=True):
        np.testing.assert_array_equal(r, w)
