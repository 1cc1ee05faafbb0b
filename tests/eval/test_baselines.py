"""The passive baselines on constructed frames with known objects, their background rule and
their tuning."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from numpy.typing import NDArray

from nudgeseg.eval.baselines import (
    FROZEN_PARAMS,
    SEGMENTERS,
    FelzenszwalbParams,
    WatershedParams,
    drop_border_segments,
    segment,
    tune,
)
from nudgeseg.eval.metrics import score_segmentation

H, W = 120, 160


def blob_scene(seed: int = 0) -> tuple[NDArray[np.uint8], NDArray[np.uint16]]:
    """Three flat-shaded objects (discs and a square) on a noisy, shaded table."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    img = 110.0 + 20.0 * xx / W + rng.normal(0.0, 2.0, (H, W))
    gt = np.zeros((H, W), np.uint16)
    gt[(yy - 40) ** 2 + (xx - 45) ** 2 < 18**2] = 1
    gt[(yy - 75) ** 2 + (xx - 100) ** 2 < 20**2] = 2
    gt[30:55, 105:135] = 3
    for label, grey in ((1, 220.0), (2, 30.0), (3, 180.0)):
        img[gt == label] = grey + rng.normal(0.0, 2.0, int((gt == label).sum()))
    return np.clip(img, 0, 255).astype(np.uint8), gt


@pytest.mark.parametrize("method", list(SEGMENTERS))
def test_baseline_finds_distinct_objects_and_drops_the_table(method: str) -> None:
    img, gt = blob_scene()
    labels = segment(img, method=method)
    assert labels.dtype == np.uint16 and labels.shape == gt.shape
    s = score_segmentation(labels, gt)
    assert s.dr75 == 1.0, s.per_object_iou
    # The table reaches every border: with the background rule nothing of it is left.
    # (Without the rule the table would bring precision down to about 0.15.)
    assert s.overlap_precision > 0.75
    assert labels[0, 0] == labels[-1, -1] == 0


def test_drop_border_segments_known_answer() -> None:
    lab = np.array(
        [
            [5, 5, 5, 5, 5, 5],
            [5, 0, 0, 7, 7, 5],
            [5, 0, 0, 7, 7, 5],
            [5, 3, 3, 5, 9, 9],
            [5, 5, 5, 5, 5, 5],
        ]
    )
    out = drop_border_segments(lab)
    expected = np.array(
        [
            [0, 0, 0, 0, 0, 0],
            [0, 1, 1, 3, 3, 0],
            [0, 1, 1, 3, 3, 0],
            [0, 2, 2, 0, 0, 0],
            [0, 0, 0, 0, 0, 0],
        ],
        dtype=np.uint16,
    )
    # 0 is a segment like any other; 9 touches the right border and goes.
    np.testing.assert_array_equal(out, expected)
    assert out.dtype == np.uint16


def test_drop_border_segments_rejects_non_label_images() -> None:
    with pytest.raises(ValueError, match="labels"):
        drop_border_segments(np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="labels"):
        drop_border_segments(np.zeros((4, 4, 2), np.int32))


def test_segment_checks_its_input() -> None:
    img, _ = blob_scene()
    with pytest.raises(ValueError, match="image"):
        segment(img.astype(np.float32))
    with pytest.raises(ValueError, match="image"):
        segment(np.dstack([img, img, img]))
    with pytest.raises(ValueError, match="unknown passive segmenter 'mask-rcnn'"):
        segment(img, method="mask-rcnn")
    with pytest.raises(ValueError, match="WatershedParams"):
        segment(img, method="passive-ws", params=FelzenszwalbParams())
    with pytest.raises(ValueError, match="scale"):
        FelzenszwalbParams(scale=0.0)
    with pytest.raises(ValueError, match="marker_gradient"):
        WatershedParams(marker_gradient=0.0)


def test_segmentation_does_not_depend_on_resolution() -> None:
    # Frames are segmented at work_width: a 2x larger frame gives the same objects.
    img, gt = blob_scene()
    big = np.kron(img, np.ones((2, 2), np.uint8))
    big_gt = np.kron(gt, np.ones((2, 2), np.uint16))
    for method in SEGMENTERS:
        a = score_segmentation(segment(img, method=method), gt)
        b = score_segmentation(segment(big, method=method), big_gt)
        assert abs(a.iou - b.iou) < 0.05, method


def test_tune_scores_each_trial_at_its_best_frame() -> None:
    img, gt = blob_scene(1)
    flat = np.full_like(img, 120)
    # Trial = (a frame where nothing can be found, the real frame): best frame is the 2nd.
    trials = [[(flat, gt), (img, gt)]]
    grid = {"scale": (100.0, 1e6)}
    result = tune("passive-fh", trials, grid=grid)
    assert len(result.table) == 2
    by_scale = {p.scale: score for p, score in result.table}  # type: ignore[union-attr]
    for scale, score in by_scale.items():
        p = dataclasses.replace(FelzenszwalbParams(), scale=scale)
        direct = score_segmentation(segment(img, method="passive-fh", params=p), gt).iou
        assert score == pytest.approx(direct)
    # A huge scale merges everything into one border segment: nothing is found.
    assert by_scale[1e6] == 0.0
    assert result.params == FelzenszwalbParams(scale=100.0)
    assert result.score == by_scale[100.0] > 0.8
    assert [s for _, s in result.table] == sorted(by_scale.values(), reverse=True)


def test_tune_rejects_bad_input() -> None:
    img, gt = blob_scene()
    with pytest.raises(ValueError, match="bogus"):
        tune("passive-ws", [[(img, gt)]], grid={"bogus": (1,)})
    with pytest.raises(ValueError, match="at least one"):
        tune("passive-ws", [])
    with pytest.raises(ValueError, match="at least one"):
        tune("passive-ws", [[]])


@pytest.mark.parametrize("method", list(SEGMENTERS))
def test_frozen_params_are_a_point_of_the_tuning_grid(method: str) -> None:
    frozen = FROZEN_PARAMS[method]
    seg = SEGMENTERS[method]
    assert isinstance(frozen, seg.params_type)
    for name, values in seg.grid.items():
        assert getattr(frozen, name) in values, name
