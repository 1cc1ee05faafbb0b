"""Passive single-frame baselines: class-agnostic image segmenters from scikit-image.

They stand where Mask R-CNN and PointRend stood in the paper's Table II: passive methods
that see one frame and no motion. The paper's COCO-trained networks (and their weights)
cannot be had here, so two classical, well-kept, class-agnostic segmenters take their
place, named for what they are:

- ``passive-fh``: Felzenszwalb-Huttenlocher graph segmentation
  (:func:`skimage.segmentation.felzenszwalb`);
- ``passive-ws``: a marker watershed on the image's gradient magnitude
  (Sobel of a Gaussian-smoothed image, :func:`skimage.segmentation.watershed`), with
  markers at the connected low-gradient regions.

Both see the monochrome frame, as NudgeSeg does (the paper's "Mono" columns).

Resolution
----------
Every frame is resized to ``work_width`` pixels wide (aspect kept) before segmenting and
the labels are resized back with nearest-neighbour interpolation. Parameters in pixels
therefore mean the same at any camera resolution, and an 800 x 600 frame costs about
0.1 s instead of 0.5 s. ``work_width`` is fixed for cost, not tuned (in a first look at
four frames, FH at 400 px was not worse than at full resolution).

Background
----------
These segmenters partition the *whole* image, the table included; the metrics expect
0 = background. The rule used, with no ground truth: **every segment touching the image
border is background**. In every sequence the pile sits in the middle of the view and
the table reaches all four borders, so the table's segments (the textured table is cut
into many) that reach the border are removed. Table fragments enclosed by objects or not
reaching the border stay and count as false segments, and an object cut by the border
would be dropped (the simulator keeps piles in view). Against dropping only the largest
border segment, on 16 tuning frames the rule leaves the paper's metrics as they are (IoU
matches segments to objects, so table segments do not lower it: FH 0.397 either way) and
raises the UOIS overlap precision from 0.04 to 0.11 (FH) and from 0.05 to 0.08 (WS): even
so most of what these segmenters return off the objects is table.

Tuning
------
:func:`tune` grid-searches the parameters on scenes of tuning seeds
(:data:`nudgeseg.eval.sequences.TUNING_SEEDS`) with the evaluation protocol (best time
index over a trial's frames, mean IoU over trials). ``benchmarks/tune_baselines.py``
reproduces :data:`FROZEN_PARAMS`, which are then frozen: evaluation never tunes.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from nudgeseg.eval.metrics import best_over_time, score_segmentation, unique_inverse

__all__ = [
    "FROZEN_PARAMS",
    "SEGMENTERS",
    "FelzenszwalbParams",
    "PassiveSegmenter",
    "TuningResult",
    "WatershedParams",
    "drop_border_segments",
    "segment",
    "tune",
]


@dataclass(frozen=True)
class FelzenszwalbParams:
    """Felzenszwalb-Huttenlocher graph segmentation, on the frame resized to ``work_width``."""

    scale: float = 100.0  # k of FH: larger gives larger segments (grey levels 0-1 scaled)
    sigma: float = 0.8  # Gaussian pre-smoothing, pixels at work_width
    min_size: int = 50  # segments below this are merged into a neighbour, pixels at work_width
    work_width: int = 400  # the frame is resized to this width before segmenting, pixels

    def __post_init__(self) -> None:
        if not self.scale > 0:
            raise ValueError(f"scale must be positive, got {self.scale}")
        if not self.sigma >= 0:
            raise ValueError(f"sigma must be >= 0, got {self.sigma}")
        if self.min_size < 1:
            raise ValueError(f"min_size must be >= 1 pixel, got {self.min_size}")
        if self.work_width < 16:
            raise ValueError(f"work_width must be >= 16 pixels, got {self.work_width}")


@dataclass(frozen=True)
class WatershedParams:
    """Marker watershed on the gradient magnitude, on the frame resized to ``work_width``."""

    sigma: float = 2.0  # Gaussian smoothing before the Sobel gradient, pixels at work_width
    marker_gradient: float = 2.0  # markers: gradient below this, grey levels per pixel
    min_marker_px: int = 20  # connected marker regions smaller than this are dropped, pixels
    compactness: float = 0.0  # compact watershed weight (0 = classical watershed)
    work_width: int = 400  # the frame is resized to this width before segmenting, pixels

    def __post_init__(self) -> None:
        if not self.sigma >= 0:
            raise ValueError(f"sigma must be >= 0, got {self.sigma}")
        if not self.marker_gradient > 0:
            raise ValueError(f"marker_gradient must be positive, got {self.marker_gradient}")
        if self.min_marker_px < 1:
            raise ValueError(f"min_marker_px must be >= 1 pixel, got {self.min_marker_px}")
        if not self.compactness >= 0:
            raise ValueError(f"compactness must be >= 0, got {self.compactness}")
        if self.work_width < 16:
            raise ValueError(f"work_width must be >= 16 pixels, got {self.work_width}")


Params = FelzenszwalbParams | WatershedParams


def _check_image(image: Any) -> NDArray[np.uint8]:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 2:
        raise ValueError(
            "image must be a (H, W) uint8 grey frame, got "
            f"{type(image).__name__} {getattr(image, 'dtype', '?')} {getattr(image, 'shape', '?')}"
        )
    if min(image.shape) < 2:
        raise ValueError(f"image must be at least 2 x 2 pixels, got shape {image.shape}")
    return image


def _to_work(image: NDArray[np.uint8], work_width: int) -> NDArray[np.uint8]:
    h, w = image.shape
    if w == work_width:
        return image
    wh = max(2, int(round(h * work_width / w)))
    interp = cv2.INTER_AREA if work_width < w else cv2.INTER_LINEAR
    return np.asarray(cv2.resize(image, (work_width, wh), interpolation=interp), dtype=np.uint8)


def _from_work(labels: NDArray[np.integer], shape: tuple[int, int]) -> NDArray[np.int32]:
    lab = labels.astype(np.int32)
    if lab.shape == shape:
        return lab
    # INTER_NEAREST keeps label values; int32 is supported by cv2.resize for it.
    return np.asarray(
        cv2.resize(lab, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST), dtype=np.int32
    )


def _felzenszwalb(image: NDArray[np.uint8], p: FelzenszwalbParams) -> NDArray[np.int32]:
    from skimage.segmentation import felzenszwalb

    work = _to_work(image, p.work_width)
    lab = felzenszwalb(work, scale=p.scale, sigma=p.sigma, min_size=p.min_size)
    return _from_work(lab + 1, image.shape)


def _watershed(image: NDArray[np.uint8], p: WatershedParams) -> NDArray[np.int32]:
    from skimage.filters import gaussian, sobel
    from skimage.segmentation import watershed

    # Grey levels 0-255, so that the Sobel magnitude is in grey levels per pixel.
    work = _to_work(image, p.work_width).astype(np.float64)
    smooth = gaussian(work, sigma=p.sigma, preserve_range=True) if p.sigma > 0 else work
    grad = sobel(smooth)
    low = grad < p.marker_gradient
    markers, n = ndimage.label(low)
    if n:
        sizes = np.bincount(markers.ravel(), minlength=n + 1)
        keep = sizes >= p.min_marker_px
        keep[0] = False
        remap = np.zeros(n + 1, dtype=np.int32)
        remap[keep] = np.arange(1, int(keep.sum()) + 1)
        markers = remap[markers]
    if not markers.any():
        # No marker survives (a flat or tiny image): one segment, the whole frame.
        return np.ones(image.shape, dtype=np.int32)
    lab = watershed(grad, markers, compactness=p.compactness)
    return _from_work(lab, image.shape)


def drop_border_segments(labels: NDArray[np.integer]) -> NDArray[np.uint16]:
    """Background rule of the passive baselines: segments touching the border become 0.

    Parameters
    ----------
    labels : (H, W) integer ndarray
        A partition of the image into segments (any values; 0 is a segment like any other).

    Returns
    -------
    (H, W) uint16 ndarray
        0 where a segment touches the image border, the other segments renumbered 1..K in
        order of their original value.

    Raises
    ------
    ValueError
        If ``labels`` is not a 2-D integer array.
    """
    lab = np.asarray(labels)
    if lab.ndim != 2 or not np.issubdtype(lab.dtype, np.integer) or lab.size == 0:
        raise ValueError(f"labels must be a non-empty (H, W) integer array, got {lab.shape}")
    values, index = unique_inverse(lab)
    border = np.unique(np.concatenate([index[0], index[-1], index[:, 0], index[:, -1]]))
    keep = np.ones(values.size, dtype=bool)
    keep[border] = False
    if int(keep.sum()) > np.iinfo(np.uint16).max:
        raise ValueError(f"labels hold {int(keep.sum())} inner segments, more than uint16 holds")
    remap = np.zeros(values.size, dtype=np.uint16)
    remap[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.uint16)
    return remap[index]


@dataclass(frozen=True)
class PassiveSegmenter:
    """A registered passive baseline: what it is, how it runs, what tuning searched."""

    name: str  # registry key (a method name of the evaluation)
    description: str  # one honest line for reports
    run: Callable[[NDArray[np.uint8], Any], NDArray[np.int32]]  # (image, params) -> partition
    params_type: type  # FelzenszwalbParams or WatershedParams
    grid: Mapping[str, tuple[Any, ...]]  # the default tuning grid, field -> values


#: The frozen parameters: the best points of the default grids found by
#: ``python benchmarks/tune_baselines.py --seeds 2 --max-frames 6`` (tuning seeds 0 and 1
#: of each of the four sequences, 800 x 600, 6 frames per trial spread over the default
#: NudgeSeg interaction; 8 trials). Objective (mean best-frame IoU): passive-fh 0.544
#: (next best 0.540), passive-ws 0.526 (next best 0.493). Both optima lie inside their
#: grids. Evaluation (seeds 1000+) never tunes.
FROZEN_PARAMS: dict[str, Params] = {
    "passive-fh": FelzenszwalbParams(scale=100.0, sigma=0.8, min_size=150),
    "passive-ws": WatershedParams(sigma=2.0, marker_gradient=2.0, min_marker_px=20),
}

SEGMENTERS: dict[str, PassiveSegmenter] = {
    "passive-fh": PassiveSegmenter(
        name="passive-fh",
        description="Felzenszwalb-Huttenlocher graph segmentation (scikit-image), "
        "border segments as background; stands in for Mask R-CNN / PointRend",
        run=_felzenszwalb,
        params_type=FelzenszwalbParams,
        grid={
            "scale": (50.0, 100.0, 200.0, 400.0),
            "sigma": (0.5, 0.8, 1.5),
            "min_size": (20, 50, 150, 400),
        },
    ),
    "passive-ws": PassiveSegmenter(
        name="passive-ws",
        description="marker watershed on the Sobel gradient magnitude (scikit-image), "
        "border segments as background; stands in for Mask R-CNN / PointRend",
        run=_watershed,
        params_type=WatershedParams,
        grid={
            "sigma": (1.0, 2.0, 4.0),
            "marker_gradient": (1.0, 2.0, 4.0, 8.0),
            "min_marker_px": (10, 20, 60),
        },
    ),
}


def _lookup(name: str) -> PassiveSegmenter:
    if name not in SEGMENTERS:
        raise ValueError(f"unknown passive segmenter {name!r}: choose one of {list(SEGMENTERS)}")
    return SEGMENTERS[name]


def segment(
    image: NDArray[np.uint8], *, method: str = "passive-fh", params: Params | None = None
) -> NDArray[np.uint16]:
    """Segment one grey frame with a passive baseline; the border segments are background.

    Parameters
    ----------
    image : (H, W) uint8 ndarray
        Monochrome frame.
    method : str
        A key of :data:`SEGMENTERS`.
    params : FelzenszwalbParams or WatershedParams, optional
        The segmenter's parameters; ``None`` takes :data:`FROZEN_PARAMS`.

    Returns
    -------
    (H, W) uint16 ndarray
        0 = background (border segments), 1..K = segments.

    Raises
    ------
    ValueError
        On an unknown ``method``, parameters of the wrong type, or a bad ``image``.
    """
    seg = _lookup(method)
    p = FROZEN_PARAMS[method] if params is None else params
    if not isinstance(p, seg.params_type):
        raise ValueError(
            f"params for {method!r} must be {seg.params_type.__name__}, got {type(p).__name__}"
        )
    return drop_border_segments(seg.run(_check_image(image), p))


@dataclass(frozen=True)
class TuningResult:
    """Outcome of :func:`tune`: the best parameters and the score of every grid point."""

    method: str  # the segmenter tuned
    params: Params  # the best grid point
    score: float  # its objective: mean over trials of best-over-time IoU
    table: tuple[tuple[Params, float], ...]  # every grid point with its objective, best first


def tune(
    method: str,
    trials: Sequence[Sequence[tuple[NDArray[np.uint8], NDArray[np.uint16]]]],
    *,
    grid: Mapping[str, Sequence[Any]] | None = None,
    base: Params | None = None,
) -> TuningResult:
    """Grid-search a passive segmenter's parameters with the evaluation protocol.

    Each trial is scored at its best time index (:func:`~nudgeseg.eval.metrics.best_over_time`:
    highest IoU over its frames, as in the paper's Sec. III-B); the objective is the mean of
    those IoUs over trials. Ties keep the earlier grid point.

    Parameters
    ----------
    method : str
        A key of :data:`SEGMENTERS`.
    trials : sequence of sequences of (image, gt)
        Per tuning trial, its frames in time order: ``(H, W)`` uint8 frame and the
        ``(H, W)`` uint16 ground-truth labels of the same frame. Use tuning seeds only.
    grid : mapping of field name to values, optional
        Values to try per parameter field; ``None`` takes the segmenter's default grid.
    base : params, optional
        Values of the fields the grid leaves out; ``None`` takes the dataclass defaults.

    Returns
    -------
    TuningResult

    Raises
    ------
    ValueError
        On an unknown method, no trials, a trial without frames, or a grid naming a field
        the parameters do not have.
    """
    seg = _lookup(method)
    if not trials or any(len(t) == 0 for t in trials):
        raise ValueError("trials must hold at least one trial, each with at least one frame")
    g = dict(seg.grid if grid is None else grid)
    names = {f.name for f in dataclasses.fields(seg.params_type)}
    unknown = sorted(set(g) - names)
    if unknown:
        raise ValueError(f"grid names unknown {seg.params_type.__name__} fields {unknown}")
    start = seg.params_type() if base is None else base
    keys = list(g)
    table: list[tuple[Params, float]] = []
    for values in itertools.product(*(g[k] for k in keys)):
        p = dataclasses.replace(start, **dict(zip(keys, values, strict=True)))
        per_trial = []
        for frames in trials:
            scores = [
                score_segmentation(segment(img, method=method, params=p), gt) for img, gt in frames
            ]
            best = best_over_time(scores).iou
            per_trial.append(0.0 if np.isnan(best) else best)
        table.append((p, float(np.mean(per_trial))))
    ranked = sorted(enumerate(table), key=lambda it: (-it[1][1], it[0]))
    ordered = tuple(t for _, t in ranked)
    return TuningResult(method=method, params=ordered[0][0], score=ordered[0][1], table=ordered)
