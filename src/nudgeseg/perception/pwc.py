"""Learned optical flow with heteroscedastic aleatoric uncertainty: a compact PWC-Net (Sec. II-D).

The network follows PWC-Net (Sun et al., CVPR 2018): a feature pyramid of both frames;
at each level, coarse to fine, the second frame's features are warped by the upsampled
flow of the level above, a cost volume correlates them with the first frame's
features over displacements of ``±d`` level pixels, and a small CNN estimates the
residual flow. A dilated context network refines the finest flow. As in the paper
(Sec. II-D), every level's head has four output channels instead of two: the flow
``p~_l`` and one uncertainty logit ``rho_l`` per flow channel, trained with Eq. (7)
(:func:`heteroscedastic_loss`).

Departures from PWC-Net, each for training in minutes on a CPU: far fewer channels
(0.82 M parameters); the cost volume correlates L2-normalised features (cosine
similarity), which peaks at the true displacement even with untrained features;
He initialisation for the leaky ReLUs; each level predicts a residual in its own
pixels. At inference large images are cut into overlapping tiles of about the training
crop size (:class:`TilingConfig`).

Units and conventions
---------------------
- Input: two ``(H, W)`` uint8 grey images; any size (padded internally to a multiple of
  the coarsest stride). Each pair is normalised by the mean and standard deviation of
  both images together, so a gain or offset common to both frames changes nothing.
- Flow at every level is in *full-resolution pixels*, ``(dx, dy)`` from the reference
  to the moving frame (the convention of :mod:`nudgeseg.perception.flow`); the output
  flow is the finest level's (stride 4) upsampled bilinearly.
- ``rho_l`` is a logit: ``softplus(rho_l)`` is the scale ``b`` of the L1 term of Eq. (7).
  Minimising ``E[|e| / b + b]`` gives ``b = sqrt(E|e|)``, so ``softplus(rho)**2`` is
  the expected absolute error of that flow channel in pixels.
- The uncertainty handed to the pipeline follows the paper ("the average values across
  levels scaled by alpha_l"): ``rho_bar = sum_l alpha_l up(rho_l) / sum_l alpha_l`` with
  every level upsampled to full resolution, mapped to a non-negative map in pixels,
  ``uncertainty = softplus(rho_bar_x)**2 + softplus(rho_bar_y)**2`` (the predicted L1
  end-point error), so that it has the units of DIS's forward-backward rho.

PyTorch is imported lazily: ``import nudgeseg.perception`` and the flow registry work
without it, and only building or running the network needs it. The network classes are
therefore defined inside :func:`_nets` on first use.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from nudgeseg.perception.checks import check_image
from nudgeseg.perception.flow import FlowResult, ImageFlowEstimator

if TYPE_CHECKING:
    import torch

_C = TypeVar("_C")

__all__ = [
    "PWCConfig",
    "PWCOutput",
    "PWCFlow",
    "TilingConfig",
    "WeightsError",
    "DEFAULT_WEIGHTS",
    "WEIGHTS_FORMAT",
    "build_network",
    "normalise_pair",
    "make_pwc",
    "correlation",
    "warp",
    "heteroscedastic_loss",
    "downsample_flow",
    "multiscale_loss",
    "uncertainty_from_rho",
    "load_weights",
    "save_weights",
    "read_weights_blob",
    "write_weights_blob",
    "load_checked_state",
]

WEIGHTS_FORMAT = "nudgeseg-pwc-v1"
"""The ``format`` tag of a weights file written by :func:`save_weights`."""


def _default_weights() -> Path:
    return Path(str(resources.files("nudgeseg.perception") / "weights" / "pwc_sim.pt"))


DEFAULT_WEIGHTS = _default_weights()
"""The shipped weights, trained on simulator pairs (see docs/flow.md)."""


class WeightsError(ValueError):
    """A weights file that is missing, unreadable, or does not fit the network."""


@dataclass(frozen=True)
class PWCConfig:
    """Architecture and loss of the compact PWC-Net (Sec. II-D)."""

    # Feature channels of the pyramid levels 1..L (strides 2, 4, ..., 2**L), both frames.
    pyramid_channels: tuple[int, ...] = (16, 32, 48, 64, 96)
    finest_level: int = 2  # the finest level with a flow estimator (stride 2**finest_level)
    search_range: int = 4  # d: the cost volume spans displacements of ±d level pixels
    estimator_channels: tuple[int, ...] = (64, 48, 32)  # hidden 3x3 convs of each estimator
    context_channels: tuple[int, ...] = (48, 48, 32, 32, 16)  # dilated convs, context network
    context_dilations: tuple[int, ...] = (1, 2, 4, 8, 16)  # their dilations, pixels
    # alpha_l of Eqs. (6)-(7), finest estimator level first (strides 4, 8, 16, 32). They
    # are PWC-Net's (0.005, 0.01, 0.02, 0.08) per pixel *sum* turned into weights of the
    # per-pixel *mean* E_x (times 4**l / 4**2 pixels per level), normalised to 1 at stride 4.
    alpha: tuple[float, ...] = (1.0, 0.5, 0.25, 0.25)
    epsilon: float = 1e-3  # ε of Eq. (7), added to rho inside the softplus of the divisor
    # Correlate L2-normalised features (cosine similarity) instead of raw ones (PWC-Net).
    cosine_cost: bool = True

    def __post_init__(self) -> None:
        n = len(self.pyramid_channels)
        if n < 2 or any(c < 1 for c in self.pyramid_channels):
            raise ValueError(
                f"pyramid_channels needs >= 2 positive entries, got {self.pyramid_channels}"
            )
        if not 1 <= self.finest_level <= n:
            raise ValueError(f"finest_level must be in [1, {n}], got {self.finest_level}")
        if self.search_range < 1:
            raise ValueError(f"search_range must be >= 1, got {self.search_range}")
        if not self.estimator_channels or any(c < 1 for c in self.estimator_channels):
            raise ValueError(f"estimator_channels must be positive, got {self.estimator_channels}")
        if len(self.context_channels) != len(self.context_dilations):
            raise ValueError(
                "context_channels and context_dilations must have the same length, got "
                f"{self.context_channels} and {self.context_dilations}"
            )
        if len(self.alpha) != self.num_flow_levels or any(a < 0 for a in self.alpha):
            raise ValueError(
                f"alpha needs {self.num_flow_levels} non-negative weights (one per flow level, "
                f"finest first), got {self.alpha}"
            )
        if sum(self.alpha) <= 0:
            raise ValueError(f"alpha must not be all zero, got {self.alpha}")
        if not self.epsilon >= 0:
            raise ValueError(f"epsilon must be >= 0, got {self.epsilon}")

    @property
    def num_flow_levels(self) -> int:
        """How many levels estimate flow (finest to coarsest)."""
        return len(self.pyramid_channels) - self.finest_level + 1

    @property
    def strides(self) -> tuple[int, ...]:
        """Stride of each flow level, finest first, pixels of the input."""
        return tuple(2**lvl for lvl in range(self.finest_level, len(self.pyramid_channels) + 1))

    @property
    def max_stride(self) -> int:
        """The coarsest stride; inputs are padded to a multiple of it."""
        return int(2 ** len(self.pyramid_channels))

    def to_dict(self) -> dict[str, Any]:
        """Plain ``dict`` of lists and numbers (stored in weights files)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PWCConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        return config_from_dict(cls, values)


def config_to_dict(config: Any) -> dict[str, Any]:
    """A frozen config dataclass as a plain ``dict`` (tuples as lists), for weights files."""
    return {
        k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()
    }


def config_from_dict(cls: type[_C], values: dict[str, Any]) -> _C:
    """Inverse of :func:`config_to_dict` for the dataclass ``cls``; unknown keys raise
    ``ValueError`` naming them."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {unknown}")
    kwargs: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    return cls(**kwargs)


@dataclass(frozen=True)
class PWCOutput:
    """Raw network outputs for a batch, finest level first (tensors)."""

    flows: list[torch.Tensor]  # per level (B, 2, H_l, W_l), full-resolution pixels
    rhos: list[torch.Tensor]  # per level (B, 2, H_l, W_l), logits rho_l of Eq. (7)


# ----------------------------------------------------------------------------- building blocks


def _torch() -> Any:
    try:
        import torch
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the PWC-Net flow backend needs PyTorch: pip install torch==2.13.0"
        ) from exc
    return torch


def correlation(f1: torch.Tensor, f2: torch.Tensor, search_range: int) -> torch.Tensor:
    """Cost volume: mean over channels of ``f1(x) * f2(x + delta)`` for every ``delta``.

    Parameters
    ----------
    f1, f2 : (B, C, H, W) features of the two frames at one level.
    search_range : d; displacements ``delta = (dx, dy)`` with ``|dx|, |dy| <= d``.

    Returns
    -------
    (B, (2d + 1)**2, H, W); channel ``(dy + d) * (2d + 1) + (dx + d)`` holds
    displacement ``(dx, dy)``. ``f2`` is zero outside the image.

    Notes
    -----
    Plain PyTorch, one shifted product per displacement, with a hand-written backward
    that accumulates in place: autograd through the 81 slices of a padded tensor
    allocated a zero tensor per slice and was five times slower on a CPU.
    """
    if search_range < 0:
        raise ValueError(f"search_range must be >= 0, got {search_range}")
    out: torch.Tensor = _nets().Correlation.apply(f1, f2, int(search_range))
    return out


def warp(x: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Sample ``x`` at ``p + flow(p)`` (bilinear, zero outside): backward warping.

    Parameters
    ----------
    x : (B, C, H, W) features or image.
    flow : (B, 2, H, W) displacement in pixels of ``x``, ``(dx, dy)``.

    Returns
    -------
    (B, C, H, W) with ``out(p) = x(p + flow(p))``.
    """
    torch = _torch()
    b, _, h, w = x.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=x.dtype, device=x.device),
        torch.arange(w, dtype=x.dtype, device=x.device),
        indexing="ij",
    )
    gx = (xs + flow[:, 0]) * (2.0 / max(w - 1, 1)) - 1.0
    gy = (ys + flow[:, 1]) * (2.0 / max(h - 1, 1)) - 1.0
    grid = torch.stack([gx, gy], -1)
    return torch.nn.functional.grid_sample(
        x, grid, mode="bilinear", padding_mode="zeros", align_corners=True
    )


@functools.lru_cache(maxsize=1)
def _nets() -> SimpleNamespace:
    """The ``torch.nn.Module`` classes (:mod:`.pwc_net`), imported once torch is."""
    _torch()
    from nudgeseg.perception import pwc_net

    return SimpleNamespace(
        PWCNet=pwc_net.PWCNet, Estimator=pwc_net.Estimator, Correlation=pwc_net.Correlation
    )


def build_network(config: PWCConfig = PWCConfig(), *, seed: int | None = 0) -> torch.nn.Module:
    """A freshly initialised network (``torch.nn.Module``) for ``config``.

    ``net(im1, im2)`` takes two (B, 1, H, W) float tensors normalised by
    :func:`normalise_pair` with H, W multiples of ``config.max_stride`` and returns a
    :class:`PWCOutput`. ``seed`` fixes the initial weights (None: torch's global state).
    """
    torch = _torch()
    if seed is None:
        return _nets().PWCNet(config)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return _nets().PWCNet(config)


def normalise_pair(im1: torch.Tensor, im2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Subtract the mean and divide by the std of both images of each pair, (B, 1, H, W)."""
    both = _torch().cat([im1, im2], 1)
    mean = both.mean(dim=(1, 2, 3), keepdim=True)
    std = both.std(dim=(1, 2, 3), keepdim=True).clamp_min(1e-3)
    return (im1 - mean) / std, (im2 - mean) / std


# ----------------------------------------------------------------------------- loss, Eq. (7)


def heteroscedastic_loss(
    flows: list[torch.Tensor],
    rhos: list[torch.Tensor],
    targets: list[torch.Tensor],
    weights: list[torch.Tensor],
    alpha: tuple[float, ...] | list[float],
    *,
    epsilon: float = 1e-3,
) -> torch.Tensor:
    """The multi-scale heteroscedastic loss of Eq. (7).

    ``L = sum_l alpha_l E_x[ sum_c |p^_l,c - p~_l,c| / softplus(rho_l,c + eps) ]
        + sum_l alpha_l E_x[ sum_c softplus(rho_l,c) ]``

    with ``c`` the two flow channels (one rho per flow channel, as the paper's four
    output channels) and ``E_x`` the mean over pixels weighted by ``weights`` (the
    fraction of valid ground truth in each pixel of level ``l``), over the whole batch.

    Parameters
    ----------
    flows : per level (B, 2, H_l, W_l) predicted flow p~_l, pixels.
    rhos : per level (B, 2, H_l, W_l) logits rho_l.
    targets : per level (B, 2, H_l, W_l) ground truth p^_l, pixels.
    weights : per level (B, 1, H_l, W_l) pixel weights in [0, 1].
    alpha : alpha_l, one per level.
    epsilon : ε of Eq. (7).

    Returns
    -------
    Scalar tensor.
    """
    torch = _torch()
    sp = torch.nn.functional.softplus
    if not (len(flows) == len(rhos) == len(targets) == len(weights) == len(alpha)):
        raise ValueError(
            f"flows, rhos, targets, weights and alpha must have one entry per level, got "
            f"{len(flows)}, {len(rhos)}, {len(targets)}, {len(weights)}, {len(alpha)}"
        )
    total = flows[0].new_zeros(())
    for f, r, t, w, a in zip(flows, rhos, targets, weights, alpha, strict=True):
        per_px = (torch.abs(t - f) / sp(r + epsilon) + sp(r)).sum(1, keepdim=True)
        total = total + a * (per_px * w).sum() / w.sum().clamp_min(1e-6)
    return total


def downsample_flow(
    flow: torch.Tensor, valid: torch.Tensor, stride: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground truth at a pyramid level: the mean of the valid flow in each block.

    Parameters
    ----------
    flow : (B, 2, H, W) full-resolution flow, pixels.
    valid : (B, 1, H, W) 0/1 float mask.
    stride : block size; H and W must be multiples of it.

    Returns
    -------
    flow_l : (B, 2, H / stride, W / stride), full-resolution pixels (values not rescaled).
    weight_l : (B, 1, H / stride, W / stride), the valid fraction of each block.
    """
    fn = _torch().nn.functional
    if stride == 1:
        return flow, valid
    wsum = fn.avg_pool2d(valid, stride)
    fsum = fn.avg_pool2d(flow * valid, stride)
    return fsum / wsum.clamp_min(1e-6), wsum


def multiscale_loss(
    out: PWCOutput, flow: torch.Tensor, valid: torch.Tensor, config: PWCConfig
) -> torch.Tensor:
    """Eq. (7) for a network output against full-resolution ground truth.

    ``flow`` (B, 2, H, W) pixels and ``valid`` (B, 1, H, W) 0/1 are block-averaged to
    each level by :func:`downsample_flow`.
    """
    targets, weights = [], []
    for s in config.strides:
        t, w = downsample_flow(flow, valid, s)
        targets.append(t)
        weights.append(w)
    return heteroscedastic_loss(
        out.flows, out.rhos, targets, weights, config.alpha, epsilon=config.epsilon
    )


def uncertainty_from_rho(
    rhos: list[torch.Tensor], size: tuple[int, int], alpha: tuple[float, ...]
) -> torch.Tensor:
    """The pipeline's rho map: the alpha_l-weighted mean of the levels' rho (Sec. II-D).

    Every ``rho_l`` (B, 2, H_l, W_l) is upsampled bilinearly to ``size`` (H, W), averaged
    with weights ``alpha_l / sum(alpha)`` and mapped to
    ``softplus(rho_x)**2 + softplus(rho_y)**2``, the predicted L1 end-point error in
    pixels (see the module docstring). Returns (B, H, W).
    """
    torch = _torch()
    fn = torch.nn.functional
    acc = None
    for r, a in zip(rhos, alpha, strict=True):
        up = fn.interpolate(r, size=size, mode="bilinear", align_corners=False)
        acc = a * up if acc is None else acc + a * up
    assert acc is not None
    rho_bar = acc / float(sum(alpha))
    return (fn.softplus(rho_bar) ** 2).sum(1)


# ----------------------------------------------------------------------------- weights files


def _plain(value: Any) -> Any:
    """``value`` as plain dicts, lists, str, int, float, bool and None, which
    ``torch.load(weights_only=True)`` accepts (a ``TorchVersion`` or numpy scalar is not)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if value is None or type(value) in (bool, int, float, str):
        return value
    if isinstance(value, bool | int | float | np.generic):
        return value.item() if isinstance(value, np.generic) else type(value).__mro__[1](value)
    return str(value)


def _config_of(net: Any) -> PWCConfig:
    cfg = getattr(net, "config", None)
    if not isinstance(cfg, PWCConfig):
        raise ValueError(f"expected a network of build_network, got {type(net).__name__}")
    return cfg


def save_weights(
    path: str | Path, net: torch.nn.Module, *, meta: dict[str, Any] | None = None
) -> Path:
    """Write ``net``'s weights, its :class:`PWCConfig` and ``meta`` (plain values) atomically."""
    return write_weights_blob(path, WEIGHTS_FORMAT, _config_of(net).to_dict(), net, meta)


def write_weights_blob(
    path: str | Path,
    format_tag: str,
    config: dict[str, Any],
    net: torch.nn.Module,
    meta: dict[str, Any] | None,
) -> Path:
    """Write a NudgeSeg weights file atomically: ``format``, the network's ``config``
    dict, its tensors (CPU copies) and ``meta`` (as plain values)."""
    import os

    torch = _torch()
    p = Path(path)
    blob = {
        "format": format_tag,
        "config": config,
        "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "meta": _plain(dict(meta or {})),
    }
    tmp = p.with_name(p.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, p)
    return p


def read_weights_blob(p: Path, format_tag: str, what: str) -> dict[str, Any]:
    """The dict of a NudgeSeg weights file ``p`` whose ``format`` is ``format_tag``.

    Raises
    ------
    WeightsError
        naming the file (and ``what`` it should hold), if it is missing, not a readable
        torch file, or of another format.
    """
    torch = _torch()
    if not p.is_file():
        raise WeightsError(f"{what} weights file {p} not found")
    try:
        blob = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types here: pickle, zip, EOF, Runtime
        raise WeightsError(
            f"{what} weights file {p} is corrupt or not a torch file: "
            f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        ) from exc
    if not isinstance(blob, dict) or blob.get("format") != format_tag:
        raise WeightsError(
            f"{p} is not a NudgeSeg {what} weights file (expected format {format_tag!r}, "
            f"got {blob.get('format') if isinstance(blob, dict) else type(blob).__name__!r})"
        )
    return blob


def load_checked_state(net: torch.nn.Module, blob: dict[str, Any], p: Path, what: str) -> None:
    """Load ``blob["state_dict"]`` into ``net`` (then eval mode) after checking that every
    tensor is there, has the network's shape and is finite; :class:`WeightsError`
    naming the file ``p`` and the network ``what`` otherwise."""
    torch = _torch()
    state = blob.get("state_dict")
    if not isinstance(state, dict):
        raise WeightsError(f"{p} holds no state_dict")
    want = net.state_dict()
    problems = [
        f"{k} has shape {tuple(state[k].shape)}, the network needs {tuple(v.shape)}"
        for k, v in want.items()
        if k in state and tuple(state[k].shape) != tuple(v.shape)
    ]
    problems += [f"missing {k} {tuple(v.shape)}" for k, v in want.items() if k not in state]
    problems += [f"unexpected {k}" for k in state if k not in want]
    if problems:
        more = f" (and {len(problems) - 5} more)" if len(problems) > 5 else ""
        raise WeightsError(f"weights in {p} do not fit {what}: " + "; ".join(problems[:5]) + more)
    bad = [k for k, v in state.items() if not bool(torch.isfinite(v.float()).all())]
    if bad:
        raise WeightsError(f"weights in {p} are not finite: {bad[:5]}")
    net.load_state_dict({k: v.float() for k, v in state.items()})
    net.eval()


def load_weights(
    path: str | Path | None = None, *, config: PWCConfig | None = None
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """Load a weights file of :func:`save_weights` into a network in eval mode.

    Parameters
    ----------
    path : the file; None loads :data:`DEFAULT_WEIGHTS`.
    config : the architecture to load into; None takes the file's.

    Returns
    -------
    The network (``torch.nn.Module``, eval mode, CPU) and the file's ``meta`` dict.

    Raises
    ------
    WeightsError
        (a ``ValueError``) naming the file, if it is missing, not a readable torch file,
        not a NudgeSeg PWC-Net weights file, or holds tensors that do not fit the
        network (wrong shapes, missing or unexpected parameters).
    """
    p = Path(DEFAULT_WEIGHTS if path is None else path)
    blob = read_weights_blob(p, WEIGHTS_FORMAT, "PWC-Net")
    try:
        cfg = config or PWCConfig.from_dict(dict(blob["config"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise WeightsError(f"{p} holds an invalid PWCConfig: {exc}") from exc
    net = build_network(cfg, seed=0)
    load_checked_state(net, blob, p, f"the PWC-Net {cfg}")
    meta = blob.get("meta", {})
    return net, dict(meta) if isinstance(meta, dict) else {}


# ----------------------------------------------------------------------------- the backend


@dataclass(frozen=True)
class TilingConfig:
    """How :class:`PWCFlow` splits an image into overlapping tiles.

    The shipped network was trained on 256 x 192 crops, where its coarsest level is an
    8 x 6 grid that always sees the image border. On whole 800 x 600 images its stride-32
    estimate overshoots large motions (held-out simulator camera moves: mean EPE 15 px
    whole-image, 1.0 px in 320 x 256 tiles), so by default it runs on tiles of about
    the training size and blends them. Tiles are processed as one batch.
    """

    tile: tuple[int, int] | None = (
        320,
        256,
    )  # (W, H) of a tile, px, multiples of 32; None = whole image
    min_overlap_px: int = 64  # smallest overlap of neighbouring tiles, px
    # Blend weights rise linearly over this distance from an inner tile edge, px (None:
    # over the whole overlap). The network's rho rises near its input's border, which
    # left seams with a short ramp.
    ramp_px: int | None = None

    def __post_init__(self) -> None:
        if self.tile is not None and (
            len(self.tile) != 2 or any(t < 32 or t % 32 for t in self.tile)
        ):
            raise ValueError(f"tile must be (W, H), multiples of 32 pixels, got {self.tile}")
        if self.tile is not None and not 0 <= self.min_overlap_px < min(self.tile):
            raise ValueError(
                f"min_overlap_px must be in [0, {min(self.tile)}), got {self.min_overlap_px}"
            )
        if self.ramp_px is not None and self.ramp_px < 1:
            raise ValueError(f"ramp_px must be >= 1, got {self.ramp_px}")


def _tile_starts(n: int, t: int, overlap: int) -> list[int]:
    """Evenly spread starts of tiles of length ``t`` covering ``0..n`` (``n >= t``)."""
    if n <= t:
        return [0]
    k = int(np.ceil((n - overlap) / (t - overlap)))
    k = max(k, 2)
    return [int(round(i * (n - t) / (k - 1))) for i in range(k)]


def _ramp(t: int, starts: list[int], ramp_px: int | None) -> Any:
    """Blend weights (t,) rising linearly from ~0 at a tile's start over ``ramp_px``
    pixels (None: over the tiles' actual overlap, so the weights of neighbours sum to ~1)."""
    torch = _torch()
    overlap = min((starts[i] + t - starts[i + 1] for i in range(len(starts) - 1)), default=t)
    r = float(max(1, overlap if ramp_px is None else ramp_px))
    return torch.clamp((torch.arange(t) + 0.5) / r, max=1.0)


class PWCFlow(ImageFlowEstimator):
    """Flow backend: the compact PWC-Net with its learned rho (Sec. II-D).

    Implements :class:`~nudgeseg.perception.flow.FlowEstimator`. The uncertainty is the
    predicted L1 end-point error in pixels, from the alpha-weighted mean of all levels'
    rho (see the module docstring); like DIS's forward-backward rho it is large at
    occlusions and motion boundaries, and it also rises on untextured surfaces.

    Parameters
    ----------
    weights : a weights file of :func:`save_weights`; None loads the shipped
        :data:`DEFAULT_WEIGHTS`.
    tiling : how large images are split (see :class:`TilingConfig`).
    num_threads : if given, ``torch.set_num_threads`` (a process-wide setting) is called.
    """

    name = "pwc"

    def __init__(
        self,
        weights: str | Path | None = None,
        *,
        tiling: TilingConfig = TilingConfig(),
        num_threads: int | None = None,
    ) -> None:
        torch = _torch()
        if num_threads is not None:
            if num_threads < 1:
                raise ValueError(f"num_threads must be >= 1, got {num_threads}")
            torch.set_num_threads(int(num_threads))
        self.net, self.meta = load_weights(weights)
        self.config: PWCConfig = _config_of(self.net)
        self.tiling = tiling
        self.weights = Path(DEFAULT_WEIGHTS if weights is None else weights)

    def estimate_images(
        self, reference_image: NDArray[np.uint8], moving_image: NDArray[np.uint8]
    ) -> FlowResult:
        """As :meth:`estimate`, on bare (H, W) uint8 images."""
        ref = check_image("reference_image", reference_image)
        mov = check_image("moving_image", moving_image, ref.shape)
        torch = _torch()
        fn = torch.nn.functional
        h, w = ref.shape
        s = self.config.max_stride
        # the image padded to a multiple of the stride; tiles no larger than that
        big_h, big_w = h + (-h) % s, w + (-w) % s
        tile = self.tiling.tile
        tw, th = (big_w, big_h) if tile is None else (min(tile[0], big_w), min(tile[1], big_h))
        ov = self.tiling.min_overlap_px
        ys = _tile_starts(big_h, th, ov)
        xs = _tile_starts(big_w, tw, ov)
        with torch.inference_mode():
            x = torch.from_numpy(np.stack([ref, mov]).astype(np.float32))[:, None]
            x = fn.pad(x, (0, big_w - w, 0, big_h - h), mode="replicate")
            boxes = [(y, xx) for y in ys for xx in xs]
            a = torch.cat([x[0:1, :, y : y + th, xx : xx + tw] for y, xx in boxes])
            b = torch.cat([x[1:2, :, y : y + th, xx : xx + tw] for y, xx in boxes])
            # each tile normalised on its own, as each training crop was (normalising
            # over the whole image raised the held-out simulator EPE from 1.24 to 1.49 px)
            out = self.net(*normalise_pair(a, b))
            flows = fn.interpolate(
                out.flows[0], size=(th, tw), mode="bilinear", align_corners=False
            )
            rhos = uncertainty_from_rho(out.rhos, (th, tw), self.config.alpha)
            acc = torch.zeros(3, big_h, big_w)
            wsum = torch.zeros(1, big_h, big_w)
            ramp_y = _ramp(th, ys, self.tiling.ramp_px)
            ramp_x = _ramp(tw, xs, self.tiling.ramp_px)
            for k, (y, xx) in enumerate(boxes):
                # weights fall to ~0 towards tile edges inside the image, not at its border
                wy, wx = torch.ones(th), torch.ones(tw)
                if y > 0:
                    wy = wy * ramp_y
                if y + th < big_h:
                    wy = wy * ramp_y.flip(0)
                if xx > 0:
                    wx = wx * ramp_x
                if xx + tw < big_w:
                    wx = wx * ramp_x.flip(0)
                wt = (wy[:, None] * wx[None])[None]
                both = torch.cat([flows[k], rhos[k : k + 1]], 0)
                acc[:, y : y + th, xx : xx + tw] += both * wt
                wsum[:, y : y + th, xx : xx + tw] += wt
            res = (acc / wsum)[:, :h, :w]
        flow_np = res[:2].permute(1, 2, 0).contiguous().numpy().astype(np.float32)
        rho_np = res[2].contiguous().numpy().astype(np.float32)
        return FlowResult(flow=flow_np, uncertainty=rho_np)


def make_pwc(**kwargs: Any) -> PWCFlow:
    """Registry factory: ``make_pwc(weights=None, tiling=TilingConfig(), num_threads=None)``."""
    return PWCFlow(**kwargs)
