"""The trial's wiring of perception to ground truth, without MuJoCo."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from nudgeseg.eval.trial import _pile_iou, _Recorder, active_pile_truth
from nudgeseg.geometry import CameraIntrinsics
from nudgeseg.perception.flow import FlowResult
from nudgeseg.perception.pile import PileEstimate
from nudgeseg.robot.interface import Frame

H, W = 60, 80


def _frame(index: int) -> Frame:
    k = CameraIntrinsics(W, H, 80.0, 80.0, W / 2, H / 2)
    return Frame(np.zeros((H, W), np.uint8), k, np.eye(4), index)


def _pile(hull: NDArray[np.bool_]) -> PileEstimate:
    z2 = np.zeros(2)
    return PileEstimate(
        blobs=hull.astype(np.uint16),
        hull=hull,
        hull_polygon=np.zeros((0, 2)),
        chosen_blob=1,
        first_point=z2,
        first_direction=np.array([1.0, 0.0]),
        threshold=0.0,
        blob_mean_rho=np.ones(1),
        pile_centroid=z2,
        blob_centroid=z2,
        chosen_hull_polygon=np.zeros((0, 2)),
    )


def test_pile_is_scored_in_the_frame_it_lives_in() -> None:
    # The camera move shifts the objects 20 px to the left between frame 0 and frame 1;
    # the hull was found in frame 1's pixels and matches its objects exactly.
    gt0 = np.zeros((H, W), np.uint16)
    gt0[20:40, 30:60] = 1
    gt1 = np.roll(gt0, -20, axis=1)
    truth = {0: gt0, 1: gt1}
    pile = _pile(gt1 > 0)
    rec = _Recorder()
    flow = FlowResult(np.zeros((H, W, 2), np.float32), np.zeros((H, W), np.float32))
    rec.on_active(_frame(0), _frame(1), flow, pile)
    gt = active_pile_truth(rec, truth.__getitem__, default=gt0)
    assert _pile_iou(pile, gt) == 1.0
    # Frame 0's ground truth (the old choice) would give 10 / 50 = 0.2.
    assert _pile_iou(pile, gt0) == 0.2
    # Without a pile the default comes back and the pile IoU is 0.
    assert active_pile_truth(_Recorder(), truth.__getitem__, default=gt0) is gt0
    assert _pile_iou(None, gt0) == 0.0
