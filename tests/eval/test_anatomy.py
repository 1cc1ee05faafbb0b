"""Failure anatomy on synthetic label images and pose arrays (no MuJoCo)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from nudgeseg.eval.anatomy import (
    NUDGE_OUTCOMES,
    OBJECT_CLASSES,
    AnatomyConfig,
    SegmentCover,
    TrialAnatomy,
    best_segments,
    classify_objects,
    finished_objects,
    moved_between,
    nudge_anatomy,
    nudge_outcome,
    object_class,
    object_motion,
    pile_members,
)
from nudgeseg.geometry import rotation_about

H, W = 100, 200
CFG = AnatomyConfig()


def _box(lab: NDArray[np.uint16], value: int, v0: int, u0: int, size: int = 20) -> None:
    lab[v0 : v0 + size, u0 : u0 + size] = value


def _poses(frames: int, k: int) -> NDArray[np.float64]:
    p = np.tile(np.eye(4), (frames, k, 1, 1))
    p[..., 0, 3] = np.arange(k) * 0.1  # objects 10 cm apart, at rest
    return p


def test_motion_tells_tilt_from_turning_and_sums_the_path() -> None:
    p = _poses(3, 3)
    p[1, 0, :3, :3] = rotation_about(np.array([0.0, 0.0, 1.0]), np.deg2rad(90.0))  # yaw
    p[2, 1, :3, :3] = rotation_about(np.array([1.0, 0.0, 0.0]), np.deg2rad(40.0))  # topple
    p[1, 2, 0, 3] += 0.02  # out 20 mm and back
    m = object_motion(p)
    assert m.max_rotation_deg[0] == pytest.approx(90.0) and m.max_tilt_deg[0] == pytest.approx(0)
    assert m.max_tilt_deg[1] == pytest.approx(40.0)
    assert m.path_m[2] == pytest.approx(0.04) and m.max_shift_m[2] == pytest.approx(0.02)
    assert m.path_m[0] == 0.0
    with pytest.raises(ValueError, match=r"poses must be finite poses of shape \(F, K, 4, 4\)"):
        object_motion(np.eye(4))


def test_moved_between_thresholds() -> None:
    a = _poses(1, 4)[0]
    b = a.copy()
    b[0, 1, 3] += 0.002  # 2 mm: still
    b[1, 1, 3] += 0.004  # 4 mm: moved
    b[2, :3, :3] = rotation_about(np.array([0.0, 0.0, 1.0]), np.deg2rad(10.0))  # turned
    assert moved_between(a, b, config=CFG).tolist() == [False, True, True, False]
    with pytest.raises(ValueError, match="same shape"):
        moved_between(a, b[:2], config=CFG)


def test_best_segment_precision_recall_and_other_cover() -> None:
    gt = np.zeros((H, W), np.uint16)
    _box(gt, 1, 10, 10)  # 400 px
    _box(gt, 2, 10, 40)
    pred = np.zeros_like(gt)
    pred[10:30, 10:20] = 5  # half of object 1
    pred[10:30, 20:50] = 7  # the other half of 1 and half of 2 (400 px on objects, 200 table)
    c = best_segments(pred, gt, [1, 2, 3])
    assert c[1] == SegmentCover(5, 1.0, 0.5, 0.0)  # tie 200 / 200 px goes to the lower label
    assert c[2].segment == 7 and c[2].precision == pytest.approx(200 / 600)
    assert c[2].recall == pytest.approx(0.5) and c[2].other_cover == pytest.approx(0.5)
    assert c[3] == SegmentCover(0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="pred must be a non-empty 2-D integer"):
        best_segments(pred.astype(float), gt, [1])  # type: ignore[arg-type]


def test_pile_members_by_share_inside_the_hull() -> None:
    gt = np.zeros((H, W), np.uint16)
    _box(gt, 1, 10, 10)
    _box(gt, 2, 10, 60)
    hull = np.zeros((H, W), bool)
    hull[:, :70] = True  # all of 1, half of 2; object 3 not visible
    assert pile_members(gt, hull, 3, config=CFG).tolist() == [True, True, False]
    strict = AnatomyConfig(in_pile_min_fraction=0.6)
    assert pile_members(gt, hull, 3, config=strict).tolist() == [True, False, False]
    assert not pile_members(gt, None, 3, config=CFG).any()


def _scene() -> tuple[NDArray[np.uint16], NDArray[np.uint16], NDArray[np.float64]]:
    """Twelve 20 x 20 objects, a hypothesis that makes each of them one class, and poses.

    Frame 0 is the start, frame 1 the end; ``gt_initial`` is frame 0's ground truth.
    """
    gt = np.zeros((H, W), np.uint16)
    for k in range(12):
        _box(gt, k + 1, 10 + 40 * (k // 6), 5 + 32 * (k % 6))
    pred = np.zeros_like(gt)
    pred[gt == 1] = 1  # 1: well
    pred[(gt == 2) & (np.arange(W)[None, :] < 49)] = 2  # 2: 12 of 20 columns, IoU 0.6: partly
    pred[(gt == 3) & (np.arange(W)[None, :] < 75)] = 3  # 3: 6 of 20 columns, precision 1: partial
    _box(pred, 4, 0, 90, size=40)  # 4: all of it, in 1600 px: IoU 0.25, recall 1: partial
    pred[(gt == 5) | (gt == 6)] = 5  # 5, 6: one segment with a third of table: merged
    pred[10:30, 153:165] = 5
    pred[gt == 7] = 7  # 7 is lost at the end (below); its segment cannot help
    # 8: never moved, in the pile; 9: never moved, outside; 10: toppled; 11: shoved; 12: moved
    poses = _poses(2, 12)
    poses[1, 9, :3, :3] = rotation_about(np.array([1.0, 0.0, 0.0]), np.deg2rad(45.0))
    poses[1, 10, 1, 3] += 0.05
    for k in (0, 1, 2, 3, 4, 5, 6, 11):
        poses[1, k, 1, 3] += 0.01
    return gt, pred, poses


def test_every_object_class_is_reachable() -> None:
    gt0, pred, poses = _scene()
    gt1 = gt0.copy()
    gt1[gt1 == 7] = 0
    hull = np.zeros((H, W), bool)
    hull[gt0 == 8] = True
    objs = classify_objects(pred, gt1, gt0, hull, poses, names=[f"o{k}" for k in range(12)])
    got = [o.cls for o in objs]
    assert got == [
        "well",
        "partly",
        "partial",
        "partial",
        "merged",
        "merged",
        "toppled_or_lost",
        "never_moved_in_pile",
        "never_moved_outside_pile",
        "toppled_or_lost",
        "toppled_or_lost",
        "moved_not_segmented",
    ]
    assert set(got) == set(OBJECT_CLASSES)
    assert objs[0].name == "o0" and objs[0].iou == 1.0 and objs[6].visible_px == 0
    assert objs[1].iou == pytest.approx(0.6) and objs[3].recall == 1.0
    assert objs[9].max_tilt_deg == pytest.approx(45.0) and objs[10].path_m == pytest.approx(0.05)
    assert objs[7].in_pile and not objs[8].in_pile
    assert [objs[k].why for k in (6, 9, 10)] == ["not_visible", "toppled", "shoved"]
    assert objs[11].why == ""
    d = objs[2].to_dict()
    assert d["class"] == "partial" and "cls" not in d and d["precision"] == 1.0
    with pytest.raises(ValueError, match=r"names must hold one name per object \(12\), got 2"):
        classify_objects(pred, gt1, gt0, hull, poses, names=["a", "b"])


def test_mostly_hidden_at_the_end_is_lost() -> None:
    gt0 = np.zeros((H, W), np.uint16)
    _box(gt0, 1, 10, 10)  # 400 px at the start
    gt1 = np.zeros_like(gt0)
    gt1[10:30, 10:14] = 1  # 80 px visible at the end (out of view or hidden): under 25 %
    poses = _poses(2, 1)
    poses[1, 0, 0, 3] += 0.01
    cfg = AnatomyConfig(min_visible_px=50)
    (obj,) = classify_objects(np.zeros_like(gt0), gt1, gt0, None, poses, config=cfg)
    assert obj.cls == "toppled_or_lost" and obj.why == "mostly_hidden" and obj.visible_px == 80
    (obj,) = classify_objects(np.zeros_like(gt0), gt0, gt0, None, poses, config=cfg)
    assert obj.cls == "moved_not_segmented"


def _cls(**kw: object) -> str:
    args: dict[str, object] = dict(
        evaluated=True,
        iou=0.0,
        cover=SegmentCover(0, 0.0, 0.0, 0.0),
        never_moved=False,
        in_pile=True,
        toppled_or_lost=False,
        config=CFG,
    )
    args.update(kw)
    return object_class(**args)  # type: ignore[arg-type]


def test_object_class_precedence() -> None:
    merged = SegmentCover(3, 0.4, 0.6, 0.8)
    # Not visible at the end beats everything, even a perfect IoU.
    assert _cls(evaluated=False, iou=1.0) == "toppled_or_lost"
    # Success beats every failure cause.
    assert _cls(iou=0.8, toppled_or_lost=True, never_moved=True) == "well"
    assert _cls(iou=0.75) == "well" and _cls(iou=0.5, cover=merged) == "partly"
    # Never moved beats the segment's shape: the segment came from a neighbour.
    assert _cls(iou=0.3, never_moved=True, cover=merged) == "never_moved_in_pile"
    assert _cls(never_moved=True, in_pile=False) == "never_moved_outside_pile"
    # Merged beats partial (this segment has recall >= 0.5 too) and toppled.
    assert _cls(iou=0.3, cover=merged, toppled_or_lost=True) == "merged"
    assert _cls(cover=SegmentCover(3, 0.9, 0.3, 0.29)) == "partial"
    # Partial beats toppled; a sliver (recall < 0.1) is no partial segment.
    assert _cls(cover=SegmentCover(3, 0.9, 0.3, 0.0), toppled_or_lost=True) == "partial"
    assert _cls(cover=SegmentCover(3, 1.0, 0.05, 0.0), toppled_or_lost=True) == "toppled_or_lost"
    # A segment neither mostly on it nor holding most of it: not partial.
    assert _cls(cover=SegmentCover(3, 0.4, 0.4, 0.2)) == "moved_not_segmented"


def test_config_names_bad_values() -> None:
    with pytest.raises(ValueError, match="toppled_tilt_deg must be finite and >= 0, got -1"):
        AnatomyConfig(toppled_tilt_deg=-1.0)
    with pytest.raises(ValueError, match=r"partly_iou \(0.8\) must not exceed well_iou"):
        AnatomyConfig(partly_iou=0.8)


def test_nudge_outcomes_and_their_precedence() -> None:
    mv, none = np.array([True, False, True]), np.zeros(3, bool)
    fin_all, fin_one = np.array([True, True, True]), np.array([True, False, False])

    def out(contact: bool, clusters: int, moved: NDArray[np.bool_], fin: NDArray[np.bool_]) -> str:
        return nudge_outcome(contact=contact, n_clusters=clusters, moved=moved, finished=fin)

    assert out(False, 2, mv, fin_one) == "no_contact"  # no contact beats what moved
    assert out(True, 0, none, fin_one) == "nothing_moved"  # beats "no motion seen"
    assert out(True, 3, none, fin_one) == "nothing_moved"  # clusters of nothing
    assert out(True, 0, mv, fin_all) == "contact_no_motion_seen"
    assert out(True, 1, mv, fin_all) == "moved_only_finished"
    assert out(True, 1, mv, np.array([True, False, True])) == "moved_only_finished"
    assert out(True, 1, mv, fin_one) == "moved_something_new"
    seen = {
        out(c, n, m, f)
        for c in (0, 1)
        for n in (0, 1)
        for m in (mv, none)
        for f in (fin_all, fin_one)
    }
    assert seen == set(NUDGE_OUTCOMES)
    with pytest.raises(ValueError, match="n_clusters must be >= 0, got -1"):
        out(True, -1, mv, fin_one)
    n = nudge_anatomy(4, contact=True, n_clusters=1, moved=mv, finished=fin_one)
    assert (n.index, n.outcome, n.moved, n.unfinished_moved) == (
        4,
        "moved_something_new",
        (1, 3),
        (3,),
    )


def test_finished_objects_from_the_hypothesis_of_its_frame() -> None:
    gt = np.zeros((H, W), np.uint16)
    _box(gt, 1, 10, 10)
    _box(gt, 2, 10, 60)
    hyp = np.zeros_like(gt)
    hyp[gt == 1] = 4
    hyp[10:30, 60:72] = 9  # 60 % of object 2: not finished
    assert finished_objects(hyp, gt, 3).tolist() == [True, False, False]
    assert not finished_objects(np.zeros_like(gt), gt, 3).any()


def test_trial_anatomy_counts_every_class() -> None:
    gt0, pred, poses = _scene()
    objs = classify_objects(pred, gt0, gt0, None, poses)
    nudge = nudge_anatomy(
        0, contact=False, n_clusters=0, moved=np.zeros(12, bool), finished=np.zeros(12, bool)
    )
    a = TrialAnatomy(objs, (nudge,))
    d = a.to_dict()
    assert list(d["objects"]) == list(OBJECT_CLASSES) and sum(d["objects"].values()) == 12
    assert d["nudges"] == {o: int(o == "no_contact") for o in NUDGE_OUTCOMES}
    assert len(d["per_object"]) == 12 and d["per_nudge"][0]["outcome"] == "no_contact"


def test_object_kind_pools_procedural_parts_by_stem_and_keeps_folder_names() -> None:
    from nudgeseg.eval.anatomy import GLUED_KIND, object_kind

    assert object_kind("rock3") == object_kind("rock0") == "rock"
    assert object_kind("moss12") == "moss"
    assert object_kind("moss0+moss1") == GLUED_KIND
    assert object_kind("003_cracker_box+009_gelatin_box") == GLUED_KIND
    assert object_kind("004_sugar_box") == "004_sugar_box"
    assert object_kind("rocky2") == "rocky2"  # a user's folder, not a procedural stem
