"""Dense optical flow and its per-pixel uncertainty rho (Sec. II-A, II-D).

Conventions, stated once for the perception package:

- Flow is ``(H, W, 2)`` float32, ``(dx, dy)`` in pixels, from the *reference* frame
  ``i`` to the *moving* frame ``j``: the scene point seen at pixel ``x`` of ``I_i`` is
  seen at ``x + flow[x]`` in ``I_j``. ``dx`` is along ``u`` (columns), ``dy`` along ``v``
  (rows).
- Uncertainty ``rho`` is ``(H, W)`` float32, non-negative, larger = less certain.

The paper obtains the flow and rho from a PWC-Net whose extra output channels are
trained as heteroscedastic aleatoric uncertainty (Sec. II-D, Eq. 7). Any backend that
implements :class:`FlowEstimator` plugs into the loop; a later PWC-Net backend returns
its own rho through the same :class:`FlowResult`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray

from nudgeseg.perception.checks import check_flow, check_image, check_mask
from nudgeseg.perception.morphology import Box, bounding_box, disk
from nudgeseg.robot.interface import Frame

__all__ = [
    "FlowResult",
    "FlowEstimator",
    "ImageFlowEstimator",
    "DISConfig",
    "DISFlow",
    "OracleFlow",
    "FlowLookup",
    "FLOW_BACKENDS",
    "make_flow_estimator",
    "estimate_crop",
    "changed_box",
    "estimate_where_changed",
    "rho_scale",
    "warp_by_flow",
    "forward_backward_error",
]

FlowLookup = Callable[[int, int], tuple[NDArray[np.float32], NDArray[np.bool_]]]
"""``lookup(i, j) -> (flow (H, W, 2) float32, valid (H, W) bool)`` from frame i to j."""


@dataclass(frozen=True)
class FlowResult:
    """Dense flow from a reference frame to a moving frame, with its uncertainty."""

    flow: NDArray[np.float32]  # (H, W, 2) float32, (dx, dy) pixels, reference -> moving
    uncertainty: NDArray[np.float32]  # (H, W) float32 rho >= 0, larger = less certain


@runtime_checkable
class FlowEstimator(Protocol):
    """Anything that turns two frames into a :class:`FlowResult`.

    An estimator may also offer ``estimate_crop(reference, moving, box) -> FlowResult``:
    the flow and rho of the crop ``box`` of both frames only, ``(h, w, 2)`` and
    ``(h, w)`` for the crop's ``(h, w)``. The loop's interactive steps need the flow
    only around the pile (:func:`estimate_crop`) and use it where it exists; without it
    they crop the full-frame :meth:`estimate`.

    An estimator may also set ``rho_scale`` (float, default 1: :func:`rho_scale`): how
    many of its rho units correspond to one pixel of DIS's forward-backward error. The
    loop multiplies its fixed rho bounds by it (``NudgeSegConfig.max_flow_uncertainty``
    and the raised-pixel bound), which were tuned for DIS.
    """

    name: str

    def estimate(self, reference: Frame, moving: Frame) -> FlowResult:
        """Flow from ``reference`` (frame i) to ``moving`` (frame j) and its rho."""
        ...


def rho_scale(estimator: FlowEstimator) -> float:
    """The estimator's ``rho_scale`` (see :class:`FlowEstimator`), 1 if it has none."""
    value = float(getattr(estimator, "rho_scale", 1.0))
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"flow backend {estimator.name!r} has rho_scale {value}; it must be > 0")
    return value


def estimate_crop(
    estimator: FlowEstimator, reference: Frame, moving: Frame, box: Box | None
) -> FlowResult:
    """The flow ``reference -> moving`` and its rho on the crop ``box`` of both frames.

    Uses the estimator's own ``estimate_crop`` where it has one (the image backends
    run on the crop, which costs in proportion to its area), otherwise crops the
    full-frame :meth:`FlowEstimator.estimate`. ``box`` None is the whole frame.
    """
    crop = getattr(estimator, "estimate_crop", None)
    if box is None:
        if crop is None:
            return estimator.estimate(reference, moving)
        # The whole frame as a crop: a backend that treats crops apart (DIS's
        # crop_finest_scale) does so with the ``roi`` addition off as well.
        h, w = reference.image.shape[:2]
        box = (slice(0, h), slice(0, w))
    if crop is not None:
        return crop(reference, moving, box)  # type: ignore[no-any-return]
    full = estimator.estimate(reference, moving)
    return FlowResult(flow=full.flow[box], uncertainty=full.uncertainty[box])


# Where two frames differ (:func:`changed_box`): a pixel changed when the two images,
# each smoothed by a Gaussian of CHANGE_BLUR_SIGMA_PX, differ there by more than
# CHANGE_THRESHOLD grey levels. The smoothing takes the sensor noise down to a fraction
# of a grey level (the simulator's 1 grey level to about 0.3 in the difference), so 6 is
# far above noise and far below the contrast of any edge that moves; a 3 x 3 opening
# drops what single pixels still pass.
CHANGE_THRESHOLD = 6.0
CHANGE_BLUR_SIGMA_PX = 1.5
# Above this share of the crop changed, the whole crop is solved as before (a camera
# that drifted, a change of light): a smaller window would save little.
CHANGE_MAX_FRACTION = 0.7


def changed_box(
    reference: NDArray[np.uint8], moving: NDArray[np.uint8], *, margin_px: int
) -> Box | None:
    """The box of the pixels where ``reference`` and ``moving`` differ, grown by
    ``margin_px`` and clipped to the images; None where nothing changed.

    A nudge moves a few objects and leaves the rest of the scene still; with a camera
    that holds still between the frames, the flow outside this box is zero (up to the
    flow's own noise). Not in the paper (issue 12's "work where the pile is").
    """
    ref = check_image("reference", reference)
    mov = check_image("moving", moving, ref.shape)
    a = cv2.GaussianBlur(ref.astype(np.float32), (0, 0), CHANGE_BLUR_SIGMA_PX)
    b = cv2.GaussianBlur(mov.astype(np.float32), (0, 0), CHANGE_BLUR_SIGMA_PX)
    changed = (cv2.absdiff(a, b) > CHANGE_THRESHOLD).view(np.uint8)
    opened = cv2.morphologyEx(changed, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    return bounding_box(opened > 0, margin_px=margin_px)


def estimate_where_changed(
    estimator: FlowEstimator,
    reference: Frame,
    moving: Frame,
    box: Box | None,
    *,
    margin_px: int | None,
) -> tuple[FlowResult, Box | None]:
    """:func:`estimate_crop` on the part of the crop ``box`` where the frames changed.

    The flow and rho of the crop, computed only inside :func:`changed_box` of the crop
    (grown by ``margin_px``, which covers what changed by less than the threshold): zero
    flow and zero rho elsewhere, where the images are the same. An estimator with an
    ``estimate_window(reference, moving, box, window)`` method (DIS) solves the window
    with the help of the whole crop; any other is handed the window as its crop. Also
    returns that window within the crop; None where there is no window: the whole crop
    was solved (``margin_px`` None, or more than ``CHANGE_MAX_FRACTION`` of the crop
    changed) or nothing changed (zero flow everywhere).
    """
    h, w = reference.image.shape[:2]
    crop: Box = box if box is not None else (slice(0, h), slice(0, w))
    if margin_px is None:
        return estimate_crop(estimator, reference, moving, box), None
    ch, cw = reference.image[crop].shape[:2]
    window = changed_box(reference.image[crop], moving.image[crop], margin_px=margin_px)
    flow = np.zeros((ch, cw, 2), np.float32)
    rho = np.zeros((ch, cw), np.float32)
    if window is None:
        return FlowResult(flow=flow, uncertainty=rho), None
    # The window starts on a multiple of 8 pixels of the crop, so that the lattices the
    # segmenter subsamples (strides 4 and 2) fall on the same pixels as on the crop.
    rows = slice(window[0].start - window[0].start % 8, window[0].stop)
    cols = slice(window[1].start - window[1].start % 8, window[1].stop)
    window = (rows, cols)
    area = (rows.stop - rows.start) * (cols.stop - cols.start)
    if area > CHANGE_MAX_FRACTION * ch * cw:
        return estimate_crop(estimator, reference, moving, box), None
    in_window = getattr(estimator, "estimate_window", None)
    if in_window is not None:
        part = in_window(reference, moving, crop, window)
    else:
        r0, c0 = crop[0].start or 0, crop[1].start or 0
        whole = (slice(r0 + rows.start, r0 + rows.stop), slice(c0 + cols.start, c0 + cols.stop))
        part = estimate_crop(estimator, reference, moving, whole)
    flow[window] = part.flow
    rho[window] = part.uncertainty
    return FlowResult(flow=flow, uncertainty=rho), window


@functools.lru_cache(maxsize=4)
def _pixel_grid(h: int, w: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Column and row coordinate maps ``(H, W)`` float32 for ``cv2.remap``, read-only.

    Cached because every perception step at a given resolution needs the same maps.
    """
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    xs.setflags(write=False)
    ys.setflags(write=False)
    return xs, ys


def warp_by_flow(
    image: NDArray[Any],
    flow: NDArray[np.float32],
    *,
    interpolation: int = cv2.INTER_LINEAR,
    border_mode: int = cv2.BORDER_REPLICATE,
) -> NDArray[Any]:
    """Sample ``image`` at ``x + flow[x]`` for every pixel ``x`` (backward warping).

    Parameters
    ----------
    image : (H', W') or (H', W', C) array, sampled with ``cv2.remap``.
    flow : (H, W, 2) float32, ``(dx, dy)`` pixels; the output has this flow's (H, W).
    interpolation, border_mode : passed to ``cv2.remap``.

    Returns
    -------
    Array of shape (H, W) or (H, W, C) and ``image``'s dtype: ``out[x] = image[x + flow[x]]``.
    If ``image`` is frame j and ``flow`` goes from i to j, ``out`` is frame j seen from i.
    """
    h, w = flow.shape[:2]
    xs, ys = _pixel_grid(h, w)
    return cv2.remap(
        image, xs + flow[..., 0], ys + flow[..., 1], interpolation, borderMode=border_mode
    )


def forward_backward_error(
    forward: NDArray[np.float32], backward: NDArray[np.float32]
) -> NDArray[np.float32]:
    """Forward-backward inconsistency ``|| f_ij(x) + f_ji(x + f_ij(x)) ||`` in pixels.

    Parameters
    ----------
    forward : (H, W, 2) float32 flow ``f_ij`` from frame i to frame j.
    backward : (H, W, 2) float32 flow ``f_ji`` from frame j to frame i.

    Returns
    -------
    (H, W) float32, pixels. Zero where following the flow to frame j and back returns to
    ``x``; large where ``x`` is occluded in frame j (no true correspondence exists, so the
    two estimates disagree) or where either estimate is wrong.
    """
    forward = check_flow("forward", forward)
    backward = check_flow("backward", backward, forward.shape[:2])
    return _forward_backward_error(forward, backward)


def _forward_backward_error(
    forward: NDArray[np.float32], backward: NDArray[np.float32]
) -> NDArray[np.float32]:
    loop = forward + warp_by_flow(backward, forward)
    return flow_magnitude(loop)


def flow_magnitude(flow: NDArray[np.float32]) -> NDArray[np.float32]:
    """Per-pixel length ``sqrt(dx^2 + dy^2)`` of an ``(H, W, 2)`` float32 flow, (H, W).

    numpy, not ``cv2.magnitude``: OpenCV's result changed in the last bit with the
    buffers' addresses (measured: 1 to 3 pixels in 300 000 at some 4-byte offsets out of
    64, for the same values), so a trial run in a process after other trials could part
    ways with the same trial run first. numpy's float32 products, sums and square roots
    are rounded alike at every address.
    """
    f = np.asarray(flow, dtype=np.float32)
    fx, fy = f[..., 0], f[..., 1]
    return np.sqrt(fx * fx + fy * fy)


_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass(frozen=True)
class DISConfig:
    """Settings of the classical DIS flow backend (Kroeger et al., ECCV 2016).

    The default preset was chosen by measurement at 800 x 600 on one core (OpenCV 5.0):

    - a smooth random texture under a known rotation + scale + translation: mean
      end-point error 0.17 px (``ultrafast``, 5 ms), 0.12 px (``fast``, 9 ms), 0.05 px
      (``medium``, 50 ms); all are inside the 0.5 px the clustering needs;
    - 12 synthetic nudges (5 textured discs each, moved 3-15 px, camera drift in half),
      segmented by :func:`nudgeseg.perception.cluster.segment_motion`: mean IoU 0.94
      (``ultrafast``), 0.90 (``fast``, whose variational refinement smooths more across
      object edges), 0.95 (``medium``), 0.97 (``ultrafast`` with ``finest_scale=1``,
      17 ms).

    ``medium`` alone spends the whole 50 ms perception budget, so the default is
    ``ultrafast`` with ``finest_scale=1`` (the preset alone stops at level 2): the best
    of these at a third of ``medium``'s time.
    """

    preset: Literal["ultrafast", "fast", "medium"] = "ultrafast"  # DIS preset
    # How rho is computed: "forward_backward" (pixels, a second DIS run j -> i),
    # "photometric" (grey levels, |I_j(x + f(x)) - I_i(x)|, no second run), or "none"
    # (zeros; for interactive steps, which use the flow but not rho).
    uncertainty: Literal["forward_backward", "photometric", "none"] = "forward_backward"
    rho_blur_sigma: float = 1.0  # Gaussian sigma smoothing rho against speckle, pixels (0 = off)
    finest_scale: int | None = 1  # finest pyramid level solved (0 = full res, None = preset's)
    # The finest level of :meth:`DISFlow.estimate_crop`, which the loop calls for every
    # nudge's pair of frames (the camera move of the active step goes through
    # ``estimate``, at ``finest_scale``); None = ``finest_scale``. Our choice, not the
    # paper's (whose flow is a network): at level 0 DIS solves the crop at full
    # resolution and no longer blurs two neighbours' motions into each other over a
    # 2-pixel grid. Tuning seeds 0-29, IoU (DR75), level 1 -> 0 on the nudges only: Rocks
    # 0.737 -> 0.749 (68.0 -> 75.6 %), GrassMoss 0.767 -> 0.780 (71.7 -> 78.8 %), YCB
    # 0.672 -> 0.678, YCB-attached 0.713 -> 0.745 (62.0 -> 69.2 %), with 0-2 fewer
    # nudges; seeds 30-59 Rocks 0.764, GrassMoss 0.771, YCB-attached 0.750. It costs
    # about 3x the time per call. Level 0 in the active step too lifted Rocks to 0.808
    # but cost GrassMoss 0.029 (docs/issue10.md).
    crop_finest_scale: int | None = 0
    # Gradient-descent iterations of each patch in :meth:`DISFlow.estimate_crop` (None =
    # the preset's, 12 for ultrafast); the active step's full-frame calls keep the
    # preset's. 25 lowers the end-point error on the nudges' crops (YCB tuning seeds 0-9
    # 1.53 -> 1.29 px, benchmarks/flow_on_nudges.py) but not the method's error
    # everywhere: tuning seeds 0-99, IoU Rocks +0.029, YCB -0.005, YCB-attached -0.012
    # (DR75 -5.8 points), so it stays off (docs/issue10.md).
    crop_gradient_iterations: int | None = None
    variational_iterations: int | None = None  # variational refinement iterations (None = preset's)
    # Pixels between patch centres (None = the preset's, 4). 3 brings DIS on the loop's
    # crop back to the whole frame's end-point error on moving pixels (2.55 against
    # 2.82 px on rocks tuning steps) at 1.5x the time, but lowered the IoU on tuning
    # seeds 0-29 (rocks 0.737 -> 0.718, grassmoss 0.711 -> 0.686), so it stays 4.
    patch_stride: int | None = None
    # Our addition: in :meth:`DISFlow.estimate_crop` (the nudges' steps), where the
    # round trip fails or the image does not match over a solid area, ORB matches find
    # the motions DIS's pyramid missed (a rock pushed 20-40 px) and DIS runs again from
    # them (nudgeseg.perception.large_motion; needs uncertainty "forward_backward").
    # Per nudge, on the recorded nudges of tuning seeds: Rocks 0.585 -> 0.620 IoU of
    # each moved object's best cluster, YCB 0.542 -> 0.544. Tuning seeds 0-59, paired:
    # IoU Rocks +0.024 +- 0.023 (-0.83 nudges), GrassMoss +0.006, YCB-attached +0.006,
    # YCB -0.004, ycb-more -0.005; the recovery itself costs 0.14-0.21 s a trial
    # (docs/issue10.md, docs/benchmarks.md). False: DIS alone, as before.
    large_motion: bool = True
    # The finest level of the pass over the whole crop that starts DIS on the window of
    # a crop where the frames changed (:meth:`DISFlow.estimate_window`, the loop's
    # ``change_margin_px``); level 3 was 6 % worse on Rocks' moving pixels than 2.
    window_coarse_scale: int = 2

    def __post_init__(self) -> None:
        if self.preset not in _PRESETS:
            raise ValueError(f"preset must be one of {sorted(_PRESETS)}, got {self.preset!r}")
        if self.uncertainty not in ("forward_backward", "photometric", "none"):
            raise ValueError(
                "uncertainty must be 'forward_backward', 'photometric' or 'none', "
                f"got {self.uncertainty!r}"
            )
        if not (np.isfinite(self.rho_blur_sigma) and self.rho_blur_sigma >= 0):
            raise ValueError(f"rho_blur_sigma must be >= 0, got {self.rho_blur_sigma}")
        if self.window_coarse_scale < 0:
            raise ValueError(f"window_coarse_scale must be >= 0, got {self.window_coarse_scale}")
        for name in ("finest_scale", "crop_finest_scale"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"{name} must be >= 0 or None, got {value}")
        gd = self.crop_gradient_iterations
        if gd is not None and gd < 1:
            raise ValueError(f"crop_gradient_iterations must be >= 1 or None, got {gd}")
        if self.patch_stride is not None and self.patch_stride < 1:
            raise ValueError(f"patch_stride must be >= 1 or None, got {self.patch_stride}")
        if self.variational_iterations is not None and self.variational_iterations < 0:
            raise ValueError(
                f"variational_iterations must be >= 0 or None, got {self.variational_iterations}"
            )


class ImageFlowEstimator:
    """Base of the backends that see only the frames' images: :meth:`estimate` hands
    them to :meth:`estimate_images`, which subclasses implement."""

    name = ""

    def estimate(self, reference: Frame, moving: Frame) -> FlowResult:
        """Flow from ``reference.image`` to ``moving.image`` and its rho.

        Parameters
        ----------
        reference : frame i, its image (H, W) uint8.
        moving : frame j, same image shape.

        Returns
        -------
        :class:`FlowResult` with flow (H, W, 2) float32 pixels and rho (H, W) float32.
        """
        return self.estimate_images(reference.image, moving.image)

    def estimate_crop(self, reference: Frame, moving: Frame, box: Box) -> FlowResult:
        """Flow and rho of the crop ``box`` of both images: the backend sees only the
        crop, so the flow there can differ from the full frame's near the crop's edge."""
        return self.estimate_images(
            np.ascontiguousarray(reference.image[box]), np.ascontiguousarray(moving.image[box])
        )

    def estimate_images(
        self, reference_image: NDArray[np.uint8], moving_image: NDArray[np.uint8]
    ) -> FlowResult:
        """As :meth:`estimate`, on bare (H, W) uint8 images."""
        raise NotImplementedError


class DISFlow(ImageFlowEstimator):
    """Classical flow backend: OpenCV's Dense Inverse Search on the grey images.

    rho here is a classical stand-in for the paper's learned heteroscedastic aleatoric
    uncertainty (Sec. II-D). With ``uncertainty="forward_backward"`` it is the
    forward-backward inconsistency, in pixels,

        rho(x) = || f_ij(x) + f_ji(x + f_ij(x)) ||,

    with ``f_ji`` sampled at ``x + f_ij(x)`` by bilinear ``cv2.remap``. It measures how far
    the round trip i -> j -> i misses its start. It is large where ``x`` has no
    correspondence in frame j (occluded or disoccluded: exactly the depth boundaries
    between the pile and the table that the active step looks for, Sec. II-A) and where
    the flow is smeared across a motion boundary; it is near zero on textured surfaces
    that move coherently. Unlike a learned aleatoric rho it does not see aperture-problem
    ambiguity on untextured surfaces, where both directions agree on the same
    smooth-but-wrong answer. It costs a second DIS run. Where ``x + f_ij(x)`` leaves the
    image the backward flow is sampled at the nearest border pixel, so rho there only
    measures agreement with the border's flow.

    With ``uncertainty="photometric"``, rho is the brightness-constancy residual
    ``|I_j(x + f(x)) - I_i(x)|`` in grey levels. It is cheaper (no second run) but is
    also high on fine texture under interpolation error.
    """

    name = "dis"

    def __init__(self, config: DISConfig = DISConfig()) -> None:
        self.config = config
        self._dis = self._make(config.finest_scale)
        crop = config.finest_scale if config.crop_finest_scale is None else config.crop_finest_scale
        gd = config.crop_gradient_iterations
        same = crop == config.finest_scale and gd is None
        self._crop_dis = self._dis if same else self._make(crop, gd)
        self._crop_levels = (crop, gd)
        self._coarse = self._make(config.window_coarse_scale)

    def _make(
        self, finest_scale: int | None, gradient_iterations: int | None = None
    ) -> cv2.DISOpticalFlow:
        config = self.config
        dis = cv2.DISOpticalFlow.create(_PRESETS[config.preset])
        if finest_scale is not None:
            dis.setFinestScale(int(finest_scale))
        if gradient_iterations is not None:
            dis.setGradientDescentIterations(int(gradient_iterations))
        if config.variational_iterations is not None:
            dis.setVariationalRefinementIterations(int(config.variational_iterations))
        if config.patch_stride is not None:
            dis.setPatchStride(int(config.patch_stride))
        return dis

    def _calc(
        self,
        i0: NDArray[np.uint8],
        i1: NDArray[np.uint8],
        dis: cv2.DISOpticalFlow | None = None,
        initial: NDArray[np.float32] | None = None,
    ) -> NDArray[np.float32]:
        # None, not an output array: DIS takes a same-sized flow array as its initial
        # estimate (and overwrites it), and each call must not depend on the last; an
        # ``initial`` flow is that estimate. The stubs lack None.
        flow = (dis or self._dis).calc(i0, i1, initial)  # type: ignore[call-overload, arg-type]
        return np.asarray(flow, dtype=np.float32)

    def estimate_crop(self, reference: Frame, moving: Frame, box: Box) -> FlowResult:
        """Flow and rho of the crop ``box`` of both images, at ``crop_finest_scale``: the
        backend sees only the crop, so the flow there can differ from the full frame's
        near the crop's edge."""
        return self._estimate(
            np.ascontiguousarray(reference.image[box]),
            np.ascontiguousarray(moving.image[box]),
            self._crop_dis,
            large_motion=self.config.large_motion,
        )

    def estimate_window(self, reference: Frame, moving: Frame, box: Box, window: Box) -> FlowResult:
        """Flow and rho of ``window`` (slices of the crop ``box``), close to what
        :meth:`estimate_crop` gives there on the whole crop, at a fraction of the cost.

        DIS on the window alone has a shallower pyramid and less context than on the
        crop, and loses motions of 15 px and more (YCB and Rocks tuning nudges: the mean
        end-point error on moving pixels 15-35 % above the crop's). So a pass over the
        whole crop at level ``window_coarse_scale`` (a sixteenth of the pixels at level 2)
        starts the window's forward and backward calls, and the window is then solved at
        ``crop_finest_scale`` as the crop would be: the error on moving pixels is then
        that of the whole crop (2.00 against 2.02 px on YCB, 2.29 against 2.27 px on Rocks,
        tuning seeds 10-29, without the large-motion recovery).
        """
        a = np.ascontiguousarray(reference.image[box])
        b = np.ascontiguousarray(moving.image[box])
        forward = self._calc(a, b, self._coarse)
        backward = None
        if self.config.uncertainty == "forward_backward":
            backward = np.ascontiguousarray(self._calc(b, a, self._coarse)[window])
        return self._estimate(
            np.ascontiguousarray(a[window]),
            np.ascontiguousarray(b[window]),
            self._crop_dis,
            large_motion=self.config.large_motion,
            initial=(np.ascontiguousarray(forward[window]), backward),
        )

    def estimate_images(
        self, reference_image: NDArray[np.uint8], moving_image: NDArray[np.uint8]
    ) -> FlowResult:
        """As :meth:`estimate`, on bare (H, W) uint8 images."""
        return self._estimate(reference_image, moving_image, self._dis)

    def _estimate(
        self,
        reference_image: NDArray[np.uint8],
        moving_image: NDArray[np.uint8],
        dis: cv2.DISOpticalFlow,
        *,
        large_motion: bool = False,
        initial: tuple[NDArray[np.float32], NDArray[np.float32] | None] | None = None,
    ) -> FlowResult:
        ref = check_image("reference_image", reference_image)
        mov = check_image("moving_image", moving_image, ref.shape)
        # A DIS object that was handed an initial flow crashed on its next call with
        # another image size (OpenCV 5.0.0): each such call gets its own.
        start = (None, None) if initial is None else initial
        flow = self._calc(
            ref, mov, dis if start[0] is None else self._make(*self._crop_levels), start[0]
        )
        mode = self.config.uncertainty
        if mode == "forward_backward":
            backward = self._calc(
                mov, ref, dis if start[1] is None else self._make(*self._crop_levels), start[1]
            )
            rho = _forward_backward_error(flow, backward)
            init = None
            if large_motion:
                # Imported here: large_motion uses this module's warp_by_flow.
                from nudgeseg.perception.large_motion import initial_flows

                init = initial_flows(ref, mov, flow, backward, rho)
            if init is not None:
                # Fresh DIS objects, as above.
                flow = self._calc(ref, mov, self._make(*self._crop_levels), init[0])
                backward = self._calc(mov, ref, self._make(*self._crop_levels), init[1])
                rho = _forward_backward_error(flow, backward)
        elif mode == "photometric":
            warped = warp_by_flow(mov, flow)
            rho = cv2.absdiff(warped, ref).astype(np.float32)
        else:
            rho = np.zeros(ref.shape, np.float32)
        if mode != "none" and self.config.rho_blur_sigma > 0:
            rho = np.asarray(cv2.GaussianBlur(rho, (0, 0), self.config.rho_blur_sigma), np.float32)
        return FlowResult(flow=flow, uncertainty=rho)


def _flow_jump(flow: NDArray[np.float32]) -> NDArray[np.float32]:
    """Per pixel, the largest flow difference (Euclidean, pixels) to one of its four
    neighbours, (H, W) float32: the step of the flow across a pixel edge. A motion
    boundary gives both pixels beside it the full motion difference; a smooth flow (a
    rolling ball, a turning box, the table under a camera move) only its gradient."""
    f = np.asarray(flow, dtype=np.float32)
    jump = np.zeros(f.shape[:2], np.float32)
    across = np.hypot(*(f[:, 1:] - f[:, :-1]).transpose(2, 0, 1))
    np.maximum(jump[:, 1:], across, out=jump[:, 1:])
    np.maximum(jump[:, :-1], across, out=jump[:, :-1])
    down = np.hypot(*(f[1:] - f[:-1]).transpose(2, 0, 1))
    np.maximum(jump[1:], down, out=jump[1:])
    np.maximum(jump[:-1], down, out=jump[:-1])
    return jump


class OracleFlow:
    """ORACLE flow backend: replays ground-truth flow, for evaluation only.

    It is handed a ``lookup(i, j)`` (the simulator's ground truth, e.g.
    :meth:`nudgeseg.robot.interface.Oracle.flow`) and calls it with the frames'
    ``index`` fields. A method that uses it is an oracle variant and must be named so.

    Pixels the ground truth marks invalid (occluded in frame j, or leaving the image)
    have no visible correspondence: their rho is ``invalid_uncertainty``. Valid pixels
    get the flow's local discontinuity: the largest step of the true flow between two
    neighbouring pixels (:func:`_flow_jump`), spread over ``edge_radius_px``. It is zero
    inside a rigidly moving surface, about the flow's gradient on a turning one, and the
    motion difference on both sides of a motion boundary. That is the ideal rho in the
    same sense the flow is the ideal flow: the paper's rho (Sec. II-A) is a network's
    aleatoric uncertainty, high at occlusions *and* on both sides of every motion
    boundary, where a pixel's flow is ambiguous at the resolution of any estimator.
    Occlusion alone is not enough: a sideways camera move occludes only one side of each
    object, a band one or two pixels wide at the YCB camera, and the active step's
    morphology erases it, so an occlusion-only rho found almost no pile (pile IoU
    0.01-0.04 in 15 of 25 YCB evaluation trials of ``--all``, which then nudged nothing).

    Our choice, and why not the flow's range: until 2026-12-21 the discontinuity was the
    range (max - min per component, then the norm) of the flow within 4 px. On an object
    that rolls or turns under the tool the true flow changes by 0.2-0.5 px per pixel
    (a tennis ball rolled 20 mm: its top moves twice as far as its rim), so the range over
    9 px passed the method's 2 px bound over the whole of a small object, and nudges with
    exact flow saw nothing move (tuning seeds 0-7 of ``ycb-more``: 51 % of the nudges
    "contact, no motion seen", IoU 0.28, against DIS's 0.34). The jump spread by 1 px
    gave 0.50 there, and on tuning seeds 0-29 YCB 0.733 -> 0.756, GrassMoss 0.751 ->
    0.770, Rocks 0.822 -> 0.823 (docs/issue10.md). The flow itself is kept as the lookup
    gives it (the simulator's is the point's true motion), so that callers can tell a
    pixel leaving the view (its flow points outside) from an occluded one.
    """

    name = "oracle"

    def __init__(
        self,
        lookup: FlowLookup,
        *,
        invalid_uncertainty: float = 100.0,
        edge_radius_px: int = 1,
    ) -> None:
        if not callable(lookup):
            raise ValueError(f"lookup must be callable (i, j) -> (flow, valid), got {lookup!r}")
        if not (np.isfinite(invalid_uncertainty) and invalid_uncertainty > 0):
            raise ValueError(f"invalid_uncertainty must be > 0, got {invalid_uncertainty}")
        if isinstance(edge_radius_px, bool) or not isinstance(edge_radius_px, int | np.integer):
            raise ValueError(f"edge_radius_px must be an integer >= 0, got {edge_radius_px!r}")
        if edge_radius_px < 0:
            raise ValueError(f"edge_radius_px must be an integer >= 0, got {edge_radius_px}")
        self.lookup = lookup
        self.invalid_uncertainty = float(invalid_uncertainty)
        self.edge_radius_px = int(edge_radius_px)

    def estimate(self, reference: Frame, moving: Frame) -> FlowResult:
        """Ground-truth flow from frame ``reference.index`` to ``moving.index``.

        Returns
        -------
        :class:`FlowResult`; flow (H, W, 2) float32 pixels as the lookup gives it, rho
        (H, W) float32: 0 where valid, ``invalid_uncertainty`` where invalid.
        """
        flow, valid = self.lookup(reference.index, moving.index)
        shape = reference.image.shape
        valid = check_mask("valid (from lookup)", np.asarray(valid), shape)
        flow = check_flow("flow (from lookup)", flow, shape)
        edge: NDArray[np.float32] = np.zeros(shape, np.float32)
        if self.edge_radius_px > 0:
            edge = np.asarray(cv2.dilate(_flow_jump(flow), disk(self.edge_radius_px)), np.float32)
        rho = np.where(valid, edge, self.invalid_uncertainty).astype(np.float32)
        return FlowResult(flow=flow, uncertainty=rho)


def _make_dis(**kwargs: Any) -> DISFlow:
    config = kwargs.pop("config", None)
    if config is None:
        config = DISConfig(**kwargs)
    elif kwargs:
        raise ValueError(f"pass either config or DISConfig fields, not both: {sorted(kwargs)}")
    return DISFlow(config)


def _make_oracle(*, lookup: FlowLookup | None = None, **kwargs: Any) -> OracleFlow:
    if lookup is None:
        raise ValueError(
            "flow backend 'oracle' needs lookup=(i, j) -> (flow, valid), the simulator's "
            "ground-truth flow; only evaluation code can construct it"
        )
    return OracleFlow(lookup, **kwargs)


def _make_pwc(**kwargs: Any) -> FlowEstimator:
    # Imported lazily: the learned backend needs torch, the classical ones do not.
    from nudgeseg.perception.pwc import PWCFlow

    return PWCFlow(**kwargs)


def _make_learned(**kwargs: Any) -> FlowEstimator:
    # Imported lazily, as the PWC-Net: it needs torch.
    from nudgeseg.perception.refine import LearnedFlow

    return LearnedFlow(**kwargs)


def _make_learned_rho(**kwargs: Any) -> FlowEstimator:
    from nudgeseg.perception.refine import LearnedFlow

    return LearnedFlow(flow="dis", **kwargs)


FLOW_BACKENDS: dict[str, Callable[..., FlowEstimator]] = {
    "dis": _make_dis,
    "learned": _make_learned,
    "learned-rho": _make_learned_rho,
    "oracle": _make_oracle,
    "pwc": _make_pwc,
}
"""Flow backends by name; each factory takes keyword arguments only.

``"dis"`` accepts ``config=DISConfig(...)`` or the DISConfig fields; ``"oracle"`` requires
``lookup=`` and raises ``ValueError`` without it; ``"learned"`` is DIS refined by a
small network with its learned rho (:mod:`nudgeseg.perception.refine`, keyword arguments
go to ``LearnedFlow``); ``"learned-rho"`` is DIS's own flow with that network's rho;
``"pwc"`` is the compact PWC-Net of
:mod:`nudgeseg.perception.pwc` with the shipped weights (keyword arguments go to
``PWCFlow``).
"""


def make_flow_estimator(name: str, **kwargs: Any) -> FlowEstimator:
    """Construct the flow backend registered as ``name`` in :data:`FLOW_BACKENDS`."""
    if name not in FLOW_BACKENDS:
        raise ValueError(f"unknown flow backend {name!r}; choose from {sorted(FLOW_BACKENDS)}")
    return FLOW_BACKENDS[name](**kwargs)
