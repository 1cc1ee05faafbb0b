"""The learned flow: DIS refined by a small network that also predicts rho (Sec. II-D).

The paper's flow is a PWC-Net whose two extra output channels are trained as
heteroscedastic aleatoric uncertainty with Eq. (7). A PWC-Net trained from scratch on
this project's 2-core CPU stays several times less accurate than OpenCV's DIS
(:mod:`nudgeseg.perception.pwc`, docs/flow.md), so the learned flow here keeps DIS for
the search over large displacements and learns what DIS gets wrong:

1. DIS (the method's default settings) computes the forward flow ``f`` and the
   backward flow ``b`` of the pair.
2. :func:`refine_inputs` stacks, at full resolution: the reference frame, the moving
   frame warped back by ``f``, their difference (the brightness-constancy residual),
   ``f`` itself, the forward-backward loop ``f(x) + b(x + f(x))`` (two channels) and a
   flag for pixels whose ``x + f(x)`` leaves the image.
3. A small U-Net (:class:`~nudgeseg.perception.refine_net.RefineNet`, strides 2-8)
   predicts a correction ``delta`` and one rho logit per flow channel. The flow is
   ``f + delta``.

Loss (:func:`refine_loss`): Eq. (7) of the paper, ``|p^ - p~| / softplus(rho + eps) +
softplus(rho)`` per flow channel, averaged over pixels, with a single output level
(``alpha = (1,)``: the network has one flow head, at full resolution after
upsampling). The ground truth covers hidden pixels too (the simulator's true motion of
the surface seen there), and the loss counts them, so rho learns that occluded pixels
are uncertain: that is what the active step needs (the pile's depth edges occlude).

Uncertainty handed to the pipeline: ``softplus(rho_x)**2 + softplus(rho_y)**2``, the
predicted L1 end-point error in pixels (the minimiser of Eq. 7 is
``softplus(rho) = sqrt(E|e|)``), as :mod:`nudgeseg.perception.pwc` does; it is what
the active step thresholds when this flow is selected (``--flow learned``).

PyTorch is imported lazily, so that the classical backends work without it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from nudgeseg.perception.checks import check_image
from nudgeseg.perception.flow import (
    DISConfig,
    DISFlow,
    FlowResult,
    ImageFlowEstimator,
    _pixel_grid,
)
from nudgeseg.perception.pwc import (
    WeightsError,
    _torch,
    config_from_dict,
    config_to_dict,
    heteroscedastic_loss,
    load_checked_state,
    read_weights_blob,
    write_weights_blob,
)

if TYPE_CHECKING:
    import torch

__all__ = [
    "RefineConfig",
    "LearnedFlow",
    "REFINE_WEIGHTS",
    "REFINE_FORMAT",
    "refine_inputs",
    "build_refine_network",
    "refine_loss",
    "refine_uncertainty",
    "save_refine_weights",
    "load_refine_weights",
    "dis_flows",
    "half_flow",
]

REFINE_FORMAT = "nudgeseg-refine-v1"
"""The ``format`` tag of a weights file written by :func:`save_refine_weights`."""

REFINE_WEIGHTS = Path(str(resources.files("nudgeseg.perception") / "weights" / "refine_sim.pt"))
"""The shipped weights of the learned flow (see docs/flow.md)."""

INPUT_CHANNELS = 8  # reference, warped moving, residual, flow (2), loop (2), out-of-view


@dataclass(frozen=True)
class RefineConfig:
    """Architecture, inputs and loss of the learned DIS refinement."""

    channels: tuple[int, int, int] = (8, 16, 24)  # U-Net channels at strides 2, 4, 8
    # Dilations (stride-2 pixels) of the 8 neighbours whose DIS flow the head blends
    dilations: tuple[int, ...] = (1, 3, 9, 27)
    flow_scale: float = 16.0  # the flow input is divided by this, pixels
    loop_scale: float = 2.0  # the forward-backward loop input is divided by this, pixels
    loop_clip: float = 8.0  # ... and clipped to +- this
    correction_scale: float = 1.0  # the head's correction is multiplied by this, pixels
    initial_rho: float = -0.5  # rho logit bias at initialisation (softplus^2 ~ 0.22 px)
    epsilon: float = 1e-3  # eps of Eq. (7)
    dis_preset: Literal["ultrafast", "fast", "medium"] = "ultrafast"  # the DIS under it
    dis_finest_scale: int | None = 1  # its finest level (the method's default DIS)
    # A second rho at full resolution (RefineNet.full_rho): the network's rho, upsampled,
    # plus a per-pixel correction from evidence that is sharp where the stride-2 rho is
    # smooth (DIS's forward-backward loop, its residual, the refinement's change of the
    # flow, the out-of-view flag); trained with Eq. (7) after the rest (docs/flow.md).
    full_rho: bool = False

    def __post_init__(self) -> None:
        if len(self.channels) != 3 or any(int(c) < 1 for c in self.channels):
            raise ValueError(f"channels must be three positive integers, got {self.channels}")
        if not self.dilations or any(int(d) < 1 for d in self.dilations):
            raise ValueError(f"dilations must be positive integers, got {self.dilations}")
        for name in ("flow_scale", "loop_scale", "loop_clip", "correction_scale"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not self.epsilon >= 0:
            raise ValueError(f"epsilon must be >= 0, got {self.epsilon}")
        DISConfig(preset=self.dis_preset, finest_scale=self.dis_finest_scale)

    @property
    def input_channels(self) -> int:
        """Channels of :func:`refine_inputs`."""
        return INPUT_CHANNELS

    @property
    def dis(self) -> DISConfig:
        """The DIS settings of the base flow (rho is the network's, so DIS computes none)."""
        return DISConfig(
            preset=self.dis_preset, finest_scale=self.dis_finest_scale, uncertainty="none"
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain ``dict`` (stored in weights files)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> RefineConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        return config_from_dict(cls, values)


def refine_inputs(
    reference: NDArray[np.uint8],
    moving: NDArray[np.uint8],
    forward: NDArray[np.float32],
    backward: NDArray[np.float32],
    config: RefineConfig = RefineConfig(),
) -> NDArray[np.float32]:
    """The network's input ``(8, H, W)`` float32 for one pair and its DIS flows.

    Channels: reference and warped moving frame (both normalised by the mean and std of
    the two frames, so a gain or offset common to both changes nothing), their
    difference, ``forward / flow_scale`` (2), the forward-backward loop
    ``forward(x) + backward(x + forward(x))`` divided by ``loop_scale`` and clipped
    (2), and 1 where ``x + forward(x)`` leaves the image.
    """
    h, w = reference.shape
    xs, ys = _pixel_grid(h, w)
    mx = xs + forward[..., 0]
    my = ys + forward[..., 1]
    m0, s0 = cv2.meanStdDev(reference)
    m1, s1 = cv2.meanStdDev(moving)
    mean = 0.5 * float(m0[0, 0] + m1[0, 0])
    var = 0.5 * float(s0[0, 0] ** 2 + s1[0, 0] ** 2) + 0.25 * float(m0[0, 0] - m1[0, 0]) ** 2
    scale = 1.0 / max(float(np.sqrt(var)), 1e-3)
    out = np.empty((INPUT_CHANNELS, h, w), np.float32)
    out[0] = reference
    out[1] = cv2.remap(moving, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out[:2] -= mean
    out[:2] *= scale
    np.subtract(out[1], out[0], out=out[2])
    np.multiply(forward[..., 0], 1.0 / config.flow_scale, out=out[3])
    np.multiply(forward[..., 1], 1.0 / config.flow_scale, out=out[4])
    back = cv2.remap(backward, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    for c in (0, 1):
        np.add(forward[..., c], back[..., c], out=out[5 + c])
    out[5:7] *= 1.0 / config.loop_scale
    np.clip(out[5:7], -config.loop_clip, config.loop_clip, out=out[5:7])
    out[7] = (mx < 0) | (mx > w - 1) | (my < 0) | (my > h - 1)
    return out


@functools.lru_cache(maxsize=1)
def _net_class() -> Any:
    _torch()
    from nudgeseg.perception.refine_net import RefineNet

    return RefineNet


def build_refine_network(
    config: RefineConfig = RefineConfig(), *, seed: int | None = 0
) -> torch.nn.Module:
    """A freshly initialised :class:`~nudgeseg.perception.refine_net.RefineNet`.

    ``net(x, flow)`` takes (B, 8, H, W) inputs of :func:`refine_inputs` with H, W
    multiples of 8 and the DIS flow at stride 2 (B, 2, H / 2, W / 2, :func:`half_flow`)
    and returns (B, 4, H / 2, W / 2): the refined flow (px) and the rho logits at stride
    2; ``net.full(out)`` upsamples them to (B, 2, H, W) each. ``seed`` fixes
    the initial weights (None: torch's global state).
    """
    torch = _torch()
    cls = _net_class()
    if seed is None:
        return cls(config)  # type: ignore[no-any-return]
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return cls(config)  # type: ignore[no-any-return]


def refine_loss(
    flow: torch.Tensor,
    rho: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor,
    config: RefineConfig = RefineConfig(),
) -> torch.Tensor:
    """Eq. (7) with one level: ``E_x[sum_c |t - f| / softplus(rho + eps) + softplus(rho)]``.

    ``flow``, ``rho``, ``target`` are (B, 2, H, W); ``weight`` (B, 1, H, W) in [0, 1].
    """
    return heteroscedastic_loss([flow], [rho], [target], [weight], (1.0,), epsilon=config.epsilon)


def refine_uncertainty(rho: torch.Tensor) -> torch.Tensor:
    """The pipeline's rho from the logits (B, 2, H, W): ``softplus(rho_x)**2 + softplus(rho_y)**2``,
    the predicted L1 end-point error in pixels, (B, H, W)."""
    return (_torch().nn.functional.softplus(rho) ** 2).sum(1)


def save_refine_weights(
    path: str | Path, net: torch.nn.Module, *, meta: dict[str, Any] | None = None
) -> Path:
    """Write ``net``'s weights, its :class:`RefineConfig` and ``meta`` atomically."""
    cfg = getattr(net, "config", None)
    if not isinstance(cfg, RefineConfig):
        raise ValueError(f"expected a network of build_refine_network, got {type(net).__name__}")
    return write_weights_blob(path, REFINE_FORMAT, cfg.to_dict(), net, meta)


def load_refine_weights(path: str | Path | None = None) -> tuple[torch.nn.Module, dict[str, Any]]:
    """Load a file of :func:`save_refine_weights` (None: :data:`REFINE_WEIGHTS`).

    Returns the network (eval mode, CPU) and the file's ``meta``. Raises
    :class:`~nudgeseg.perception.pwc.WeightsError` (a ``ValueError``) naming the file if
    it is missing, corrupt, of another format or does not fit the network.
    """
    p = Path(REFINE_WEIGHTS if path is None else path)
    blob = read_weights_blob(p, REFINE_FORMAT, "learned-flow")
    try:
        cfg = RefineConfig.from_dict(dict(blob["config"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise WeightsError(f"{p} holds an invalid RefineConfig: {exc}") from exc
    net = build_refine_network(cfg, seed=0)
    load_checked_state(net, blob, p, f"the learned flow {cfg}")
    meta = blob.get("meta", {})
    return net, dict(meta) if isinstance(meta, dict) else {}


class LearnedFlow(ImageFlowEstimator):
    """Flow backend ``learned``: DIS refined by a network, with its learned rho (Sec. II-D).

    Implements :class:`~nudgeseg.perception.flow.FlowEstimator` (and ``estimate_crop``
    through :class:`~nudgeseg.perception.flow.ImageFlowEstimator`, so the loop's
    interactive steps run it on the pile's crop). The uncertainty is the predicted L1
    end-point error in pixels (see the module docstring).

    Parameters
    ----------
    weights : a file of :func:`save_refine_weights`; None loads :data:`REFINE_WEIGHTS`.
    flow : ``"refined"`` (the network's flow, backend ``learned``) or ``"dis"`` (DIS's
        own flow with the network's rho, backend ``learned-rho``). The refined flow is
        closer to the truth on held-out simulator pairs, but the method segments better
        with DIS's flow and the learned rho (docs/flow.md).
    num_threads : if given, ``torch.set_num_threads`` (a process-wide setting) is called.
    """

    name = "learned"
    # rho here is a predicted L1 end-point error, high over the whole of a moving
    # object's rim where DIS's forward-backward error is high on its occluded band only;
    # the loop's rho bounds (tuned for DIS) are scaled by this. Chosen on Rocks tuning
    # seeds (docs/flow.md): x1 ended every trial on the nudge budget; x1.5 and x4 scored
    # lower than x2.5 on seeds 0-29. The default of weights files without a "rho_scale"
    # in their meta (those of the first stage alone); the shipped file carries its own.
    rho_scale = 2.5

    def __init__(
        self,
        weights: str | Path | None = None,
        *,
        flow: Literal["refined", "dis"] = "refined",
        num_threads: int | None = None,
    ):
        if flow not in ("refined", "dis"):
            raise ValueError(f"flow must be 'refined' or 'dis', got {flow!r}")
        torch = _torch()
        if num_threads is not None:
            if num_threads < 1:
                raise ValueError(f"num_threads must be >= 1, got {num_threads}")
            torch.set_num_threads(int(num_threads))
        self.net, self.meta = load_refine_weights(weights)
        # A weights file may carry its own scale (meta "rho_scale"): its rho's units
        # against the loop's bounds belong to the training that made it.
        scale = self.meta.get("rho_scale", type(self).rho_scale)
        if not (isinstance(scale, int | float) and np.isfinite(scale) and scale > 0):
            raise WeightsError(
                f"{weights or REFINE_WEIGHTS} has rho_scale {scale!r}; it must be > 0"
            )
        self.rho_scale = float(scale)
        config = getattr(self.net, "config", None)
        assert isinstance(config, RefineConfig)
        self.config = config
        self.weights = Path(REFINE_WEIGHTS if weights is None else weights)
        self._dis = DISFlow(self.config.dis)
        self.flow = flow
        if flow == "dis":
            self.name = "learned-rho"

    def refine(
        self,
        reference: NDArray[np.uint8],
        moving: NDArray[np.uint8],
        forward: NDArray[np.float32],
        backward: NDArray[np.float32],
    ) -> FlowResult:
        """The network's flow and rho on top of given DIS flows (same size as the images)."""
        torch = _torch()
        h, w = reference.shape
        ph, pw = (-h) % 8, (-w) % 8
        if ph or pw:  # the network needs multiples of 8: replicate the last rows/columns
            pad = (0, ph, 0, pw, cv2.BORDER_REPLICATE)
            reference = np.asarray(cv2.copyMakeBorder(reference, *pad), np.uint8)
            moving = np.asarray(cv2.copyMakeBorder(moving, *pad), np.uint8)
            forward = np.asarray(cv2.copyMakeBorder(forward, *pad), np.float32)
            backward = np.asarray(cv2.copyMakeBorder(backward, *pad), np.float32)
        x = refine_inputs(reference, moving, forward, backward, self.config)
        half = half_flow(forward)
        with torch.inference_mode():
            xt = torch.from_numpy(x)[None]
            out = self.net(xt, torch.from_numpy(half).permute(2, 0, 1)[None])
            if self.config.full_rho:
                net: Any = self.net
                ht = torch.from_numpy(half).permute(2, 0, 1)[None]
                unc = net.full_error(out, ht, xt).sum(1)[0, :h, :w].numpy()
                flow_np = out[0, :2].permute(1, 2, 0).contiguous().numpy()
                up_flow = cv2.resize(flow_np, (w + pw, h + ph), interpolation=cv2.INTER_LINEAR)
                return FlowResult(
                    flow=np.ascontiguousarray(up_flow[:h, :w], dtype=np.float32),
                    uncertainty=np.ascontiguousarray(unc, dtype=np.float32),
                )
            out = out[0]
            out = torch.cat([out[:2], refine_uncertainty(out[None, 2:])], 0)
            out_np = out.permute(1, 2, 0).contiguous().numpy()
        # bilinear x2 with half-pixel centres, as RefineNet.full (align_corners=False);
        # the uncertainty is upsampled after softplus^2 (4x fewer pixels to map)
        up = cv2.resize(out_np, (w + pw, h + ph), interpolation=cv2.INTER_LINEAR)[:h, :w]
        flow = np.ascontiguousarray(up[..., :2])
        unc = np.maximum(up[..., 2], 0.0)
        return FlowResult(flow=flow, uncertainty=np.ascontiguousarray(unc, dtype=np.float32))

    def estimate_images(
        self, reference_image: NDArray[np.uint8], moving_image: NDArray[np.uint8]
    ) -> FlowResult:
        """As :meth:`estimate`, on bare (H, W) uint8 images."""
        ref = check_image("reference_image", reference_image)
        mov = check_image("moving_image", moving_image, ref.shape)
        forward = self._dis._calc(ref, mov)
        backward = self._dis._calc(mov, ref)
        result = self.refine(ref, mov, forward, backward)
        if self.flow == "dis":
            return FlowResult(flow=forward, uncertainty=result.uncertainty)
        return result


def half_flow(flow: NDArray[np.float32]) -> NDArray[np.float32]:
    """A flow ``(H, W, 2)`` (H, W even) averaged over 2 x 2 blocks: ``(H / 2, W / 2, 2)``,
    still in full-resolution pixels (what :class:`RefineNet` blends)."""
    h, w = flow.shape[:2]
    return np.asarray(cv2.resize(flow, (w // 2, h // 2), interpolation=cv2.INTER_AREA), np.float32)


def dis_flows(
    reference: NDArray[np.uint8], moving: NDArray[np.uint8], config: RefineConfig
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Forward and backward DIS flow of a pair with ``config``'s DIS (for training)."""
    dis = _dis_for(config.dis_preset, config.dis_finest_scale)
    return dis._calc(reference, moving), dis._calc(moving, reference)


@functools.lru_cache(maxsize=4)
def _dis_for(preset: str, finest: int | None) -> DISFlow:
    return DISFlow(DISConfig(preset=preset, finest_scale=finest, uncertainty="none"))  # type: ignore[arg-type]
