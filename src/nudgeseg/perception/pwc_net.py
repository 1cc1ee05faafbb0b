"""The ``torch.nn`` modules of the compact PWC-Net (:mod:`nudgeseg.perception.pwc`).

Kept apart so that importing :mod:`nudgeseg.perception.pwc` (and the classical flow
backends) does not import PyTorch; :func:`nudgeseg.perception.pwc._nets` imports this
module the first time a network is built.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.nn import functional as fn

from nudgeseg.perception.pwc import PWCConfig, PWCOutput, correlation, warp

__all__ = ["Correlation", "Estimator", "PWCNet"]


class Correlation(torch.autograd.Function):  # type: ignore[misc]
    """The cost volume of :func:`correlation`, with an in-place backward."""

    @staticmethod
    def forward(ctx: Any, f1: Any, f2: Any, d: int) -> Any:
        b, c, h, w = f1.shape
        n = 2 * d + 1
        f2p = fn.pad(f2, (d, d, d, d))
        out = f1.new_empty(b, n * n, h, w)
        for dy in range(n):
            for dx in range(n):
                out[:, dy * n + dx] = (f1 * f2p[:, :, dy : dy + h, dx : dx + w]).sum(1)
        out.div_(c)
        ctx.save_for_backward(f1, f2p)
        ctx.d = d
        return out

    @staticmethod
    def backward(ctx: Any, grad: Any) -> tuple[Any, Any, None]:
        f1, f2p = ctx.saved_tensors
        d = ctx.d
        _, c, h, w = f1.shape
        n = 2 * d + 1
        g = grad / c
        g1, g2p = torch.zeros_like(f1), torch.zeros_like(f2p)
        for dy in range(n):
            for dx in range(n):
                gk = g[:, dy * n + dx : dy * n + dx + 1]
                g1.addcmul_(gk, f2p[:, :, dy : dy + h, dx : dx + w])
                g2p[:, :, dy : dy + h, dx : dx + w].addcmul_(gk, f1)
        return g1, g2p[:, :, d : d + h, d : d + w], None


def conv(cin: int, cout: int, *, stride: int = 1, dilation: int = 1) -> Any:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation),
        nn.LeakyReLU(0.1),
    )


class Estimator(nn.Module):  # type: ignore[misc]
    """Flow and rho of one level from cost volume, features, and the level above."""

    def __init__(self, cin: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        layers, c = [], cin
        for h in hidden:
            layers.append(conv(c, h))
            c = h
        self.body = nn.Sequential(*layers)
        self.head = nn.Conv2d(c, 4, 3, 1, 1)
        self.out_channels = c

    def forward(self, x: Any) -> tuple[Any, Any, Any]:
        feat = self.body(x)
        out = self.head(feat)
        return out[:, :2], out[:, 2:], feat


class PWCNet(nn.Module):  # type: ignore[misc]
    """Compact PWC-Net with the four-channel head of Sec. II-D."""

    def __init__(self, config: PWCConfig) -> None:
        super().__init__()
        self.config = config
        chans = config.pyramid_channels
        self.pyramid = nn.ModuleList()
        c = 1
        for ch in chans:
            self.pyramid.append(nn.Sequential(conv(c, ch, stride=2), conv(ch, ch)))
            c = ch
        n_corr = (2 * config.search_range + 1) ** 2
        self.estimators = nn.ModuleList()
        # finest flow level first, so estimators[i] has stride config.strides[i]
        for i in range(config.num_flow_levels):
            level = config.finest_level + i  # pyramid level 1..L
            coarsest = i == config.num_flow_levels - 1
            cin = n_corr + chans[level - 1] + (0 if coarsest else 4)
            self.estimators.append(Estimator(cin, config.estimator_channels))
        finest: Any = self.estimators[0]
        ctx, c = [], int(finest.out_channels) + 2
        for ch, dil in zip(config.context_channels, config.context_dilations, strict=True):
            ctx.append(conv(c, ch, dilation=dil))
            c = ch
        self.context = nn.Sequential(*ctx, nn.Conv2d(c, 2, 3, 1, 1))
        # He initialisation for leaky ReLUs keeps the features' scale through the
        # pyramid; with PyTorch's default the stride-32 features were ~100 times
        # smaller than the input and the cost volume ~1e-4, which stalled training.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, a=0.1, nonlinearity="leaky_relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        with torch.no_grad():
            est: Any
            for est in self.estimators:
                est.head.weight.mul_(0.1)
                est.head.bias[2:].fill_(0.5)  # softplus(0.5) ~ 1: b starts at ~1
            last: Any = self.context[-1]
            last.weight.mul_(0.1)

    def features(self, x: Any) -> list[Any]:
        out = []
        for block in self.pyramid:
            x = block(x)
            out.append(x)
        return out

    def forward(self, im1: Any, im2: Any) -> PWCOutput:
        """``im1``, ``im2``: (B, 1, H, W) normalised images, H and W multiples of
        ``config.max_stride``."""
        cfg = self.config
        both = self.features(torch.cat([im1, im2], 0))
        b = im1.shape[0]
        flows: list[Any] = []
        rhos: list[Any] = []
        flow: Any = None
        rho: Any = None
        feat = None
        for i in reversed(range(cfg.num_flow_levels)):
            stride = cfg.strides[i]
            f = both[cfg.finest_level + i - 1]
            f1, f2 = f[:b], f[b:]
            if cfg.cosine_cost:
                g = fn.normalize(f, dim=1, eps=1e-6) * float(f.shape[1]) ** 0.5
                g1, g2 = g[:b], g[b:]
            else:
                g1, g2 = f1, f2
            if flow is None:
                corr = correlation(g1, g2, cfg.search_range)
                x = torch.cat([fn.leaky_relu(corr, 0.1), f1], 1)
            else:
                size = f1.shape[-2:]
                flow = fn.interpolate(flow, size=size, mode="bilinear", align_corners=False)
                rho = fn.interpolate(rho, size=size, mode="bilinear", align_corners=False)
                corr = correlation(g1, warp(g2, flow / stride), cfg.search_range)
                x = torch.cat([fn.leaky_relu(corr, 0.1), f1, flow / stride, rho], 1)
            delta, rho, feat = self.estimators[i](x)
            flow = delta * stride if flow is None else flow + delta * stride
            if i == 0:
                flow = flow + stride * self.context(torch.cat([feat, flow / stride], 1))
            flows.insert(0, flow)
            rhos.insert(0, rho)
        return PWCOutput(flows=flows, rhos=rhos)
