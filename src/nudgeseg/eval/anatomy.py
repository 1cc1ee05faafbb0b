"""Failure anatomy of a trial: why each ground-truth object ended as it did, and what
each nudge did.

Pure functions on label images and pose arrays; the simulator's ground truth is handed
in by :mod:`nudgeseg.eval.trial`. Label images are ``(H, W)`` integer arrays, 0 =
background; ground-truth label ``k`` is the object (or glued group: one body, one label,
one pose, as the metrics count it) whose pose is ``poses[:, k - 1]``.

Object classes
--------------
Every ground-truth object of the scene gets exactly one class. Its *IoU* is the IoU with
its segment in the one-to-one matching of :func:`nudgeseg.eval.metrics.match_segments`
on the final frame (so ``well`` objects are those DR_75 counts). Its *best segment*
``s`` is the predicted segment with the most pixels on it; with ``g`` its visible mask,
``precision = |s ∩ g| / |s|`` and ``recall = |s ∩ g| / |g|``. Its motion comes from its
pose in every frame of the trial, relative to the first frame. The first rule that holds
gives the class (order of precedence):

1. ``toppled_or_lost``: fewer than the metrics' ``min_visible_px`` pixels visible at the
   end (out of view or hidden): it cannot be scored at all.
2. ``well``: IoU >= ``well_iou`` (0.75).
3. ``partly``: IoU >= ``partly_iou`` (0.5).
4. ``never_moved_in_pile``: it never moved (its origin stayed within
   ``moved_translation_m`` of where it started and it turned less than
   ``moved_rotation_deg``, in every frame) and at least ``in_pile_min_fraction`` of its
   pixels in the first frame after the camera move lie inside the active step's pile
   hull: the nudges did not reach it.
5. ``never_moved_outside_pile``: never moved, and outside the hull: the active step did
   not see it as part of the pile. Motion comes before the segment-shape classes below:
   an object that never moved gives motion segmentation nothing to find, so whatever
   segment covers it came from a neighbour.
6. ``merged``: its best segment covers at least ``merged_min_cover`` of it and at least
   that much of another object: one segment over two or more objects.
7. ``partial``: its best segment covers at least ``partial_min_recall`` of it and either
   lies mostly on it (precision >= ``partial_min_share``: too little of it) or holds most
   of it (recall >= ``partial_min_share``: it bleeds far over the table).
8. ``toppled_or_lost``: it tilted more than ``toppled_tilt_deg`` out of its resting
   orientation, its origin travelled more than ``shoved_path_m`` in total (summed over
   frames), or fewer than ``lost_visible_fraction`` of the pixels it showed in the first
   frame after the camera move are visible at the end.
9. ``moved_not_segmented``: it moved, and none of the above.

A ``toppled_or_lost`` object's ``why`` says which rule put it there: ``not_visible``
(rule 1), else the first of ``toppled``, ``shoved``, ``mostly_hidden`` that holds.

Nudge outcomes
--------------
An object *moved in a nudge* if between the frame before and the frame after the nudge
its origin moved at least ``moved_translation_m`` or it turned at least
``moved_rotation_deg``. It was *finished* if it had IoU >= ``well_iou`` in the hypothesis
before the nudge, scored against the ground truth of that hypothesis' own frame (before
the first nudge the hypothesis is empty: nothing is finished). First rule that holds:

1. ``no_contact``: the robot reported no contact.
2. ``nothing_moved``: contact, but no object moved (whatever the clusters said).
3. ``contact_no_motion_seen``: something moved, but the step found no motion cluster.
4. ``moved_only_finished``: every object that moved was already finished.
5. ``moved_something_new``: an object that was not finished moved.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from nudgeseg.eval.metrics import DR_HIGH, DR_LOW, match_segments, unique_inverse
from nudgeseg.sim.objects import PROCEDURAL_STEMS

__all__ = [
    "NUDGE_OUTCOMES",
    "OBJECT_CLASSES",
    "AnatomyConfig",
    "NudgeAnatomy",
    "ObjectAnatomy",
    "ObjectMotion",
    "SegmentCover",
    "TrialAnatomy",
    "best_segments",
    "classify_objects",
    "finished_objects",
    "moved_between",
    "nudge_anatomy",
    "nudge_outcome",
    "object_class",
    "object_kind",
    "object_motion",
    "pile_members",
]

#: Object classes, in the order reports show them (not the order of precedence).
OBJECT_CLASSES: tuple[str, ...] = (
    "well",
    "partly",
    "partial",
    "merged",
    "never_moved_in_pile",
    "never_moved_outside_pile",
    "toppled_or_lost",
    "moved_not_segmented",
)
#: What :func:`object_kind` calls a glued group.
GLUED_KIND = "glued group"
_PROCEDURAL_NAME = re.compile(
    "(" + "|".join(re.escape(s) for s in sorted(set(PROCEDURAL_STEMS.values()))) + r")\d+"
)


def object_kind(name: str) -> str:
    """The kind of object an instance name stands for, to pool objects across scenes.

    A glued group (``"a+b"``) is :data:`GLUED_KIND`; a procedural part (``"rock3"``,
    ``"moss0"``: the number is its place in the scene) is its stem (``"rock"``); an
    object read from a folder keeps its name (``"004_sugar_box"``), which is the same
    object in every scene.
    """
    if "+" in name:
        return GLUED_KIND
    m = _PROCEDURAL_NAME.fullmatch(name)
    return m.group(1) if m else name


#: Nudge outcomes, in the order reports show them.
NUDGE_OUTCOMES: tuple[str, ...] = (
    "no_contact",
    "nothing_moved",
    "contact_no_motion_seen",
    "moved_only_finished",
    "moved_something_new",
)


@dataclass(frozen=True)
class AnatomyConfig:
    """Thresholds of the object classes and nudge outcomes (module docstring)."""

    well_iou: float = DR_HIGH  # IoU of a well segmented (and a finished) object: DR_75's τ
    partly_iou: float = DR_LOW  # IoU of a partly segmented object: DR_50's τ
    partial_min_share: float = 0.5  # precision or recall of the best segment for `partial`
    partial_min_recall: float = 0.1  # least share of the object its best segment must cover
    merged_min_cover: float = 0.3  # share of each of two objects one segment covers: `merged`
    moved_translation_m: float = 0.003  # origin displacement that counts as moving, m
    moved_rotation_deg: float = 5.0  # rotation that counts as moving, degrees
    in_pile_min_fraction: float = 0.5  # share of its pixels inside the hull: in the pile
    toppled_tilt_deg: float = 30.0  # tilt out of the resting orientation: toppled, degrees
    shoved_path_m: float = 0.03  # total distance travelled: shoved, m
    lost_visible_fraction: float = 0.25  # end / start visible pixels below this: lost
    min_visible_px: int | None = None  # the metrics' visibility rule; None = its default

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "min_visible_px":
                if v is not None and v < 0:
                    raise ValueError(f"min_visible_px must be >= 0 or None, got {v}")
            elif not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{f.name} must be finite and >= 0, got {v}")
        if not self.partly_iou <= self.well_iou:
            raise ValueError(
                f"partly_iou ({self.partly_iou}) must not exceed well_iou ({self.well_iou})"
            )


# ---------------------------------------------------------------------------- motion


@dataclass(frozen=True, eq=False)  # eq=False: holds arrays
class ObjectMotion:
    """How each of ``K`` objects moved over a trial, relative to the first frame."""

    max_shift_m: NDArray[np.float64]  # (K,) largest distance of the origin from its start, m
    path_m: NDArray[np.float64]  # (K,) distance the origin travelled, summed over frames, m
    max_rotation_deg: NDArray[np.float64]  # (K,) largest rotation from the start, degrees
    max_tilt_deg: NDArray[np.float64]  # (K,) largest tilt of the start's up axis, degrees


def _check_poses(poses: NDArray[np.float64], name: str, ndim: int) -> NDArray[np.float64]:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != ndim or p.shape[-2:] != (4, 4) or not np.all(np.isfinite(p)):
        want = "(F, K, 4, 4)" if ndim == 4 else "(K, 4, 4)"
        raise ValueError(f"{name} must be finite poses of shape {want}, got shape {p.shape}")
    return p


def _angles_deg(
    ra: NDArray[np.float64], rb: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rotation angle and tilt (angle the world up axis turns through) from ``ra`` to
    ``rb``, both ``(..., 3, 3)``; the tilt ignores turns about the vertical."""
    rel = rb @ np.swapaxes(ra, -1, -2)  # world-frame rotation taking ra to rb
    cos_rot = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    rot = np.degrees(np.arccos(np.clip(cos_rot, -1.0, 1.0)))
    tilt = np.degrees(np.arccos(np.clip(rel[..., 2, 2], -1.0, 1.0)))
    return rot, tilt


def object_motion(poses: NDArray[np.float64]) -> ObjectMotion:
    """Displacement, path length, rotation and tilt of every object over a trial.

    Parameters
    ----------
    poses : (F, K, 4, 4) float ndarray
        World transforms of ``K`` objects in each of ``F >= 1`` frames, in time order;
        translations in metres.

    Returns
    -------
    ObjectMotion

    Raises
    ------
    ValueError
        If ``poses`` is not finite, of that shape, with at least one frame.
    """
    p = _check_poses(poses, "poses", 4)
    if p.shape[0] == 0:
        raise ValueError("poses must hold at least one frame, got 0")
    t, r = p[..., :3, 3], p[..., :3, :3]
    shift = np.linalg.norm(t - t[:1], axis=-1)  # (F, K)
    steps = np.linalg.norm(np.diff(t, axis=0), axis=-1)  # (F - 1, K)
    rot, tilt = _angles_deg(r[:1], r)
    return ObjectMotion(
        max_shift_m=shift.max(axis=0),
        path_m=steps.sum(axis=0),
        max_rotation_deg=rot.max(axis=0),
        max_tilt_deg=tilt.max(axis=0),
    )


def moved_between(
    before: NDArray[np.float64], after: NDArray[np.float64], *, config: AnatomyConfig
) -> NDArray[np.bool_]:
    """Which objects moved between two frames.

    Parameters
    ----------
    before, after : (K, 4, 4) float ndarray
        Object poses in the frame before and after a nudge, metres.
    config : AnatomyConfig
        ``moved_translation_m`` and ``moved_rotation_deg`` say what counts as moving.

    Returns
    -------
    (K,) bool ndarray
        True where the origin moved at least ``moved_translation_m`` or the object turned
        at least ``moved_rotation_deg``.
    """
    a, b = _check_poses(before, "before", 3), _check_poses(after, "after", 3)
    if a.shape != b.shape:
        raise ValueError(f"before and after must have the same shape, got {a.shape} and {b.shape}")
    shift = np.linalg.norm(b[:, :3, 3] - a[:, :3, 3], axis=-1)
    rot, _ = _angles_deg(a[:, :3, :3], b[:, :3, :3])
    moved: NDArray[np.bool_] = (shift >= config.moved_translation_m) | (
        rot >= config.moved_rotation_deg
    )
    return moved


# -------------------------------------------------------------------------- segments


@dataclass(frozen=True)
class SegmentCover:
    """The predicted segment with the most pixels on one object, and how it lies."""

    segment: int  # its label; 0 when no segment touches the object
    precision: float  # |s ∩ g| / |s|; 0 without a segment
    recall: float  # |s ∩ g| / |g|; 0 without a segment
    other_cover: float  # the largest share of another object that s covers; 0 if none


def _check_labels(a: NDArray[np.integer], name: str) -> NDArray[np.int64]:
    arr = np.asarray(a)
    if arr.ndim != 2 or arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(
            f"{name} must be a non-empty 2-D integer label image, got shape {arr.shape} "
            f"and dtype {arr.dtype}"
        )
    if arr.min() < 0:
        raise ValueError(f"{name} must hold labels >= 0, got {int(arr.min())}")
    return arr.astype(np.int64, copy=False)


def best_segments(
    pred: NDArray[np.integer], gt: NDArray[np.integer], labels: Sequence[int]
) -> dict[int, SegmentCover]:
    """The best-overlapping segment of each object in ``labels``.

    Parameters
    ----------
    pred, gt : (H, W) integer ndarray
        Predicted and ground-truth label images of the same frame, 0 = background.
    labels : sequence of int
        Ground-truth labels to describe (absent ones get an empty cover).

    Returns
    -------
    dict
        ``{label: SegmentCover}``; ties between segments go to the lower label.
    """
    p, g = _check_labels(pred, "pred"), _check_labels(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred and gt must have the same shape, got {p.shape} and {g.shape}")
    pu, pi = unique_inverse(p)
    gu, gi = unique_inverse(g)
    table = np.bincount(pi.ravel() * gu.size + gi.ravel(), minlength=pu.size * gu.size)
    table = table.reshape(pu.size, gu.size)
    table[pu == 0, :] = 0  # background is no segment
    seg_area, obj_area = table.sum(axis=1), np.bincount(gi.ravel(), minlength=gu.size)
    share = table / np.maximum(obj_area, 1)[None, :]  # share of each object per segment
    share[:, gu == 0] = 0.0
    out: dict[int, SegmentCover] = {}
    for lab in labels:
        j = np.searchsorted(gu, lab)
        if j >= gu.size or gu[j] != lab or lab == 0 or not table[:, j].any():
            out[int(lab)] = SegmentCover(0, 0.0, 0.0, 0.0)
            continue
        i = int(np.argmax(table[:, j]))
        others = np.delete(share[i], j)
        out[int(lab)] = SegmentCover(
            segment=int(pu[i]),
            precision=float(table[i, j] / seg_area[i]),
            recall=float(share[i, j]),
            other_cover=float(others.max()) if others.size else 0.0,
        )
    return out


def pile_members(
    gt: NDArray[np.integer],
    hull: NDArray[np.bool_] | None,
    n_objects: int,
    *,
    config: AnatomyConfig,
) -> NDArray[np.bool_]:
    """Which objects lie inside the pile hull.

    Parameters
    ----------
    gt : (H, W) integer ndarray
        Ground truth of the frame the hull lives in (the view after the camera move).
    hull : (H, W) bool ndarray or None
        The active step's pile hull; ``None`` (no pile found) puts no object inside.
    n_objects : int
        ``K``: objects are labels 1..K.

    Returns
    -------
    (K,) bool ndarray
        True where at least ``in_pile_min_fraction`` of the object's visible pixels lie
        inside the hull (False for an object not visible in ``gt``).
    """
    g = _check_labels(gt, "gt")
    if hull is None:
        return np.zeros(n_objects, bool)
    h = np.asarray(hull, dtype=bool)
    if h.shape != g.shape:
        raise ValueError(f"hull must have the shape of gt {g.shape}, got {h.shape}")
    area = np.bincount(g.ravel(), minlength=n_objects + 1)[1 : n_objects + 1]
    inside = np.bincount(g[h], minlength=n_objects + 1)[1 : n_objects + 1]
    member: NDArray[np.bool_] = (area > 0) & (
        inside >= config.in_pile_min_fraction * np.maximum(area, 1)
    )
    return member


# --------------------------------------------------------------------------- objects


def object_class(
    *,
    evaluated: bool,
    iou: float,
    cover: SegmentCover,
    never_moved: bool,
    in_pile: bool,
    toppled_or_lost: bool,
    config: AnatomyConfig,
) -> str:
    """The class of one object: the first rule of the module docstring that holds.

    Parameters
    ----------
    evaluated : bool
        Whether the object has the metrics' ``min_visible_px`` pixels at the end.
    iou : float
        IoU with its matched segment at the end (0 when unmatched).
    cover : SegmentCover
        Its best-overlapping segment at the end.
    never_moved, in_pile : bool
        It never moved over the trial; it lies inside the pile hull.
    toppled_or_lost : bool
        It tilted, travelled too far, or mostly left the view (rule 8).

    Returns
    -------
    str
        One of :data:`OBJECT_CLASSES`.
    """
    c = config
    if not evaluated:
        return "toppled_or_lost"
    if iou >= c.well_iou:
        return "well"
    if iou >= c.partly_iou:
        return "partly"
    if never_moved:
        return "never_moved_in_pile" if in_pile else "never_moved_outside_pile"
    if cover.segment and min(cover.recall, cover.other_cover) >= c.merged_min_cover:
        return "merged"
    if (
        cover.segment
        and cover.recall >= c.partial_min_recall
        and max(cover.precision, cover.recall) >= c.partial_min_share
    ):
        return "partial"
    if toppled_or_lost:
        return "toppled_or_lost"
    return "moved_not_segmented"


@dataclass(frozen=True)
class ObjectAnatomy:
    """One ground-truth object at the end of a trial, its class and the facts behind it."""

    label: int  # ground-truth label (1..K)
    name: str  # instance name, "" when not given
    cls: str  # one of OBJECT_CLASSES
    why: str  # toppled_or_lost only: "not_visible", "toppled", "shoved" or "mostly_hidden"
    iou: float  # IoU with its matched segment in the final frame, 0 if unmatched
    segment: int  # best-overlapping segment in the final frame, 0 if none
    precision: float  # of that segment on the object
    recall: float  # share of the object that segment covers
    other_cover: float  # largest share of another object that segment covers
    max_shift_m: float  # largest distance from its start over the trial, m
    path_m: float  # distance travelled over the trial, m
    max_tilt_deg: float  # largest tilt out of its resting orientation, degrees
    in_pile: bool  # inside the active step's pile hull
    visible_px: int  # visible pixels in the final frame
    initial_visible_px: int  # visible pixels after the camera move

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form, floats rounded to 6 digits (``class`` for ``cls``)."""
        d = asdict(self)
        d["class"] = d.pop("cls")
        return {k: round(v, 6) if isinstance(v, float) else v for k, v in d.items()}


def _motion_flags(
    motion: ObjectMotion,
    start_px: NDArray[np.integer],
    end_px: NDArray[np.integer],
    *,
    config: AnatomyConfig,
) -> tuple[NDArray[np.bool_], dict[str, NDArray[np.bool_]]]:
    """``(K,)`` "never moved" and the causes of rule 8 (toppled, shoved, mostly hidden),
    in the order the ``why`` field names the first that holds; ``start_px`` and
    ``end_px`` are the ``(K,)`` visible pixels after the camera move and at the end."""
    never = (motion.max_shift_m < config.moved_translation_m) & (
        motion.max_rotation_deg < config.moved_rotation_deg
    )
    causes = {
        "toppled": motion.max_tilt_deg > config.toppled_tilt_deg,
        "shoved": motion.path_m > config.shoved_path_m,
        "mostly_hidden": (start_px > 0) & (end_px < config.lost_visible_fraction * start_px),
    }
    return never, causes


def classify_objects(
    pred: NDArray[np.integer],
    gt_final: NDArray[np.integer],
    gt_initial: NDArray[np.integer],
    hull: NDArray[np.bool_] | None,
    poses: NDArray[np.float64],
    *,
    names: Sequence[str] | None = None,
    config: AnatomyConfig = AnatomyConfig(),
) -> tuple[ObjectAnatomy, ...]:
    """The class of every ground-truth object of a trial (module docstring).

    Parameters
    ----------
    pred, gt_final : (H, W) integer ndarray
        The final hypothesis and the ground truth of its (the final) frame.
    gt_initial : (H, W) integer ndarray
        Ground truth of the view after the camera move (the frame the hull lives in).
    hull : (H, W) bool ndarray or None
        The active step's pile hull, in the pixels of ``gt_initial``; None without a pile.
    poses : (F, K, 4, 4) float ndarray
        Object poses in every frame of the trial; object ``k`` has label ``k + 1``.
    names : sequence of str, optional
        ``K`` instance names.

    Returns
    -------
    tuple of ObjectAnatomy
        One per object, in label order.
    """
    motion = object_motion(poses)
    k = motion.path_m.size
    if names is not None and len(names) != k:
        raise ValueError(f"names must hold one name per object ({k}), got {len(names)}")
    if np.shape(gt_initial) != np.shape(gt_final):
        raise ValueError(
            f"gt_initial must have the shape of gt_final {np.shape(gt_final)}, "
            f"got {np.shape(gt_initial)}"
        )
    m = match_segments(pred, gt_final, min_visible_px=config.min_visible_px)
    iou = dict(zip(m.gt_labels, m.per_object_iou, strict=True))
    labels = list(range(1, k + 1))
    covers = best_segments(pred, gt_final, labels)
    members = pile_members(gt_initial, hull, k, config=config)
    end_px = np.bincount(np.asarray(gt_final).ravel(), minlength=k + 1)[1 : k + 1]
    start_px = np.bincount(np.asarray(gt_initial).ravel(), minlength=k + 1)[1 : k + 1]
    never, causes = _motion_flags(motion, start_px, end_px, config=config)
    disturbed = np.logical_or.reduce(list(causes.values()))
    out = []
    for j, lab in enumerate(labels):
        cls = object_class(
            evaluated=lab in iou,
            iou=iou.get(lab, 0.0),
            cover=covers[lab],
            never_moved=bool(never[j]),
            in_pile=bool(members[j]),
            toppled_or_lost=bool(disturbed[j]),
            config=config,
        )
        why = ""
        if cls == "toppled_or_lost":
            why = "not_visible" if lab not in iou else next(c for c, v in causes.items() if v[j])
        out.append(
            ObjectAnatomy(
                label=lab,
                name=names[j] if names is not None else "",
                cls=cls,
                why=why,
                iou=float(iou.get(lab, 0.0)),
                **asdict(covers[lab]),
                max_shift_m=float(motion.max_shift_m[j]),
                path_m=float(motion.path_m[j]),
                max_tilt_deg=float(motion.max_tilt_deg[j]),
                in_pile=bool(members[j]),
                visible_px=int(end_px[j]),
                initial_visible_px=int(start_px[j]),
            )
        )
    return tuple(out)


# ---------------------------------------------------------------------------- nudges


def finished_objects(
    hypothesis: NDArray[np.integer],
    gt: NDArray[np.integer],
    n_objects: int,
    *,
    config: AnatomyConfig = AnatomyConfig(),
) -> NDArray[np.bool_]:
    """Which objects a hypothesis already segments well.

    Parameters
    ----------
    hypothesis, gt : (H, W) integer ndarray
        A hypothesis and the ground truth of its own frame.
    n_objects : int
        ``K``: objects are labels 1..K.

    Returns
    -------
    (K,) bool ndarray
        True where the object's matched IoU is at least ``well_iou`` (objects below the
        metrics' visibility threshold are not finished).
    """
    m = match_segments(hypothesis, gt, min_visible_px=config.min_visible_px)
    done = np.zeros(n_objects, bool)
    for lab, v in zip(m.gt_labels, m.per_object_iou, strict=True):
        if 1 <= lab <= n_objects and v >= config.well_iou:
            done[lab - 1] = True
    return done


def nudge_outcome(
    *,
    contact: bool,
    n_clusters: int,
    moved: NDArray[np.bool_],
    finished: NDArray[np.bool_],
) -> str:
    """The outcome of one nudge: the first rule of the module docstring that holds.

    Parameters
    ----------
    contact : bool
        Whether the robot reported contact (``StepRecord.contact``).
    n_clusters : int
        Motion clusters the step found (``StepRecord.n_clusters``).
    moved, finished : (K,) bool ndarray
        Objects that moved in the nudge; objects finished before it.

    Returns
    -------
    str
        One of :data:`NUDGE_OUTCOMES`.
    """
    mv, fin = np.asarray(moved, dtype=bool), np.asarray(finished, dtype=bool)
    if mv.shape != fin.shape or mv.ndim != 1:
        raise ValueError(
            f"moved and finished must be (K,) of one shape, got {mv.shape} and {fin.shape}"
        )
    if n_clusters < 0:
        raise ValueError(f"n_clusters must be >= 0, got {n_clusters}")
    if not contact:
        return "no_contact"
    if not mv.any():
        return "nothing_moved"
    if n_clusters == 0:
        return "contact_no_motion_seen"
    if fin[mv].all():
        return "moved_only_finished"
    return "moved_something_new"


@dataclass(frozen=True)
class NudgeAnatomy:
    """One nudge, its outcome and the objects behind it."""

    index: int  # StepRecord.index
    outcome: str  # one of NUDGE_OUTCOMES
    moved: tuple[int, ...]  # labels of the objects that moved in it
    unfinished_moved: tuple[int, ...]  # those of them not finished before it

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return {
            "index": self.index,
            "outcome": self.outcome,
            "moved": list(self.moved),
            "unfinished_moved": list(self.unfinished_moved),
        }


def nudge_anatomy(
    index: int,
    *,
    contact: bool,
    n_clusters: int,
    moved: NDArray[np.bool_],
    finished: NDArray[np.bool_],
) -> NudgeAnatomy:
    """:func:`nudge_outcome` with the labels of the moved and unfinished objects."""
    outcome = nudge_outcome(contact=contact, n_clusters=n_clusters, moved=moved, finished=finished)
    mv = np.asarray(moved, dtype=bool)
    new = mv & ~np.asarray(finished, dtype=bool)
    return NudgeAnatomy(
        index,
        outcome,
        tuple(int(k) + 1 for k in np.flatnonzero(mv)),
        tuple(int(k) + 1 for k in np.flatnonzero(new)),
    )


# ----------------------------------------------------------------------------- trial


@dataclass(frozen=True)
class TrialAnatomy:
    """The failure anatomy of one trial: every object's class and every nudge's outcome."""

    objects: tuple[ObjectAnatomy, ...]
    nudges: tuple[NudgeAnatomy, ...]

    def object_counts(self) -> dict[str, int]:
        """``{class: objects}`` over every class of :data:`OBJECT_CLASSES`."""
        return {c: sum(o.cls == c for o in self.objects) for c in OBJECT_CLASSES}

    def nudge_counts(self) -> dict[str, int]:
        """``{outcome: nudges}`` over every outcome of :data:`NUDGE_OUTCOMES`."""
        return {c: sum(n.outcome == c for n in self.nudges) for c in NUDGE_OUTCOMES}

    def to_dict(self) -> dict[str, Any]:
        """The ``anatomy`` field of ``results.jsonl`` and ``result.json``."""
        return {
            "objects": self.object_counts(),
            "nudges": self.nudge_counts(),
            "per_object": [o.to_dict() for o in self.objects],
            "per_nudge": [n.to_dict() for n in self.nudges],
        }
