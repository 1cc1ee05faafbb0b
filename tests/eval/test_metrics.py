"""Tests of the segmentation metrics on label images with known answers."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math

import numpy as np
import pytest
from numpy.typing import NDArray

from nudgeseg.eval.metrics import (
    SegmentationScores,
    best_over_time,
    best_time_index,
    default_boundary_tol_px,
    default_min_visible_px,
    match_segments,
    score_segmentation,
)

H = W = 100  # default visibility threshold max(50, ceil(H * W / 5000)) = 50 px
SIDE = 20
SQUARE_BOUNDARY_PX = 4 * SIDE - 4  # inner boundary of a 20 x 20 square

UOIS_FIELDS = (
    "overlap_precision",
    "overlap_recall",
    "overlap_f",
    "boundary_precision",
    "boundary_recall",
    "boundary_f",
    "overlap_f75",
)


def blank() -> NDArray[np.uint16]:
    return np.zeros((H, W), dtype=np.uint16)


def square(img: NDArray[np.uint16], label: int, y: int, x: int, h: int = SIDE, w: int = SIDE):
    img[y : y + h, x : x + w] = label
    return img


def two_objects() -> NDArray[np.uint16]:
    gt = blank()
    square(gt, 1, 10, 10)
    square(gt, 2, 50, 50)
    return gt


# ------------------------------------------------------------------ known answers


def test_perfect_prediction_scores_one_whatever_the_label_values():
    gt = two_objects()
    pred = np.where(gt == 1, 7, np.where(gt == 2, 3, 0)).astype(np.uint16)
    s = score_segmentation(pred, gt)
    assert (s.objects, s.segments, s.excluded_objects) == (2, 2, 0)
    assert s.per_object_iou == (1.0, 1.0)
    for name in ("iou", "dr50", "dr75", "iou_s", *UOIS_FIELDS):
        assert getattr(s, name) == 1.0, name
    m = match_segments(pred, gt)
    assert m.pairs == ((7, 1), (3, 2))


@pytest.mark.parametrize(("dy", "dx"), [(0, 5), (3, 4), (7, 0), (0, 9)])
def test_shifted_square_has_the_analytic_iou(dy, dx):
    gt = square(blank(), 1, 30, 30)
    pred = square(blank(), 4, 30 + dy, 30 + dx)
    inter = (SIDE - dy) * (SIDE - dx)
    expected_iou = inter / (2 * SIDE * SIDE - inter)
    s = score_segmentation(pred, gt)
    assert s.per_object_iou == pytest.approx((expected_iou,), abs=1e-12)
    assert s.iou == pytest.approx(expected_iou, abs=1e-12)
    assert s.dr50 == float(expected_iou >= 0.5)
    assert s.dr75 == 0.0
    # One segment, one object: precision = recall = pairwise F = |c ∩ g| / 400.
    share = inter / (SIDE * SIDE)
    assert s.overlap_precision == pytest.approx(share)
    assert s.overlap_recall == pytest.approx(share)
    assert s.overlap_f == pytest.approx(share)
    assert s.overlap_f75 == float(share >= 0.75)


def test_shift_of_five_pixels_halves_the_iou_matches_at_f_exactly_075():
    gt = square(blank(), 1, 30, 30)
    pred = square(blank(), 1, 30, 35)
    s = score_segmentation(pred, gt)
    assert s.iou == pytest.approx(300 / 500)
    assert s.iou_s == pytest.approx(0.6)
    # F = 2 * 300 / 800 = 0.75 exactly: the "%75" threshold is inclusive.
    assert s.overlap_f == 0.75
    assert s.overlap_f75 == 1.0


def test_iou_of_exactly_075_counts_for_dr75():
    gt = square(blank(), 1, 30, 30)
    pred = square(blank(), 1, 30, 30, w=15)
    s = score_segmentation(pred, gt)
    assert s.iou == 0.75
    assert (s.dr50, s.dr75) == (1.0, 1.0)


def test_object_split_in_two_halves_scores_half():
    gt = square(blank(), 1, 30, 30)
    pred = blank()
    square(pred, 1, 30, 30, w=SIDE // 2)
    square(pred, 2, 30, 30 + SIDE // 2, w=SIDE // 2)
    s = score_segmentation(pred, gt)
    assert s.per_object_iou == (0.5,)
    assert s.dr50 == 1.0  # IoU >= 0.5 is a success
    assert s.dr75 == 0.0
    assert s.iou_s == 0.5
    assert s.segments == 2
    # Only one half is matched: 200 of the 400 predicted and of the 400 true pixels.
    assert s.overlap_precision == 0.5
    assert s.overlap_recall == 0.5
    assert s.overlap_f75 == 0.0
    assert len(match_segments(pred, gt).pairs) == 1


def test_two_objects_merged_into_one_segment():
    gt = blank()
    square(gt, 1, 10, 10)  # 400 px
    square(gt, 2, 10, 30, h=10, w=10)  # 100 px, touching object 1
    pred = (gt > 0).astype(np.uint16) * 9
    m = match_segments(pred, gt)
    np.testing.assert_allclose(m.iou_matrix, [[400 / 500, 100 / 500]])
    assert m.matched_pred == (9, 0)
    s = score_segmentation(pred, gt)
    assert s.per_object_iou == pytest.approx((0.8, 0.0))
    assert s.iou == pytest.approx(0.4)
    assert (s.dr50, s.dr75) == (0.5, 0.5)
    assert s.iou_s == pytest.approx(0.8)
    assert s.overlap_precision == pytest.approx(400 / 500)
    assert s.overlap_recall == pytest.approx(400 / 500)
    assert s.overlap_f75 == 0.5  # F(segment, object 1) = 800 / 900


def test_missing_segment_lowers_recall_not_precision():
    gt = blank()
    square(gt, 1, 10, 10)
    square(gt, 2, 60, 60, h=10, w=10)
    pred = np.where(gt == 1, 1, 0).astype(np.uint16)
    s = score_segmentation(pred, gt)
    assert s.per_object_iou == (1.0, 0.0)
    assert (s.iou, s.dr50, s.dr75, s.iou_s) == (0.5, 0.5, 0.5, 1.0)
    assert s.overlap_precision == 1.0
    assert s.overlap_recall == pytest.approx(400 / 500)
    assert s.boundary_precision == 1.0
    assert s.boundary_recall == pytest.approx(SQUARE_BOUNDARY_PX / (SQUARE_BOUNDARY_PX + 36))
    assert s.overlap_f75 == 0.5


def test_extra_segments_lower_precision_not_recall():
    gt = square(blank(), 1, 10, 10)
    pred = square(blank(), 5, 10, 10)
    square(pred, 6, 60, 60, h=10, w=10)  # 100 px, boundary 36 px
    square(pred, 7, 80, 10, h=5, w=10)  # 50 px, boundary 26 px
    s = score_segmentation(pred, gt)
    assert s.segments == 3
    assert (s.iou, s.dr50, s.dr75, s.iou_s) == (1.0, 1.0, 1.0, 1.0)
    assert s.overlap_recall == 1.0
    assert s.overlap_precision == pytest.approx(400 / 550)
    assert s.boundary_recall == 1.0
    assert s.boundary_precision == pytest.approx(
        SQUARE_BOUNDARY_PX / (SQUARE_BOUNDARY_PX + 36 + 26)
    )
    assert s.overlap_f75 == 1.0


def test_tiny_ground_truth_object_is_excluded_and_its_pixels_are_void():
    gt = square(blank(), 1, 10, 10)
    square(gt, 2, 60, 60, h=5, w=5)  # 25 px < 50 px
    pred = gt.copy()
    s = score_segmentation(pred, gt)
    assert (s.objects, s.excluded_objects, s.gt_labels) == (1, 1, (1,))
    assert s.segments == 1  # the segment on the excluded object lies wholly on void
    assert s.overlap_precision == 1.0
    assert s.boundary_precision == 1.0
    m = match_segments(pred, gt)
    assert (m.gt_labels, m.excluded_gt_labels, m.min_visible_px) == ((1,), (2,), 50)

    # Void pixels do not count against a segment that also covers them.
    merged = gt.copy()
    merged[gt == 2] = 1
    assert score_segmentation(merged, gt).iou == 1.0
    # With the rule switched off the tiny object is scored and the merge costs IoU.
    loose = score_segmentation(merged, gt, min_visible_px=0)
    assert loose.objects == 2
    assert loose.per_object_iou == pytest.approx((400 / 425, 0.0))


def test_visibility_threshold_is_inclusive():
    gt = square(blank(), 1, 10, 10, h=5, w=10)  # exactly 50 px
    assert score_segmentation(gt.copy(), gt).objects == 1
    assert score_segmentation(gt.copy(), gt, min_visible_px=51).objects == 0


def test_default_knobs_depend_on_image_size():
    assert default_min_visible_px((100, 100)) == 50
    assert default_min_visible_px((600, 800)) == 96
    assert default_min_visible_px((1080, 1920)) == 415
    assert default_boundary_tol_px((480, 640)) == 3.0
    assert default_boundary_tol_px((600, 800)) == 3.0
    assert default_boundary_tol_px((100, 100)) == 1.0


def test_empty_prediction():
    gt = two_objects()
    s = score_segmentation(blank(), gt)
    assert (s.objects, s.segments) == (2, 0)
    assert (s.iou, s.dr50, s.dr75) == (0.0, 0.0, 0.0)
    assert math.isnan(s.iou_s)
    assert s.per_object_iou == (0.0, 0.0)
    # UOIS: nothing predicted, something there.
    assert (s.overlap_precision, s.overlap_recall, s.overlap_f) == (1.0, 0.0, 0.0)
    assert (s.boundary_precision, s.boundary_recall, s.boundary_f) == (1.0, 0.0, 0.0)
    assert s.overlap_f75 == 0.0


def test_no_ground_truth_object():
    s = score_segmentation(square(blank(), 1, 10, 10), blank())
    assert s.objects == 0
    assert all(math.isnan(v) for v in (s.iou, s.dr50, s.dr75, s.iou_s))
    assert (s.overlap_precision, s.overlap_recall, s.overlap_f, s.overlap_f75) == (0, 1, 0, 0)
    nothing = score_segmentation(blank(), blank())
    assert all(getattr(nothing, name) == 1.0 for name in UOIS_FIELDS)


def test_boundary_measures_of_perfect_and_shifted_predictions():
    gt = square(blank(), 1, 30, 30)
    perfect = score_segmentation(gt.copy(), gt, boundary_tol_px=2)
    assert (perfect.boundary_precision, perfect.boundary_recall, perfect.boundary_f) == (1, 1, 1)

    within = score_segmentation(square(blank(), 1, 30, 31), gt, boundary_tol_px=2)
    assert within.boundary_f == 1.0
    assert within.overlap_f < 1.0

    # Shifted 5 px right with tolerance 2 px: of the 76 boundary pixels, 17 on each of
    # the top and bottom rows and 2 at each end of the near side match (38 in all).
    beyond = score_segmentation(square(blank(), 1, 30, 35), gt, boundary_tol_px=2)
    assert beyond.boundary_precision == pytest.approx(38 / SQUARE_BOUNDARY_PX)
    assert beyond.boundary_recall == pytest.approx(38 / SQUARE_BOUNDARY_PX)
    assert beyond.boundary_f == pytest.approx(0.5)
    # A wider tolerance forgives more of the same shift.
    wider = score_segmentation(square(blank(), 1, 30, 35), gt, boundary_tol_px=5)
    assert wider.boundary_f == 1.0


def test_image_border_is_not_a_boundary():
    gt = blank()
    gt[:, :50] = 1
    gt[:, 50:] = 2
    pred = gt.copy()
    pred[:, 50:] = 0
    s = score_segmentation(pred, gt, boundary_tol_px=0)
    # Only the shared column 49 bounds object 1, and the prediction has the same edge.
    assert (s.boundary_precision, s.boundary_recall) == (1.0, 0.5)


# ------------------------------------------------------------------ against brute force


def _random_scene(rng: np.random.Generator, n: int, size: int = 24) -> NDArray[np.uint16]:
    img = np.zeros((size, size), dtype=np.uint16)
    labels = rng.choice(np.arange(1, 400), size=n, replace=False)
    for label in labels:
        y, x = rng.integers(0, size - 4, size=2)
        h, w = rng.integers(3, 12, size=2)
        img[y : y + h, x : x + w] = label
    return img


def _perturbed(gt: NDArray[np.uint16], rng: np.random.Generator) -> NDArray[np.uint16]:
    """A prediction near ``gt``: shifted, relabelled, with a split and an extra segment."""
    dy, dx = rng.integers(-2, 3, size=2)
    pred = np.roll(gt, (dy, dx), axis=(0, 1)).astype(np.uint16)
    labels = [int(v) for v in np.unique(pred) if v]
    new = dict(zip(labels, rng.permutation(np.arange(500, 500 + len(labels))), strict=True))
    out = np.zeros_like(pred)
    for old, lab in new.items():
        out[pred == old] = lab
    if labels:
        victim = new[labels[int(rng.integers(len(labels)))]]
        cut = int(rng.integers(0, pred.shape[1]))
        out[(out == victim) & (np.arange(pred.shape[1])[None, :] >= cut)] = 999
    y, x = rng.integers(0, pred.shape[0] - 4, size=2)
    out[y : y + 4, x : x + 4] = 998
    return out


def _inner_boundary_naive(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    out = np.zeros_like(mask)
    for y, x in zip(*np.nonzero(mask), strict=True):
        for yy, xx in ((y - 1, x), (y + 1, x), (y, x - 1), (y, x + 1)):
            if 0 <= yy < mask.shape[0] and 0 <= xx < mask.shape[1] and not mask[yy, xx]:
                out[y, x] = True
    return out


def _within_naive(src: NDArray[np.bool_], dst: NDArray[np.bool_], tol: float) -> int:
    s, d = np.argwhere(src), np.argwhere(dst)
    if len(s) == 0 or len(d) == 0:
        return 0
    dist = np.sqrt(((s[:, None, :] - d[None, :, :]) ** 2).sum(-1)).min(axis=1)
    return int((dist <= tol + 1e-9).sum())


def _best_assignment(score: NDArray[np.float64]) -> list[tuple[int, int]]:
    """Brute-force one-to-one assignment maximising the sum of ``score`` (P, G)."""
    p, g = score.shape
    best, best_pairs = -1.0, []
    if p >= g:
        for rows in itertools.permutations(range(p), g):
            total = sum(score[r, c] for c, r in enumerate(rows))
            if total > best + 1e-12:
                best, best_pairs = total, list(zip(rows, range(g), strict=True))
    else:
        for cols in itertools.permutations(range(g), p):
            total = sum(score[r, c] for r, c in enumerate(cols))
            if total > best + 1e-12:
                best, best_pairs = total, list(zip(range(p), cols, strict=True))
    return [(r, c) for r, c in best_pairs if score[r, c] > 0]


def _reference_scores(pred, gt, *, min_visible_px: int, tol: float) -> dict[str, float]:
    """Per-pair masks and loops: a slow, independent statement of the definitions."""
    gt_all = [int(v) for v in np.unique(gt) if v]
    gl = [v for v in gt_all if np.count_nonzero(gt == v) >= min_visible_px]
    void = np.isin(gt, [v for v in gt_all if v not in gl])
    pl = [int(v) for v in np.unique(pred[~void]) if v]
    pm = [(pred == v) & ~void for v in pl]
    gm = [gt == v for v in gl]
    inter = np.array([[np.count_nonzero(c & g) for g in gm] for c in pm], float).reshape(
        len(pl), len(gl)
    )
    pa = np.array([c.sum() for c in pm], float)
    ga = np.array([g.sum() for g in gm], float)
    iou = inter / (pa[:, None] + ga[None, :] - inter) if inter.size else inter
    per_obj = np.zeros(len(gl))
    for r, c in _best_assignment(iou) if iou.size else []:
        per_obj[c] = iou[r, c]
    out = {"iou": per_obj.mean(), "dr50": np.mean(per_obj >= 0.5), "dr75": np.mean(per_obj >= 0.75)}

    fm = 2 * inter / (pa[:, None] + ga[None, :])
    pairs = _best_assignment(fm)
    tp = sum(inter[r, c] for r, c in pairs)
    pb = [_inner_boundary_naive(pred == v) & ~void for v in pl]
    gb = [_inner_boundary_naive(g) for g in gm]
    bp = sum(_within_naive(pb[r], gb[c], tol) for r, c in pairs) / sum(b.sum() for b in pb)
    br = sum(_within_naive(gb[c], pb[r], tol) for r, c in pairs) / sum(b.sum() for b in gb)
    out |= {
        "overlap_precision": tp / pa.sum(),
        "overlap_recall": tp / ga.sum(),
        "boundary_precision": bp,
        "boundary_recall": br,
        "overlap_f75": sum(fm[r, c] >= 0.75 for r, c in pairs) / len(gl),
    }
    return out


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("min_visible_px", [0, 20])
def test_scores_match_a_brute_force_reference(seed, min_visible_px):
    rng = np.random.default_rng(seed)
    gt = _random_scene(rng, 4)
    pred = _perturbed(gt, rng) if seed % 3 else _random_scene(rng, int(rng.integers(2, 6)))
    ref = _reference_scores(pred, gt, min_visible_px=min_visible_px, tol=1.5)
    if not np.isfinite(list(ref.values())).all():
        pytest.skip("degenerate draw: no evaluated segment or object")
    s = score_segmentation(pred, gt, min_visible_px=min_visible_px, boundary_tol_px=1.5)
    for name, value in ref.items():
        assert getattr(s, name) == pytest.approx(value, abs=1e-12), name


@pytest.mark.parametrize("seed", range(8))
def test_iou_matrix_and_matching_match_per_pair_masks(seed):
    rng = np.random.default_rng(100 + seed)
    gt = _random_scene(rng, 4)
    pred = _random_scene(rng, 5)
    m = match_segments(pred, gt, min_visible_px=0)
    for i, p in enumerate(m.pred_labels):
        for j, g in enumerate(m.gt_labels):
            c, t = pred == p, gt == g
            assert m.iou_matrix[i, j] == pytest.approx((c & t).sum() / (c | t).sum())
    best = _best_assignment(m.iou_matrix)
    assert sum(m.per_object_iou) == pytest.approx(sum(m.iou_matrix[r, c] for r, c in best))
    matched = [p for p in m.matched_pred if p]
    assert len(matched) == len(set(matched))  # one-to-one


def test_large_label_values_and_dtypes_give_the_same_scores():
    rng = np.random.default_rng(7)
    gt = _random_scene(rng, 4)
    pred = _random_scene(rng, 4)
    base = score_segmentation(pred, gt, min_visible_px=0)
    big_pred = pred.astype(np.int64) * (1 << 40)
    big_gt = gt.astype(np.int64) * 65535
    big = score_segmentation(big_pred, big_gt, min_visible_px=0)
    assert big.gt_labels == tuple(65535 * g for g in base.gt_labels)
    assert {**big.to_dict(), "gt_labels": None} == {**base.to_dict(), "gt_labels": None}


# ------------------------------------------------------------------ input checks


@pytest.mark.parametrize(
    ("pred", "gt", "pattern"),
    [
        (np.zeros((10, 10), np.float32), np.zeros((10, 10), np.float32), r"pred .*float32"),
        (np.zeros((10, 10), np.int32), np.full((10, 10), -3, np.int32), r"gt .*-3"),
        (np.zeros((10, 10), np.uint16), np.zeros((10, 12), np.uint16), r"\(10, 10\).*\(10, 12\)"),
        (np.zeros((10, 10), np.uint16), np.zeros((10, 10), np.int32), r"uint16.*int32"),
        (np.zeros((10, 10, 3), np.uint16), np.zeros((10, 10), np.uint16), r"pred .*\(10, 10, 3\)"),
        ([[0, 1]], np.zeros((1, 2), np.uint16), r"pred .*list"),
        (np.zeros((4, 4), bool), np.zeros((4, 4), bool), r"pred .*bool"),
    ],
)
def test_bad_label_images_raise_value_error_naming_them(pred, gt, pattern):
    with pytest.raises(ValueError, match=pattern):
        score_segmentation(pred, gt)
    with pytest.raises(ValueError, match=pattern):
        match_segments(pred, gt)


@pytest.mark.parametrize(
    "bad",
    [
        [[0, 1]],
        np.zeros((4, 4, 2), np.uint16),
        np.zeros((0, 4), np.uint16),
        np.zeros((4, 4), np.float32),
        np.zeros((4, 4), bool),
        np.full((4, 4), -2, np.int32),
    ],
)
def test_label_errors_have_the_words_of_check_labels(bad):
    # The scorer's label check is check_labels' (but for its uint16 bound): same words.
    from nudgeseg.perception.checks import check_labels

    with pytest.raises(ValueError) as theirs:
        check_labels("gt", bad)
    with pytest.raises(ValueError) as ours:
        score_segmentation(np.zeros((4, 4), np.uint16), bad)
    assert str(ours.value) == str(theirs.value)


@pytest.mark.parametrize(
    "knobs",
    [
        {"min_visible_px": -1},
        {"min_visible_px": 2.5},
        {"boundary_tol_px": -1.0},
        {"boundary_tol_px": math.nan},
    ],
)
def test_bad_knobs_raise_value_error_naming_them(knobs):
    gt = two_objects()
    (name,) = knobs
    with pytest.raises(ValueError, match=name):
        score_segmentation(gt.copy(), gt, **knobs)


# ------------------------------------------------------------------ best over time, JSON


def _with(base: SegmentationScores, **changes) -> SegmentationScores:
    return dataclasses.replace(base, **changes)


def test_best_over_time_takes_highest_iou_then_dr75_then_earliest():
    gt = two_objects()
    frames = [
        score_segmentation(blank(), gt),
        score_segmentation(gt.copy(), gt),
        score_segmentation(np.where(gt == 1, 1, 0).astype(np.uint16), gt),
    ]
    assert best_time_index(frames) == 1
    assert best_over_time(frames) is frames[1]

    base = frames[1]
    tied = [_with(base, iou=0.6, dr75=0.0), _with(base, iou=0.6, dr75=0.5), _with(base, iou=0.5)]
    assert best_time_index(tied) == 1
    assert best_time_index([_with(base, iou=math.nan), _with(base, iou=0.1)]) == 1
    assert best_time_index([_with(base, iou=0.3), _with(base, iou=0.3)]) == 0
    with pytest.raises(ValueError, match="scores"):
        best_over_time([])


def test_to_dict_is_json_with_nan_as_none():
    gt = two_objects()
    d = score_segmentation(blank(), gt).to_dict()
    assert d["iou_s"] is None
    assert d["per_object_iou"] == [0.0, 0.0]
    assert d["gt_labels"] == [1, 2]
    assert json.loads(json.dumps(d, allow_nan=False)) == d
    assert set(d) == {f.name for f in dataclasses.fields(SegmentationScores)}


@pytest.mark.parametrize(
    "image",
    [
        np.array([[3, 1], [1, 0]], np.uint16),
        np.random.default_rng(0).integers(0, 40, (30, 20)).astype(np.int64),
        np.array([[-2, 5], [5, 7]], np.int32),  # negative labels: the np.unique path
        np.array([[0, (1 << 21)], [3, 3]], np.int64),  # beyond the lookup table
    ],
)
def test_unique_inverse_is_np_unique_with_the_image_shape(image: np.ndarray) -> None:
    from nudgeseg.eval.metrics import unique_inverse

    values, inverse = unique_inverse(image)
    want_values, want_inverse = np.unique(image, return_inverse=True)
    assert values.dtype == image.dtype and np.array_equal(values, want_values)
    assert inverse.shape == image.shape
    assert np.array_equal(inverse, want_inverse.reshape(image.shape))
    assert np.array_equal(values[inverse], image)
