"""The ``torch.nn`` module of the learned DIS refinement (:mod:`nudgeseg.perception.refine`).

Kept apart so that importing :mod:`nudgeseg.perception.refine` (and the flow registry)
does not import PyTorch; :func:`nudgeseg.perception.refine.build_refine_network`
imports this module the first time a network is built.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.nn import functional as fn

from nudgeseg.perception.refine import RefineConfig

__all__ = ["RefineNet", "neighbour_offsets", "RHO_FEATURES", "RHO_HIDDEN"]

RHO_FEATURES = 6  # pieces of evidence of the full-resolution rho (RefineNet.rho_features)
RHO_HIDDEN = 16  # hidden units of its head
RHO_FLOOR = 1e-6  # least expected error it predicts, px


def _conv(cin: int, cout: int, *, stride: int = 1, dilation: int = 1) -> Any:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation),
        nn.LeakyReLU(0.1),
    )


def neighbour_offsets(dilations: tuple[int, ...]) -> list[tuple[int, int]]:
    """The centre and the 8 neighbours at each dilation, ``(dy, dx)`` in stride-2 pixels."""
    out = [(0, 0)]
    for d in dilations:
        out += [(dy * d, dx * d) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    return out


class RefineNet(nn.Module):  # type: ignore[misc]
    """A small U-Net that re-estimates the DIS flow at stride 2, and its rho.

    Encoder at strides 2, 4 and 8 (dilated at 8 for a wide view), decoder with skip
    connections back to stride 2, where the head gives, per pixel:

    - one logit per neighbour offset (:func:`neighbour_offsets`: the pixel and its 8
      neighbours at each of ``config.dilations``); the flow is the softmax-weighted
      mean of the DIS flow at those neighbours (a convex combination: it can only
      choose and blend flows DIS found nearby, e.g. the flow of the correct side of a
      motion boundary, or smooth DIS's patch noise), plus
    - a small residual (dx, dy) in pixels, and
    - two rho logits (Eq. 7).

    Input height and width must be multiples of 8.
    """

    def __init__(self, config: RefineConfig) -> None:
        super().__init__()
        self.config = config
        c1, c2, c3 = config.channels
        cin = config.input_channels
        self.offsets = neighbour_offsets(config.dilations)
        self.pad = max(config.dilations)
        self.enc1 = _conv(cin, c1, stride=2)
        self.enc2 = nn.Sequential(_conv(c1, c2, stride=2), _conv(c2, c2))
        self.enc3 = nn.Sequential(
            _conv(c2, c3, stride=2), _conv(c3, c3, dilation=2), _conv(c3, c3, dilation=4)
        )
        self.dec2 = _conv(c3 + c2, c2)
        # a 1x1 mix then one 3x3 at stride 2: a 3x3 on the concatenation cost 3.7 ms of
        # the 9.4 ms of a 256x336 crop
        self.dec1 = nn.Sequential(nn.Conv2d(c2 + c1, c1, 1), nn.LeakyReLU(0.1), _conv(c1, c1))
        self.head = nn.Conv2d(c1, len(self.offsets) + 4, 1)
        # The full-resolution rho (config.full_rho): a per-pixel MLP, shared by the two
        # flow channels, from RHO_FEATURES pieces of evidence to the expected error.
        self.rho_head = (
            nn.Sequential(
                nn.Linear(RHO_FEATURES, RHO_HIDDEN),
                nn.LeakyReLU(0.1),
                nn.Linear(RHO_HIDDEN, RHO_HIDDEN),
                nn.LeakyReLU(0.1),
                nn.Linear(RHO_HIDDEN, 1),
            )
            if config.full_rho
            else None
        )
        for m in self.modules():
            if isinstance(m, nn.Conv2d) and m.bias is not None:
                nn.init.kaiming_normal_(m.weight, a=0.1, nonlinearity="leaky_relu")
                nn.init.zeros_(m.bias)
        # start as DIS: all weight on the pixel itself, no residual, rho at DIS's error
        with torch.no_grad():
            self.head.weight.mul_(0.01)
            assert self.head.bias is not None
            self.head.bias[0] = 8.0  # e^8 / (e^8 + 32): 99 % on the pixel itself
            self.head.bias[-2:].fill_(config.initial_rho)

    def forward(self, x: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
        """Inputs (B, C, H, W) and the DIS flow at stride 2 (B, 2, H / 2, W / 2), in
        full-resolution pixels -> (B, 4, H / 2, W / 2): the refined flow (full-resolution
        pixels) and the two rho logits, at stride 2. :meth:`full` upsamples it."""
        a = self.enc1(x)
        b = self.enc2(a)
        c = self.enc3(b)
        b = self.dec2(torch.cat([fn.interpolate(c, scale_factor=2.0, mode="nearest"), b], 1))
        a = self.dec1(torch.cat([fn.interpolate(b, scale_factor=2.0, mode="nearest"), a], 1))
        out = self.head(a)
        k = len(self.offsets)
        # softmax over the offsets; by hand, as torch.softmax along the channels of this
        # slice took 1.2 ms of a 256x336 crop. Logits are capped so exp cannot overflow.
        w = torch.exp(out[:, :k].clamp(max=30.0))
        w = w / w.sum(1, keepdim=True)
        h, wd = flow.shape[2:]
        p = self.pad
        fp = fn.pad(flow, (p, p, p, p), mode="replicate")
        mixed = w[:, :1] * flow
        if torch.is_grad_enabled():
            for i, (dy, dx) in enumerate(self.offsets[1:], 1):
                shifted = fp[:, :, p + dy : p + dy + h, p + dx : p + dx + wd]
                mixed = mixed + w[:, i : i + 1] * shifted
        else:
            # Inference: the same products added in the same order, into one buffer
            # (bit for bit the sum above; a fresh tensor per offset cost a third more).
            term = torch.empty_like(mixed)
            for i, (dy, dx) in enumerate(self.offsets[1:], 1):
                shifted = fp[:, :, p + dy : p + dy + h, p + dx : p + dx + wd]
                torch.mul(w[:, i : i + 1], shifted, out=term)
                mixed.add_(term)
        refined = mixed + out[:, k : k + 2] * self.config.correction_scale
        return torch.cat([refined, out[:, k + 2 :]], 1)

    def full_rho(self, out: torch.Tensor, half: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The full-resolution rho logits (B, 2, H, W) from the network's output ``out``
        (B, 4, H/2, W/2), the DIS flow at stride 2 it was given (``half``) and its
        inputs ``x`` (B, 8, H, W); without ``config.full_rho``, the upsampled rho of
        :meth:`full`.

        Per stride-2 pixel and flow channel, a small MLP (``rho_head``) maps the log of
        the evidence of :meth:`rho_features` to the expected absolute error ``E`` (what
        ``softplus(rho)**2`` predicts, Eq. 7; a softplus keeps it positive). ``E`` is
        upsampled bilinearly and turned back into a logit, ``softplus^-1(sqrt(E))``. It
        is trained with Eq. (7) after the rest of the network
        (:func:`nudgeseg.train.train_flow.train_rho_head`).
        """
        if self.rho_head is None:
            return self.full(out)[1]
        return torch.log(torch.expm1(self.full_error(out, half, x).sqrt()))

    def full_error(self, out: torch.Tensor, half: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``E`` of :meth:`full_rho` (B, 2, H, W), pixels: ``softplus(full_rho)**2``
        without the round trip through the logit (what inference hands on)."""
        if self.rho_head is None:
            raise ValueError("full_error needs a network built with RefineConfig(full_rho=True)")
        f = torch.log1p(self.rho_features(out, half, x))
        b, _, h, w = f.shape
        # (B, C*F, h, w) -> (B, C, h, w, F): the head runs on the last axis
        per = f.view(b, RHO_FEATURES, 2, h, w).permute(0, 2, 3, 4, 1)
        err = fn.softplus(self.rho_head(per)[..., 0]) + RHO_FLOOR
        return fn.interpolate(err, scale_factor=2.0, mode="bilinear", align_corners=False)

    def rho_features(self, out: torch.Tensor, half: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Evidence for the full-resolution rho at stride 2, (B, 2 * RHO_FEATURES, H/2,
        W/2), each non-negative, two channels (x, y) per piece of evidence. The
        full-resolution ones are max-pooled over 2 x 2 pixels, so that one failing
        pixel still counts:

        - softplus(rho)**2, the network's predicted error, px;
        - |loop|, DIS's forward-backward loop as the input holds it, px: sharp at the
          pixel whose flow fails its round trip;
        - |refined - DIS|, where the network moved the flow (both at stride 2), px;
        - |residual|, the brightness-constancy residual of DIS's warp (normalised grey);
        - the out-of-view flag;
        - the reference frame's gradient, |dI/du| + |dI/dv| (normalised grey): texture.

        The last three are the same in both channels.
        """
        c = self.config
        ref = x[:, 0:1]
        grad = torch.zeros_like(ref)
        grad[..., :, 1:-1] += (ref[..., :, 2:] - ref[..., :, :-2]).abs()
        grad[..., 1:-1, :] += (ref[..., 2:, :] - ref[..., :-2, :]).abs()
        full = torch.cat([(x[:, 5:7] * c.loop_scale).abs(), x[:, 2:3].abs(), x[:, 7:8], grad], 1)
        if torch.is_grad_enabled():
            pooled = fn.max_pool2d(full, 2)
        else:
            # Inference: 2 x 2 max-pooling as the maximum of the four strided views,
            # the same values as fn.max_pool2d(full, 2) (the sizes are even) without the
            # indices that CPU max-pooling computes anyway (0.3 ms against 3 ms on a
            # 256 x 336 crop). Training keeps max_pool2d and its gradient.
            pooled = torch.maximum(
                torch.maximum(full[..., 0::2, 0::2], full[..., 0::2, 1::2]),
                torch.maximum(full[..., 1::2, 0::2], full[..., 1::2, 1::2]),
            )
        both = [pooled[:, k : k + 1].expand(-1, 2, -1, -1) for k in (2, 3, 4)]
        return torch.cat(
            [fn.softplus(out[:, 2:4]) ** 2, pooled[:, 0:2], (out[:, :2] - half).abs()] + both, 1
        )

    @staticmethod
    def full(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The stride-2 output upsampled bilinearly to full resolution, split into
        (flow (B, 2, H, W) px, rho logits (B, 2, H, W))."""
        up = fn.interpolate(out, scale_factor=2.0, mode="bilinear", align_corners=False)
        return up[:, :2], up[:, 2:]
