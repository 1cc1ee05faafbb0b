"""Training of the compact PWC-Net on simulator pairs, with resumable checkpoints (Sec. II-D).

Recipe (see docs/flow.md for the run that made the shipped weights):

1. Render ``n_pairs`` simulator pairs into a cache (:func:`~nudgeseg.train.flow_data.build_cache`,
   training seeds only); this is not counted in the training time.
2. Train for a wall-clock budget. Each batch mixes cached simulator pairs and
   FlyingChairs-style pairs made on the fly from cached frames
   (:func:`~nudgeseg.train.flow_data.flying_pair`), augmented by random scaling, crops,
   flips, and photometric changes applied identically to both frames (gamma, gain,
   offset, defocus blur), plus independent sensor noise per frame.
3. The first ``l1_fraction`` of the budget minimises the multi-scale L1 loss of Eq. (6)
   (flow only), the rest the heteroscedastic loss of Eq. (7) (flow and rho), as the paper
   builds Eq. (7) on Eq. (6). Adam; the learning rate warms up linearly, then follows a
   cosine over the *time* budget, so a resumed run keeps the same schedule.

``--minutes`` is the total budget across resumptions: a run that finds the checkpoint
``<out>.ckpt`` continues from its step and elapsed time until the budget is spent. The
weights file ``out`` is rewritten at every checkpoint, so a stopped run leaves usable
weights.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from nudgeseg.perception.pwc import (
    PWCConfig,
    build_network,
    downsample_flow,
    multiscale_loss,
    normalise_pair,
    save_weights,
)
from nudgeseg.perception.refine import (
    RefineConfig,
    build_refine_network,
    dis_flows,
    half_flow,
    refine_inputs,
    refine_loss,
    save_refine_weights,
)
from nudgeseg.train.flow_data import (
    TRAIN_SEED_BASE,
    PairArrays,
    SimPairConfig,
    build_cache,
    flying_pair,
    load_cache,
)

__all__ = [
    "FlowTrainConfig",
    "Batch",
    "make_batch",
    "train_flow",
    "checkpoint_path",
    "MODELS",
    "recipe",
    "train_rho_head",
    "rho_head_batch",
]


def _default_cache() -> str:
    return str(Path(tempfile.gettempdir()) / "nudgeseg-flow-cache")


@dataclass(frozen=True)
class FlowTrainConfig:
    """Data, augmentation and optimiser settings of :func:`train_flow`."""

    cache_dir: str = dataclasses.field(default_factory=_default_cache)  # pair cache folder
    n_pairs: int = 2400  # simulator pairs in the cache (training seeds)
    batch_size: int = 4  # pairs per step
    crop: tuple[int, int] = (256, 192)  # (W, H) training crop, pixels; multiples of 32
    learning_rate: float = 5e-4  # peak Adam learning rate
    min_lr_fraction: float = 0.03  # the cosine ends at this fraction of the peak
    warmup_steps: int = 200  # linear learning-rate warm-up, steps
    weight_decay: float = 0.0  # Adam L2 weight decay
    grad_clip: float = 100.0  # gradient norm clipping, catches spikes only (0 = off)
    l1_fraction: float = 0.4  # share of the budget trained with Eq. (6) before Eq. (7)
    flying_fraction: float = 0.3  # share of FlyingChairs-style pairs in a batch
    scale_probability: float = 0.5  # chance of rescaling a simulator pair
    scale_range: tuple[float, float] = (0.8, 1.5)  # its scale factor (flow scales with it)
    gamma_range: tuple[float, float] = (0.6, 1.6)  # gamma of both frames
    gain_range: tuple[float, float] = (0.6, 1.4)  # gain of both frames
    offset_range: tuple[float, float] = (-30.0, 30.0)  # offset of both frames, grey levels
    noise_std_max: float = 4.0  # per-frame Gaussian noise std drawn up to this, grey levels
    blur_probability: float = 0.2  # chance of a Gaussian defocus blur of both frames
    blur_sigma_max: float = 1.2  # its largest sigma, pixels
    # Keep the ground truth of hidden pixels (occluded in frame 1, or leaving the view)
    # in the loss with this weight (0 = visible pixels only, as the PWC-Net recipe).
    hidden_weight: float = 0.0
    checkpoint_every_s: float = 120.0  # wall-clock seconds between checkpoints
    threads: int = 1  # torch.set_num_threads for the run

    def __post_init__(self) -> None:
        if self.n_pairs < 1 or self.batch_size < 1:
            raise ValueError(
                f"n_pairs and batch_size must be >= 1, got {self.n_pairs}, {self.batch_size}"
            )
        if any(c % 32 or c < 32 for c in self.crop):
            raise ValueError(f"crop must be multiples of 32 pixels, got {self.crop}")
        if not 0.0 <= self.l1_fraction <= 1.0 or not 0.0 <= self.flying_fraction <= 1.0:
            raise ValueError(
                f"l1_fraction and flying_fraction must be in [0, 1], got {self.l1_fraction}, "
                f"{self.flying_fraction}"
            )
        if not 0.0 <= self.hidden_weight <= 1.0:
            raise ValueError(f"hidden_weight must be in [0, 1], got {self.hidden_weight}")
        if self.learning_rate <= 0 or self.threads < 1:
            raise ValueError(
                f"learning_rate and threads must be positive, got {self.learning_rate}, "
                f"{self.threads}"
            )


MODELS: tuple[str, ...] = ("learned", "pwc")
"""What ``train-flow --model`` trains: the DIS refinement (the learned flow) or the PWC-Net."""


def recipe(model: str) -> tuple[FlowTrainConfig, PWCConfig | RefineConfig]:
    """The training settings and architecture that made the shipped weights of ``model``.

    ``learned`` (docs/flow.md): batches of 8, a fifth FlyingChairs-style pairs, hidden
    pixels in the loss at full weight (so rho learns occlusion), L1 for the first 30 %
    of the budget, both cores. ``pwc``: the settings of the PWC-Net's 40-minute run.
    """
    if model == "learned":
        config = FlowTrainConfig(
            batch_size=8, hidden_weight=1.0, flying_fraction=0.2, l1_fraction=0.3, threads=2
        )
        return config, RefineConfig()
    if model == "pwc":
        return FlowTrainConfig(), PWCConfig()
    raise ValueError(f"unknown flow model {model!r}: choose one of {list(MODELS)}")


def checkpoint_path(out: str | Path) -> Path:
    """The checkpoint file next to the weights file ``out``: ``<out>.ckpt``."""
    p = Path(out)
    return p.with_name(p.name + ".ckpt")


# ----------------------------------------------------------------------------- batches


@dataclass(frozen=True)
class Batch:
    """A training batch as numpy arrays."""

    image0: NDArray[np.float32]  # (B, H, W) grey levels 0..255
    image1: NDArray[np.float32]  # (B, H, W)
    flow: NDArray[np.float32]  # (B, H, W, 2) (dx, dy) pixels (0 where weight is 0)
    valid: NDArray[np.float32]  # (B, H, W) 0/1: visible at the landing point
    weight: NDArray[np.float32]  # (B, H, W) loss weight: 1 visible, hidden_weight hidden


def _photometric(
    a: NDArray[np.float32], b: NDArray[np.float32], rng: np.random.Generator, c: FlowTrainConfig
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The same gamma, gain, offset and blur on both frames, then per-frame noise."""
    gamma = rng.uniform(*c.gamma_range)
    gain = rng.uniform(*c.gain_range)
    offset = rng.uniform(*c.offset_range)
    sigma = rng.uniform(0.3, c.blur_sigma_max) if rng.random() < c.blur_probability else 0.0
    out = []
    for img in (a, b):
        x = 255.0 * (np.clip(img, 0, 255) / 255.0) ** gamma * gain + offset
        if sigma > 0:
            x = np.asarray(cv2.GaussianBlur(x, (0, 0), sigma), np.float32)
        out.append(x)
    std = rng.uniform(0.0, c.noise_std_max)
    out = [np.clip(x + rng.normal(0.0, std, x.shape), 0, 255).astype(np.float32) for x in out]
    return out[0], out[1]


def _sim_sample(
    data: PairArrays, rng: np.random.Generator, c: FlowTrainConfig
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_]]:
    i = int(rng.integers(len(data)))
    a = data.image0[i].astype(np.float32)
    b = data.image1[i].astype(np.float32)
    f = data.flow[i].astype(np.float32)
    v = data.valid[i]
    cw, ch = c.crop
    h, w = a.shape
    s_min = max(ch / h, cw / w)
    if rng.random() < c.scale_probability or s_min > 1.0:
        s = rng.uniform(max(c.scale_range[0], s_min), max(c.scale_range[1], s_min))
        size = (max(cw, int(round(w * s))), max(ch, int(round(h * s))))
        sx, sy = size[0] / w, size[1] / h
        a = cv2.resize(a, size, interpolation=cv2.INTER_LINEAR)
        b = cv2.resize(b, size, interpolation=cv2.INTER_LINEAR)
        f = cv2.resize(f, size, interpolation=cv2.INTER_NEAREST) * np.array([sx, sy], np.float32)
        v = cv2.resize(v.view(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
        h, w = a.shape
    y = int(rng.integers(0, h - ch + 1))
    x = int(rng.integers(0, w - cw + 1))
    win = (slice(y, y + ch), slice(x, x + cw))
    return a[win], b[win], f[win], v[win]


def make_batch(
    data: PairArrays, rng: np.random.Generator, config: FlowTrainConfig = FlowTrainConfig()
) -> Batch:
    """Draw and augment one batch (see the module docstring for the augmentations)."""
    c = config
    cw, ch = c.crop
    a_s, b_s, f_s, v_s, w_s = [], [], [], [], []
    for _ in range(c.batch_size):
        if rng.random() < c.flying_fraction:
            idx = rng.integers(len(data), size=6)
            textures = [data.image0[int(k)] for k in idx]
            p = flying_pair(textures, size=(cw, ch), seed=rng)
            a, b = p.image0.astype(np.float32), p.image1.astype(np.float32)
            f, v = p.flow, p.valid
        else:
            a, b, f, v = _sim_sample(data, rng, c)
        if rng.random() < 0.5:
            a, b, f, v = (
                a[:, ::-1],
                b[:, ::-1],
                f[:, ::-1] * np.array([-1, 1], np.float32),
                v[:, ::-1],
            )
        if rng.random() < 0.5:
            a, b, f, v = a[::-1], b[::-1], f[::-1] * np.array([1, -1], np.float32), v[::-1]
        a, b = _photometric(np.ascontiguousarray(a), np.ascontiguousarray(b), rng, c)
        a_s.append(a)
        b_s.append(b)
        known = np.isfinite(f).all(-1)
        wt = np.where(v, 1.0, np.where(known, c.hidden_weight, 0.0)).astype(np.float32)
        f_s.append(np.where(wt[..., None] > 0, f, 0.0))
        v_s.append(v)
        w_s.append(wt)
    return Batch(
        image0=np.stack(a_s).astype(np.float32),
        image1=np.stack(b_s).astype(np.float32),
        flow=np.stack(f_s).astype(np.float32),
        valid=np.stack(v_s).astype(np.float32),
        weight=np.stack(w_s),
    )


# ----------------------------------------------------------------------------- models


def _weighted_mean(per_px: Any, weight: Any) -> Any:
    """``sum(per_px * weight) / sum(weight)`` over a batch: (B, C, H, W) and (B, 1, H, W)."""
    return (per_px.sum(1, keepdim=True) * weight).sum() / weight.sum().clamp_min(1e-6)


def _epe(flow: Any, pred: Any, weight: Any) -> float:
    """Mean end-point error of ``pred`` against ``flow`` over ``weight``, pixels."""
    return float(_weighted_mean(((flow - pred) ** 2).sum(1, keepdim=True).sqrt(), weight))


class _PWCTrainer:
    """Loss of the compact PWC-Net: Eq. (6) over its levels, then Eq. (7)."""

    kind = "pwc"

    def __init__(self, network: PWCConfig) -> None:
        self.network = network

    def build(self, seed: int) -> Any:
        return build_network(self.network, seed=seed)

    def save(self, out: Path, net: Any, meta: dict[str, Any]) -> None:
        save_weights(out, net, meta=meta)

    def loss(self, net: Any, batch: Batch, l1: bool) -> tuple[Any, float]:
        import torch

        network = self.network
        a = torch.from_numpy(batch.image0)[:, None]
        b = torch.from_numpy(batch.image1)[:, None]
        flow = torch.from_numpy(batch.flow).permute(0, 3, 1, 2).contiguous()
        weight = torch.from_numpy(batch.weight)[:, None]
        o = net(*normalise_pair(a, b))
        if l1:  # Eq. (6): multi-scale L1 of the flow alone
            loss = flow.new_zeros(())
            for f, s, al in zip(o.flows, network.strides, network.alpha, strict=True):
                t, w = downsample_flow(flow, weight, s)
                loss = loss + al * _weighted_mean((t - f).abs(), w)
        else:  # Eq. (7)
            loss = multiscale_loss(o, flow, weight, network)
        with torch.no_grad():
            valid = torch.from_numpy(batch.valid)[:, None]
            t4, w4 = downsample_flow(flow, valid, network.strides[0])
            epe = _epe(t4, o.flows[0], w4)
        return loss, epe


def refine_batch_inputs(batch: Batch, network: RefineConfig) -> tuple[Any, Any]:
    """The learned flow's inputs for a batch, DIS run on every augmented sample as at
    inference: (B, 8, H, W) :func:`refine_inputs` and (B, 2, H/2, W/2) DIS flows at
    stride 2 (:func:`half_flow`), as tensors."""
    import torch

    xs, halves = [], []
    for a, b in zip(batch.image0, batch.image1, strict=True):
        a8 = np.clip(np.rint(a), 0, 255).astype(np.uint8)
        b8 = np.clip(np.rint(b), 0, 255).astype(np.uint8)
        fwd, bwd = dis_flows(a8, b8, network)
        xs.append(refine_inputs(a8, b8, fwd, bwd, network))
        halves.append(half_flow(fwd))
    x = torch.from_numpy(np.stack(xs))
    half = torch.from_numpy(np.stack(halves)).permute(0, 3, 1, 2).contiguous()
    return x, half


class _RefineTrainer:
    """Loss of the learned DIS refinement: L1 (Eq. 6, one level), then Eq. (7).

    DIS runs on every augmented sample, as it will at inference."""

    kind = "learned"

    def __init__(self, network: RefineConfig) -> None:
        self.network = network

    def build(self, seed: int) -> Any:
        return build_refine_network(self.network, seed=seed)

    def save(self, out: Path, net: Any, meta: dict[str, Any]) -> None:
        save_refine_weights(out, net, meta=meta)

    def loss(self, net: Any, batch: Batch, l1: bool) -> tuple[Any, float]:
        import torch

        x, half = refine_batch_inputs(batch, self.network)
        flow = torch.from_numpy(batch.flow).permute(0, 3, 1, 2).contiguous()
        weight = torch.from_numpy(batch.weight)[:, None]
        valid = torch.from_numpy(batch.valid)[:, None]
        pred, rho = net.full(net(x, half))
        # the flow learns from visible pixels only; hidden ones (weight > 0 there) train
        # rho alone, through the detached flow, so that rho learns occlusion without the
        # flow being pulled towards motions no frame shows
        pred_loss = torch.where(valid > 0, pred, pred.detach())
        if l1:
            loss = _weighted_mean((flow - pred).abs(), valid)
        else:
            loss = refine_loss(pred_loss, rho, flow, weight, self.network)
        with torch.no_grad():
            epe = _epe(flow, pred, valid)
        return loss, epe


def _trainer(network: PWCConfig | RefineConfig) -> _PWCTrainer | _RefineTrainer:
    if isinstance(network, RefineConfig):
        return _RefineTrainer(network)
    if isinstance(network, PWCConfig):
        return _PWCTrainer(network)
    raise ValueError(f"network must be a PWCConfig or a RefineConfig, got {type(network).__name__}")


# ----------------------------------------------------------------------------- training


def _lr(step: int, progress: float, c: FlowTrainConfig) -> float:
    warm = min(1.0, (step + 1) / max(1, c.warmup_steps))
    cos = 0.5 * (1.0 + np.cos(np.pi * min(1.0, progress)))
    return float(c.learning_rate * warm * (c.min_lr_fraction + (1 - c.min_lr_fraction) * cos))


def _training_data(config: FlowTrainConfig, data: PairArrays | None, progress: bool) -> PairArrays:
    """``data``, or the simulator cache of ``config`` (rendered first where it is short)."""
    if data is not None:
        return data
    cache = Path(config.cache_dir)
    build_cache(
        cache, config.n_pairs, seed_base=TRAIN_SEED_BASE, config=SimPairConfig(), progress=progress
    )
    return load_cache(cache, limit=config.n_pairs)


def _budget_bar(budget_s: float, elapsed: float, desc: str, progress: bool) -> Any:
    """A tqdm bar over the seconds of a time budget, starting at ``elapsed``."""
    from tqdm import tqdm

    return tqdm(
        total=int(budget_s),
        initial=int(min(elapsed, budget_s)),
        unit="s",
        desc=desc,
        disable=not progress,
        mininterval=2.0,
    )


def _machine() -> str:
    return f"{platform.machine()} CPU, {os.cpu_count()} cores"


def _save_checkpoint(
    path: Path,
    net: Any,
    opt: Any,
    step: int,
    elapsed_s: float,
    rng: np.random.Generator,
    **extra: Any,
) -> None:
    """A training stage's state (network, optimizer, step, time spent, numpy RNG, and
    ``extra``) to ``path`` through a temporary file: a stop mid-write keeps the last."""
    import torch

    state = {
        "model": net.state_dict(),
        "optimizer": opt.state_dict(),
        "step": step,
        "elapsed_s": elapsed_s,
        "rng": rng.bit_generator.state,
        **extra,
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def train_flow(
    out: str | Path,
    minutes: float,
    *,
    config: FlowTrainConfig = FlowTrainConfig(),
    network: PWCConfig | RefineConfig | None = None,
    resume: bool = True,
    progress: bool = True,
    seed: int | np.random.Generator | None = 0,
    data: PairArrays | None = None,
) -> Path:
    """Train the PWC-Net for ``minutes`` of wall-clock time in total and write ``out``.

    Parameters
    ----------
    out : the weights file to write (``.pt``); the checkpoint is ``<out>.ckpt``.
    minutes : total training budget, minutes of wall-clock time, across resumptions.
    config : data, augmentation and optimiser settings.
    network : the architecture (must match a checkpoint that is resumed); None is
        ``PWCConfig()``.
    resume : continue from ``<out>.ckpt`` if it exists (else start afresh).
    progress : show a tqdm bar (elapsed seconds of the budget, loss, end-point error).
    seed : the batch sampler's and initial weights' randomness (a resumed run restores
        the checkpoint's sampler state instead).
    data : pairs to train on instead of the simulator cache (e.g. in tests).

    Returns
    -------
    ``out``.
    """
    import torch

    if not minutes > 0:
        raise ValueError(f"minutes must be > 0, got {minutes}")
    network = PWCConfig() if network is None else network
    trainer = _trainer(network)
    out = Path(out)
    if out.parent and not out.parent.exists():
        raise ValueError(f"the folder of the weights file {out} does not exist")
    torch.set_num_threads(config.threads)
    budget_s = 60.0 * float(minutes)
    data = _training_data(config, data, progress)
    rng = np.random.default_rng(seed)
    torch_seed = int(rng.integers(2**31))
    net = trainer.build(torch_seed)
    opt = torch.optim.Adam(
        net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    step, elapsed, samples = 0, 0.0, 0
    history: list[dict[str, float]] = []
    ckpt = checkpoint_path(out)
    if resume and ckpt.exists():
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
        if state["network"] != network.to_dict():
            raise ValueError(
                f"checkpoint {ckpt} was trained with network {state['network']}, not "
                f"{network.to_dict()}; delete it or pass the same network"
            )
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        step, elapsed, samples = state["step"], state["elapsed_s"], state["samples"]
        history = state["history"]
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])

    def meta() -> dict[str, Any]:
        return {
            "trained_by": "nudgeseg train-flow",
            "model": trainer.kind,
            "hidden_weight": config.hidden_weight,
            "steps": step,
            "samples": samples,
            "minutes": elapsed / 60.0,
            "budget_minutes": float(minutes),
            "batch_size": config.batch_size,
            "crop": list(config.crop),
            "pairs": len(data),
            "train_seed_base": TRAIN_SEED_BASE,
            "flying_fraction": config.flying_fraction,
            "l1_fraction": config.l1_fraction,
            "learning_rate": config.learning_rate,
            "machine": _machine(),
            "threads": config.threads,
            "torch": str(torch.__version__),
            "final_loss": history[-1]["loss"] if history else None,
            "final_epe": history[-1]["epe"] if history else None,
        }

    def save() -> None:
        _save_checkpoint(
            ckpt,
            net,
            opt,
            step,
            elapsed,
            rng,
            samples=samples,
            history=history,
            torch_rng=torch.get_rng_state(),
            network=network.to_dict(),
            config=dataclasses.asdict(config),
        )
        trainer.save(out, net, meta())

    net.train()
    bar = _budget_bar(budget_s, elapsed, "train-flow", progress)
    last_save = time.perf_counter()
    run_loss, run_epe = 0.0, 0.0
    while elapsed < budget_s:
        t0 = time.perf_counter()
        batch = make_batch(data, rng, config)
        frac = elapsed / budget_s
        for g in opt.param_groups:
            g["lr"] = _lr(step, frac, config)
        loss, epe = trainer.loss(net, batch, frac < config.l1_fraction)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
        opt.step()
        step += 1
        samples += config.batch_size
        dt = time.perf_counter() - t0
        elapsed += dt
        lv = float(loss.detach())
        run_loss = 0.98 * run_loss + 0.02 * lv if step > 1 else lv
        run_epe = 0.98 * run_epe + 0.02 * epe if step > 1 else epe
        if step % 25 == 0:
            history.append({"step": step, "elapsed_s": elapsed, "loss": run_loss, "epe": run_epe})
        bar.update(int(min(elapsed, budget_s)) - bar.n)
        bar.set_postfix(step=step, loss=f"{run_loss:.3f}", epe=f"{run_epe:.2f}", refresh=False)
        if time.perf_counter() - last_save > config.checkpoint_every_s:
            save()
            last_save = time.perf_counter()
    bar.close()
    save()
    return out


# ------------------------------------------------------- the full-resolution rho stage


def rho_head_batch(net: Any, batch: Batch, network: RefineConfig) -> tuple[Any, ...]:
    """The inputs of the rho head's loss for a batch: (the network's stride-2 output,
    the DIS flow at stride 2, the network inputs, the target flow, the loss weight),
    with no gradient through the network."""
    import torch

    x, half = refine_batch_inputs(batch, network)
    with torch.no_grad():
        out = net(x, half)
    target = torch.from_numpy(batch.flow).permute(0, 3, 1, 2).contiguous()
    weight = torch.from_numpy(batch.weight)[:, None]
    return out, half, x, target, weight


def _with_rho_head(weights: str | Path, seed: int) -> tuple[Any, dict[str, Any]]:
    """The learned flow of ``weights`` with a fresh rho head (``full_rho``), every
    weight but the head's frozen, in eval mode; and the file's meta."""
    from nudgeseg.perception.refine import load_refine_weights

    first, first_meta = load_refine_weights(weights)
    first_config = getattr(first, "config", None)
    assert isinstance(first_config, RefineConfig)
    net: Any = build_refine_network(dataclasses.replace(first_config, full_rho=True), seed=seed)
    state = {k: v for k, v in first.state_dict().items() if not k.startswith("rho_head.")}
    missing, unexpected = net.load_state_dict(state, strict=False)
    if unexpected or any(not k.startswith("rho_head.") for k in missing):
        raise ValueError(f"{weights} does not fit the learned flow: {missing} {unexpected}")
    for name, p in net.named_parameters():
        p.requires_grad_(name.startswith("rho_head."))
    net.eval()  # no batch statistics anywhere; the frozen part stays as trained
    return net, first_meta


def train_rho_head(
    weights: str | Path,
    out: str | Path,
    minutes: float,
    *,
    config: FlowTrainConfig | None = None,
    resume: bool = True,
    progress: bool = True,
    seed: int = 0,
    data: PairArrays | None = None,
    learning_rate: float = 3e-3,
) -> Path:
    """Second stage of the learned flow's recipe: train its full-resolution rho head.

    Loads the learned-flow ``weights`` (a file of the first stage, :func:`train_flow`),
    adds the head of the full-resolution rho of ``RefineConfig.full_rho``
    (:meth:`~nudgeseg.perception.refine_net.RefineNet.full_rho`) and trains it alone,
    every other weight frozen, for ``minutes`` of wall-clock time
    with Eq. (7) on the network's (detached) refined flow: visible and hidden pixels
    alike (``config.hidden_weight``), as rho was trained. Adam, ``learning_rate`` on a
    cosine over the time budget. Checkpoints to ``<out>.ckpt`` every
    ``config.checkpoint_every_s`` and resumes from it; ``out`` is rewritten at every
    checkpoint. Returns ``out``.
    """
    import torch

    if not minutes > 0:
        raise ValueError(f"minutes must be > 0, got {minutes}")
    base_cfg, _ = recipe("learned")
    config = base_cfg if config is None else config
    net, first_meta = _with_rho_head(weights, seed)
    network = net.config
    head = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.Adam(head, lr=learning_rate)
    torch.set_num_threads(config.threads)
    out = Path(out)
    if out.parent and not out.parent.exists():
        raise ValueError(f"the folder of the weights file {out} does not exist")
    data = _training_data(config, data, progress)
    # the rho stage's schedule: train_flow's cosine over the time budget, no warm-up
    schedule = dataclasses.replace(config, learning_rate=learning_rate, warmup_steps=0)
    rng = np.random.default_rng(seed)
    budget_s = 60.0 * float(minutes)
    step, elapsed = 0, 0.0
    ckpt = checkpoint_path(out)
    if resume and ckpt.exists():
        st = torch.load(ckpt, map_location="cpu", weights_only=False)
        net.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        step, elapsed = st["step"], st["elapsed_s"]
        rng.bit_generator.state = st["rng"]
    run_loss = 0.0

    def save() -> None:
        _save_checkpoint(ckpt, net, opt, step, elapsed, rng)
        meta = dict(first_meta)
        meta.update(
            {
                "rho_stage_steps": step,
                "rho_stage_minutes": elapsed / 60.0,
                "rho_stage_budget_minutes": float(minutes),
                "rho_stage_samples": step * config.batch_size,
                "rho_stage_learning_rate": learning_rate,
                "rho_stage_final_loss": run_loss,
                "rho_stage_machine": _machine(),
            }
        )
        save_refine_weights(out, net, meta=meta)

    bar = _budget_bar(budget_s, elapsed, "train-flow rho", progress)
    last_save = time.perf_counter()
    while elapsed < budget_s:
        t0 = time.perf_counter()
        batch = make_batch(data, rng, config)
        for g in opt.param_groups:
            g["lr"] = _lr(step, elapsed / budget_s, schedule)
        stride2, half, x, target, weight = rho_head_batch(net, batch, network)
        rho = net.full_rho(stride2, half, x)
        loss = refine_loss(net.full(stride2)[0], rho, target, weight, network)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        elapsed += time.perf_counter() - t0
        lv = float(loss.detach())
        run_loss = 0.98 * run_loss + 0.02 * lv if step > 1 else lv
        bar.update(int(min(elapsed, budget_s)) - bar.n)
        bar.set_postfix(step=step, loss=f"{run_loss:.4f}", refresh=False)
        if time.perf_counter() - last_save > config.checkpoint_every_s:
            save()
            last_save = time.perf_counter()
    bar.close()
    save()
    return out
