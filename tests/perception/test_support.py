"""Heights from the camera move, carrying them, and where a push starts (push-height)."""

from __future__ import annotations

import numpy as np
import pytest

from nudgeseg.geometry import (
    CameraIntrinsics,
    TablePlane,
    look_at,
    pixel_to_table,
    project,
)
from nudgeseg.perception.masks import forward_map, warp_values
from nudgeseg.perception.pile import height_map
from nudgeseg.perception.support import SupportConfig, stacked_parts, support_height

H, W = 60, 80
ON = SupportConfig(enabled=True)


def _two_views() -> tuple[CameraIntrinsics, np.ndarray, np.ndarray]:
    k = CameraIntrinsics(width=W, height=H, fx=600.0, fy=600.0, cx=W / 2, cy=H / 2)
    ref = look_at([0.0, -0.3, 0.5], [0.0, 0.0, 0.0])
    other = ref.copy()
    other[:3, 3] += ref[:3, :3] @ np.array([0.06, 0.0, 0.0])  # 6 cm to the camera's right
    return k, ref, other


def _flow_of_scene(
    k: CameraIntrinsics, ref: np.ndarray, other: np.ndarray, box_height: float
) -> tuple[np.ndarray, np.ndarray]:
    """The exact flow ref -> other of a table with a box top ``box_height`` high over
    the left half of the image (a plane seen through those pixels), and the true
    heights."""
    vs, us = np.mgrid[0:H, 0:W]
    uv = np.column_stack([us.ravel(), vs.ravel()]).astype(np.float64)
    heights = np.where(us < W // 2, box_height, 0.0)
    flow = np.zeros((H, W, 2), np.float32)
    for h in (0.0, box_height):
        sel = heights.ravel() == h
        pts = pixel_to_table(uv[sel], k, ref, TablePlane().above(h))
        seen, _ = project(pts, k, other)
        flow.reshape(-1, 2)[sel] = (seen - uv[sel]).astype(np.float32)
    return flow, heights


def test_height_map_triangulates_a_box_top_above_the_table() -> None:
    k, ref, other = _two_views()
    flow, truth = _flow_of_scene(k, ref, other, 0.06)
    trusted = np.ones((H, W), bool)
    trusted[:5] = False
    hts = height_map(flow, trusted, k, ref, other)
    assert np.all(np.isnan(hts[:5]))  # untrusted flow: unknown
    np.testing.assert_allclose(hts[5:], truth[5:], atol=1e-4)
    # A pixel of flow error is about a centimetre here, not a metre.
    noisy = height_map(flow + np.float32(1.0), trusted, k, ref, other)
    assert np.nanmax(np.abs(noisy[5:] - truth[5:])) < 0.02
    # Only the box asked for is triangulated; no baseline, no heights.
    part = height_map(flow, trusted, k, ref, other, box=(slice(10, 20), slice(0, 30)))
    assert np.isfinite(part[10:20, :30]).all() and np.isnan(part[30:]).all()
    assert np.isnan(height_map(flow, trusted, k, ref, ref)).all()


def test_warp_values_carries_heights_with_the_flow_and_leaves_unknowns_nan() -> None:
    vals = np.full((H, W), np.nan, np.float32)
    vals[10:20, 10:20] = 0.05
    vals[10:20, 40:50] = 0.09
    flow = np.zeros((H, W, 2), np.float32)
    flow[10:20, 10:20] = (3.0, 2.0)  # the first block moves, the second stays
    out = warp_values(vals, forward_map(flow), fill_radius_px=0)
    assert np.all(out[12:22, 13:23] == np.float32(0.05))
    assert np.all(out[10:20, 40:50] == np.float32(0.09))
    assert np.isnan(out[10:12, 10:13]).all()  # uncovered: unknown, not zero
    assert np.count_nonzero(np.isfinite(out)) == 200
    with pytest.raises(ValueError, match="values"):
        warp_values(np.zeros(5), flow)


def _stack() -> tuple[np.ndarray, np.ndarray]:
    """Heights of a box (6 cm, columns 10-49) with a can on it (rising to 9.5 cm,
    rows 20-29, columns 25-34), and a tall can standing on the table beside it
    (sides from 0 to 10 cm, columns 60-69)."""
    hts = np.zeros((H, W), np.float32)
    hts[10:50, 10:50] = 0.06
    can = np.zeros((H, W), bool)
    can[20:30, 25:35] = True
    hts[can] = np.linspace(0.065, 0.095, 100)
    hts[10:50, 60:70] = np.linspace(0.0, 0.10, 40)[:, None]
    return hts, can


def test_a_push_at_an_object_on_a_box_starts_on_the_box_top() -> None:
    hts, can = _stack()
    assert support_height(hts, np.array([22.0, 25.0]), can, config=ON) == pytest.approx(0.06)
    # Off: the table, as in the paper.
    off = SupportConfig(enabled=False)
    assert support_height(hts, np.array([22.0, 25.0]), can, config=off) == 0.0
    # Starting on the table, or on the box at an object that is not on it: the table.
    assert support_height(hts, np.array([5.0, 5.0]), can, config=ON) == 0.0
    beside = np.zeros((H, W), bool)
    beside[10:50, 60:70] = True
    assert support_height(hts, np.array([52.0, 30.0]), beside, config=ON) == 0.0
    # An object too low to be pushed above the box top: the table.
    flat = np.zeros((H, W), bool)
    flat[20:30, 25:35] = True
    low = hts.copy()
    low[flat] = 0.065
    assert support_height(low, np.array([22.0, 25.0]), flat, config=ON) == 0.0


def test_a_sloping_or_unknown_start_is_not_a_support() -> None:
    hts, can = _stack()
    # The side of the tall can: heights change by centimetres across the window.
    side = np.zeros((H, W), bool)
    side[40:50, 60:70] = True
    hts2 = hts.copy()
    hts2[:, 58:60] = np.linspace(0.0, 0.10, H)[:, None]
    target = np.zeros((H, W), bool)
    target[25:30, 70:75] = True
    hts2[target] = 0.2
    assert support_height(hts2, np.array([59.0, 30.0]), target, config=ON) == 0.0
    unknown = hts.copy()
    unknown[15:35, 15:30] = np.nan
    assert support_height(unknown, np.array([22.0, 25.0]), can, config=ON) == 0.0
    with pytest.raises(ValueError, match="point_px"):
        support_height(hts, np.array([np.nan, 1.0]), can, config=ON)
    with pytest.raises(ValueError, match="target"):
        support_height(hts, np.array([1.0, 1.0]), can[:5])


def test_stacked_parts_find_an_object_on_a_box_and_a_push_from_its_top() -> None:
    hts, can = _stack()
    labels = np.zeros((H, W), np.uint16)
    labels[10:50, 10:50] = 1  # the box and the can on it: one segment
    labels[10:50, 60:70] = 2  # the tall can beside it: no top under its own top
    parts = stacked_parts(labels, hts, min_area_px=40, towards=np.array([5.0, 30.0]), config=ON)
    assert len(parts) == 1
    part = parts[0]
    # The can's part that rises above the push height over the box top.
    assert part.mask.sum() >= 40 and not (part.mask & ~can).any()
    assert part.support_m == pytest.approx(0.06)
    # The push starts on the box top, on the far side from the pile's centre (left),
    # and heads through the can.
    u, v = part.point_px
    assert labels[int(v), int(u)] == 1 and not can[int(v), int(u)]
    assert u > 34 and part.direction_px[0] < 0
    # Off (the default), or the can not rising enough above the box: none.
    assert stacked_parts(labels, hts, min_area_px=40) == []
    low = hts.copy()
    low[can] = 0.07
    assert stacked_parts(labels, low, min_area_px=40, config=ON) == []
