"""Tests of verification and termination (Sec. II-C)."""

from __future__ import annotations

import numpy as np
import pytest

from nudgeseg.perception.masks import SegmentEvent
from nudgeseg.perception.termination import (
    ConvergenceWindow,
    TerminationConfig,
    lost_area,
    unexplained_regions,
    verification_incomplete,
    verification_nudge,
)

H, W = 120, 200


def test_verification_nudge_pushes_from_the_far_rim_towards_the_centre() -> None:
    vv, uu = np.mgrid[0:H, 0:W]
    mask = ((uu - 100) / 30.0) ** 2 + ((vv - 60) / 12.0) ** 2 <= 1.0
    point, direction = verification_nudge(mask, offset_px=5.0)
    centre = np.array([100.0, 60.0])
    assert not mask[int(round(point[1])), int(round(point[0]))]
    # The farthest hull vertex of a wide ellipse is an end of its major axis.
    assert abs(point[0] - 100.0) == pytest.approx(35.0, abs=1.5)
    assert abs(point[1] - 60.0) < 3.0
    np.testing.assert_allclose(direction, (centre - point) / np.linalg.norm(centre - point))

    avoid = np.zeros_like(mask)
    avoid[:, 120:] = True
    avoid &= ~mask
    point, direction = verification_nudge(mask, offset_px=5.0, avoid=avoid)
    assert point[0] < 100.0 and direction[0] > 0.9


def test_verification_nudge_tries_another_side_after_a_miss() -> None:
    mask = np.zeros((H, W), bool)
    mask[40:80, 60:160] = True  # farthest hull vertices: the four corners
    p0, d0 = verification_nudge(mask, offset_px=5.0)
    p1, d1 = verification_nudge(mask, offset_px=5.0, not_from=d0[None, :])
    # The second push comes from the other side, towards the same centre.
    assert d0 @ d1 < -0.5
    centre = np.array([109.5, 59.5])
    for p, d in ((p0, d0), (p1, d1)):
        to_c = centre - p
        np.testing.assert_allclose(d, to_c / np.linalg.norm(to_c), atol=1e-9)
    p2, d2 = verification_nudge(mask, offset_px=5.0, not_from=np.stack([d0, d1]))
    assert max(d2 @ d0, d2 @ d1) < 0.9  # a third side


def test_unexplained_regions_are_the_pile_minus_segments_by_size() -> None:
    pile = np.zeros((H, W), bool)
    pile[20:100, 20:180] = True
    labels = np.zeros((H, W), np.uint16)
    labels[20:100, 20:70] = 1  # explained
    labels[20:100, 74:120] = 2  # a 4 px seam between 1 and 2: not a region
    cfg = TerminationConfig(
        unexplained_gap_px=3, unexplained_open_radius_px=4, unexplained_min_area_px=500
    )
    regions = unexplained_regions(pile, labels, config=cfg)
    assert len(regions) == 1
    (rest,) = regions
    assert not (rest & (labels > 0)).any()
    # The rest of the pile right of segment 2, less the 3 px gap.
    expect = np.zeros((H, W), bool)
    expect[20:100, 123:180] = True
    assert (rest ^ expect).sum() < 0.05 * expect.sum()
    # Two regions come largest first; a small one is left out.
    labels[55:60, 120:180] = 3
    two = unexplained_regions(pile, labels, config=cfg)
    assert len(two) == 2 and two[0].sum() >= two[1].sum()
    big = TerminationConfig(unexplained_min_area_px=5000)
    assert unexplained_regions(pile, labels, config=big) == []
    with pytest.raises(ValueError, match="labels"):
        unexplained_regions(pile, labels[:, :-1])


def test_verification_nudge_rejects_an_empty_or_non_bool_mask() -> None:
    with pytest.raises(ValueError, match="mask"):
        verification_nudge(np.zeros((H, W), bool), offset_px=5.0)
    with pytest.raises(ValueError, match="mask"):
        verification_nudge(np.ones((H, W), np.uint8), offset_px=5.0)  # type: ignore[arg-type]


def test_convergence_compares_with_the_hypothesis_n_steps_back_carried_forward() -> None:
    a = np.zeros((H, W), np.uint16)
    a[20:60, 20:60] = 1
    window = ConvergenceWindow(2)
    assert np.isnan(window.push(a))
    # The scene shifts 10 px right between the hypotheses; carried, H_i still matches.
    shift = np.zeros((H, W, 2), np.float32)
    shift[..., 0] = 10.0
    window.carry(shift)
    b = np.roll(a, 10, axis=1)
    assert np.isnan(window.push(b))
    window.carry(np.zeros((H, W, 2), np.float32))
    assert window.push(b) == pytest.approx(0.0, abs=1e-9)
    # A hypothesis that lost its segment differs completely from the one 2 steps back.
    window.carry(np.zeros((H, W, 2), np.float32))
    assert window.push(np.zeros((H, W), np.uint16)) == 1.0
    window.restart(b)
    assert np.isnan(window.push(b))
    with pytest.raises(ValueError, match="n"):
        ConvergenceWindow(0)


def test_segments_below_the_windows_smallest_area_do_not_hold_up_convergence() -> None:
    """A 300 px segment that appears between two hypotheses halves their mean IoU (one
    of two segments unmatched); with min_area_px 400 only the large one is compared."""
    a = np.zeros((H, W), np.uint16)
    a[20:60, 20:80] = 1  # 2400 px
    b = a.copy()
    b[80:95, 120:140] = 2  # 300 px, new
    zero = np.zeros((H, W, 2), np.float32)
    for min_area, change in ((1, 0.5), (400, 0.0)):
        window = ConvergenceWindow(1, min_area_px=min_area)
        assert np.isnan(window.push(a))
        window.carry(zero)
        assert window.push(b) == pytest.approx(change, abs=1e-9)
    with pytest.raises(ValueError, match="min_area_px must be >= 1, got 0"):
        ConvergenceWindow(1, min_area_px=0)


def test_the_window_carried_by_a_crop_moves_the_crop_and_keeps_its_records() -> None:
    a = np.zeros((H, W), np.uint16)
    a[20:60, 20:60] = 1
    a[90:110, 150:190] = 2  # outside the crop
    window = ConvergenceWindow(1)
    window.push(a)
    box = (slice(0, 80), slice(0, 120))
    shift = np.zeros((80, 120, 2), np.float32)
    shift[..., 0] = 10.0
    window.carry(shift, box=box)
    (moved,) = window.hypotheses
    assert moved[20:60, 30:70].all() and not moved[20:60, 20:30].any()
    np.testing.assert_array_equal(moved[80:], a[80:])
    assert a[20:60, 20:30].all()  # the pushed hypothesis itself is not changed
    assert window.push(moved) == pytest.approx(0.0, abs=1e-9)


def test_lost_flow_counts_only_solid_areas_away_from_the_segments() -> None:
    labels = np.zeros((H, W), np.uint16)
    labels[20:60, 20:60] = 1
    lost = np.zeros((H, W), bool)
    lost[18:62, 18:62] = True  # the rim of the moving segment: occlusion, not lost
    lost[70:75, 100:200] = True  # a 5 px band: thinner than the opening
    assert lost_area(lost, labels, margin_px=10) == 0
    lost[70:110, 130:170] = True  # a solid 40 x 40 area far from the segment
    assert lost_area(lost, labels, margin_px=10) >= 0.9 * 40 * 40


def test_what_sends_verification_back_to_nudging_and_its_switches() -> None:
    def ev(action: str) -> SegmentEvent:
        return SegmentEvent(label=1, action=action, parents=(), cluster=0, area=900)  # type: ignore[arg-type]

    kept = [ev("kept")]
    assert not verification_incomplete(kept, 0, min_area_px=800)
    assert verification_incomplete([ev("split")], 0, min_area_px=800)
    assert verification_incomplete([ev("created")], 0, min_area_px=800)
    assert verification_incomplete(kept, 800, min_area_px=800)
    assert not verification_incomplete(kept, 799, min_area_px=800)
    paper = TerminationConfig(resume_on_new_segment=False, resume_on_lost_flow=False)
    assert not verification_incomplete([ev("created")], 0, min_area_px=800, config=paper)
    assert not verification_incomplete(kept, 5000, min_area_px=800, config=paper)
    assert verification_incomplete([ev("split")], 0, min_area_px=800, config=paper)


def test_bad_termination_config_names_the_field() -> None:
    with pytest.raises(ValueError, match="n_compare"):
        TerminationConfig(n_compare=0)
    with pytest.raises(ValueError, match="tau_converge"):
        TerminationConfig(tau_converge=1.0)
    with pytest.raises(ValueError, match="unexplained_attempts"):
        TerminationConfig(unexplained_attempts=0)
