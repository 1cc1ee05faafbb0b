"""Simulator flow pairs, FlyingChairs-style pairs, the pair cache, the training loop and
the ``train-flow`` / ``flow`` sub-commands."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="training the PWC-Net needs torch==2.13.0")

from nudgeseg import io  # noqa: E402
from nudgeseg.perception.flow import warp_by_flow  # noqa: E402
from nudgeseg.perception.pwc import PWCConfig, load_weights  # noqa: E402
from nudgeseg.perception.refine import (  # noqa: E402
    RefineConfig,
    build_refine_network,
    load_refine_weights,
)
from nudgeseg.train import cli_flow  # noqa: E402
from nudgeseg.train.flow_data import (  # noqa: E402
    HELDOUT_SEED_BASE,
    TRAIN_OBJECT_SETS,
    PairArrays,
    SimPairConfig,
    build_cache,
    flying_pair,
    load_cache,
    scene_pairs,
)
from nudgeseg.train.train_flow import (  # noqa: E402
    FlowTrainConfig,
    checkpoint_path,
    make_batch,
    recipe,
    train_flow,
    train_rho_head,
)

torch.set_num_threads(1)

SMALL = SimPairConfig(
    render_sizes=((160, 120),),
    crop_size=(128, 96),
    pairs_per_scene=3,
    count_range=(3, 4),
    noise_std_range=(0.0, 0.0),
    blur_probability=0.0,
    nudge_probability=0.5,
)
TINY = PWCConfig(
    pyramid_channels=(8, 8, 8, 8),
    search_range=2,
    estimator_channels=(8,),
    context_channels=(8,),
    context_dilations=(1,),
    alpha=(1.0, 0.5, 0.25),
)


def photometric_residual(
    pair_a: np.ndarray, pair_b: np.ndarray, flow: np.ndarray, valid: np.ndarray
) -> tuple[float, float]:
    """Mean |I_b(x + f) - I_a(x)| over valid pixels with the flow, and without it."""
    warped = warp_by_flow(pair_b, flow).astype(np.float64)
    a = pair_a.astype(np.float64)
    return (
        float(np.abs(warped - a)[valid].mean()),
        float(np.abs(pair_b.astype(np.float64) - a)[valid].mean()),
    )


@pytest.fixture(scope="module")
def scene7() -> list:
    return list(scene_pairs(7, config=SMALL))


def test_scene_pairs_have_declared_shapes_and_exact_flow(scene7: list) -> None:
    assert 1 <= len(scene7) <= SMALL.pairs_per_scene
    for p in scene7:
        assert p.image0.shape == p.image1.shape == (96, 128) and p.image0.dtype == np.uint8
        assert p.flow.shape == (96, 128, 2) and p.flow.dtype == np.float32
        assert p.valid.shape == (96, 128) and p.valid.dtype == np.bool_
        assert np.all(np.isfinite(p.flow)) and p.valid.mean() > 0.5
        assert p.kind in ("camera", "nudge")
    moving = [p for p in scene7 if np.abs(p.flow[p.valid]).max() > 2.0]
    assert moving, "no pair of the scene moved by more than 2 px"
    for p in moving:
        with_flow, without = photometric_residual(p.image0, p.image1, p.flow, p.valid)
        assert with_flow < 0.6 * without, (p.kind, with_flow, without)


def test_scene_pairs_same_seed_same_pairs(scene7: list) -> None:
    again = list(scene_pairs(7, config=SMALL))
    assert len(again) == len(scene7)
    for p, q in zip(scene7, again, strict=True):
        assert np.array_equal(p.image0, q.image0) and np.array_equal(p.flow, q.flow)


def test_training_and_held_out_seeds_and_objects_are_disjoint() -> None:
    pairs_per_seed = SimPairConfig().pairs_per_scene
    assert FlowTrainConfig().n_pairs // pairs_per_seed * 10 < HELDOUT_SEED_BASE
    assert not any("ycb" in s for s in TRAIN_OBJECT_SETS)
    with pytest.raises(ValueError, match="crop_size"):
        SimPairConfig(render_sizes=((100, 80),), crop_size=(128, 96))


def test_flying_pair_flow_warps_and_is_deterministic() -> None:
    rng = np.random.default_rng(0)
    textures = [(rng.random((120, 160)) * 255).astype(np.uint8) for _ in range(3)]
    import cv2

    textures = [cv2.GaussianBlur(t, (0, 0), 1.5) for t in textures]
    p = flying_pair(textures, size=(128, 96), seed=4)
    q = flying_pair(textures, size=(128, 96), seed=4)
    assert np.array_equal(p.image1, q.image1) and np.array_equal(p.flow, q.flow)
    assert p.image0.shape == (96, 128) and p.flow.shape == (96, 128, 2) and p.kind == "flying"
    assert 0.3 < p.valid.mean() < 1.0
    with_flow, without = photometric_residual(p.image0, p.image1, p.flow, p.valid)
    assert with_flow < 0.5 * without
    with pytest.raises(ValueError, match="smaller than size"):
        flying_pair(textures, size=(200, 96))


def test_cache_round_trip_and_resume(tmp_path: Path, scene7: list) -> None:
    d = build_cache(tmp_path / "c", 2, seed_base=7, config=SMALL, progress=False)
    shards = sorted(d.glob("scene_*.npz"))
    assert shards[0].name == "scene_0000007.npz"
    data = load_cache(d)
    assert len(data) >= 2 and data.image0.shape[1:] == (96, 128)
    assert np.array_equal(data.image0[0], scene7[0].image0)
    assert np.allclose(data.pair(0).flow, scene7[0].flow, atol=0.05)  # float16 storage
    mtime = shards[0].stat().st_mtime_ns
    build_cache(d, 2, seed_base=7, config=SMALL, progress=False)  # resumes: nothing redone
    assert shards[0].stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match="no cached flow pairs"):
        load_cache(tmp_path / "empty")


def synthetic_arrays(n: int = 6, shape: tuple[int, int] = (96, 128)) -> PairArrays:
    """Textures translated by known integer shifts, as a cache would hold them."""
    import cv2

    rng = np.random.default_rng(1)
    a, b, f = [], [], []
    for _ in range(n):
        t = cv2.GaussianBlur((rng.random(shape) * 255).astype(np.uint8), (0, 0), 1.5)
        dx, dy = (int(v) for v in rng.integers(-4, 5, 2))
        a.append(t)
        b.append(np.roll(t, (dy, dx), axis=(0, 1)))
        f.append(np.broadcast_to(np.float32([dx, dy]), (*shape, 2)))
    valid = np.ones((n, *shape), bool)
    return PairArrays(
        np.stack(a),
        np.stack(b),
        np.stack(f).astype(np.float16),
        valid,
        np.zeros(n, np.uint8),
        np.arange(n, dtype=np.int64),
    )


def test_make_batch_augmentations_keep_flow_exact() -> None:
    data = synthetic_arrays()
    cfg = FlowTrainConfig(
        batch_size=6,
        crop=(64, 64),
        noise_std_max=0.0,
        blur_probability=0.0,
        flying_fraction=0.0,
        scale_probability=0.0,
        gamma_range=(1.0, 1.0),
        gain_range=(1.0, 1.0),
        offset_range=(0.0, 0.0),
    )
    b = make_batch(data, np.random.default_rng(2), cfg)
    assert b.image0.shape == (6, 64, 64) and b.flow.shape == (6, 64, 64, 2)
    for i in range(6):
        m = 6  # np.roll wraps around at the borders
        with_flow, without = photometric_residual(
            b.image0[i], b.image1[i], b.flow[i], np.pad(np.ones((64 - 2 * m,) * 2, bool), m)
        )
        assert with_flow < 1.0 and (without > 3.0 or np.abs(b.flow[i]).max() == 0)


@pytest.mark.slow
def test_train_flow_writes_loadable_weights_and_resumes(tmp_path: Path) -> None:
    data = synthetic_arrays()
    cfg = FlowTrainConfig(batch_size=2, crop=(64, 64), warmup_steps=1, checkpoint_every_s=1e9)
    out = tmp_path / "w.pt"
    train_flow(out, 0.02, config=cfg, network=TINY, data=data, progress=False)
    net, meta = load_weights(out)
    assert net.config == TINY and meta["steps"] >= 1 and meta["trained_by"] == "nudgeseg train-flow"
    assert checkpoint_path(out).is_file()
    train_flow(out, 0.04, config=cfg, network=TINY, data=data, progress=False)
    _, meta2 = load_weights(out)
    assert meta2["steps"] > meta["steps"] and meta2["minutes"] >= 0.04
    with pytest.raises(ValueError, match="checkpoint"):
        train_flow(out, 0.1, config=cfg, network=PWCConfig(), data=data, progress=False)


def test_make_batch_keeps_hidden_pixels_only_when_asked() -> None:
    data = synthetic_arrays()
    valid = data.valid.copy()
    valid[:, :, :20] = False  # "hidden": not visible at the landing point
    data = PairArrays(data.image0, data.image1, data.flow, valid, data.kind, data.scene_seed)
    base = FlowTrainConfig(batch_size=4, crop=(64, 64), flying_fraction=0.0, scale_probability=0)
    for hidden_weight in (0.0, 0.5):
        cfg = FlowTrainConfig(**{**base.__dict__, "hidden_weight": hidden_weight})
        b = make_batch(data, np.random.default_rng(3), cfg)
        hidden = b.valid == 0
        assert hidden.any() and (b.valid == 1).any()
        assert np.all(b.weight[~hidden] == 1.0) and np.all(b.weight[hidden] == hidden_weight)
        # the flow of hidden pixels is kept where they count, zeroed where they do not
        kept = np.abs(b.flow[hidden]).sum(-1) > 0
        assert kept.any() == (hidden_weight > 0) or np.abs(b.flow).max() == 0


# A learned flow small enough to train in seconds, and its training settings.
SMALL_LEARNED = RefineConfig(channels=(4, 4, 4))
LEARNED_CFG = FlowTrainConfig(
    batch_size=2, crop=(64, 64), warmup_steps=1, checkpoint_every_s=1e9, hidden_weight=1.0
)


@pytest.mark.slow
def test_rho_head_trains_alone_on_a_learned_flow_and_resumes(tmp_path: Path) -> None:
    data, small, cfg = synthetic_arrays(), SMALL_LEARNED, LEARNED_CFG
    first = tmp_path / "first.pt"
    train_flow(first, 0.01, config=cfg, network=small, data=data, progress=False)
    out = tmp_path / "rho.pt"
    train_rho_head(first, out, 0.02, config=cfg, data=data, progress=False)
    net0, meta0 = load_refine_weights(first)
    net, meta = load_refine_weights(out)
    assert net.config == RefineConfig(channels=(4, 4, 4), full_rho=True)
    assert meta["rho_stage_steps"] >= 1 and meta["steps"] == meta0["steps"]
    s0, s1 = net0.state_dict(), net.state_dict()
    # every weight of the first stage is kept as it was; the head has left its start
    assert all(torch.equal(s0[k], s1[k]) for k in s0)
    assert set(s1) - set(s0) == {k for k in s1 if k.startswith("rho_head.")}
    start = build_refine_network(net.config, seed=0).state_dict()
    assert any(not torch.equal(s1[k], start[k]) for k in s1 if k.startswith("rho_head."))
    train_rho_head(first, out, 0.04, config=cfg, data=data, progress=False)
    _, meta2 = load_refine_weights(out)
    assert meta2["rho_stage_steps"] > meta["rho_stage_steps"]
    assert meta2["rho_stage_minutes"] >= 0.04
    with pytest.raises(ValueError, match="minutes"):
        train_rho_head(first, out, 0.0, config=cfg, data=data, progress=False)


@pytest.mark.slow
def test_train_learned_flow_writes_loadable_weights_and_resumes(tmp_path: Path) -> None:
    data, small, cfg = synthetic_arrays(), SMALL_LEARNED, LEARNED_CFG
    out = tmp_path / "learned.pt"
    train_flow(out, 0.02, config=cfg, network=small, data=data, progress=False)
    net, meta = load_refine_weights(out)
    assert net.config == small and meta["steps"] >= 1 and meta["model"] == "learned"
    train_flow(out, 0.04, config=cfg, network=small, data=data, progress=False)
    _, meta2 = load_refine_weights(out)
    assert meta2["steps"] > meta["steps"] and meta2["minutes"] >= 0.04
    with pytest.raises(ValueError, match="checkpoint"):  # a PWC-Net cannot resume it
        train_flow(out, 0.1, config=cfg, network=TINY, data=data, progress=False)


def test_recipes_name_their_models() -> None:
    config, network = recipe("learned")
    assert isinstance(network, RefineConfig) and config.hidden_weight == 1.0
    assert isinstance(recipe("pwc")[1], PWCConfig)
    with pytest.raises(ValueError, match="'raft'"):
        recipe("raft")


# ----------------------------------------------------------------------------- CLI


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli_flow.add_parsers(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


def write_pair(tmp_path: Path, shape_b: tuple[int, int] = (60, 80)) -> tuple[Path, Path]:
    import cv2

    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur((rng.random((60, 80)) * 255).astype(np.uint8), (0, 0), 1.5)
    b = np.roll(a, (1, 2), axis=(0, 1))[: shape_b[0], : shape_b[1]]
    if b.shape != shape_b:
        b = np.zeros(shape_b, np.uint8)
    io.write_png(tmp_path / "a.png", a)
    io.write_png(tmp_path / "b.png", np.ascontiguousarray(b))
    return tmp_path / "a.png", tmp_path / "b.png"


@pytest.mark.parametrize("method", ["dis", "learned", "pwc"])
def test_flow_command_writes_flow_and_uncertainty(tmp_path: Path, method: str) -> None:
    a, b = write_pair(tmp_path)
    args = parse(["flow", str(a), str(b), "--method", method, "--out", str(tmp_path / "o")])
    assert args.func(args) == 0
    flow = np.load(tmp_path / "o" / "flow.npy")
    unc = np.load(tmp_path / "o" / "uncertainty.npy")
    assert flow.shape == (60, 80, 2) and flow.dtype == np.float32
    assert unc.shape == (60, 80) and unc.dtype == np.float32
    assert (tmp_path / "o" / "flow.png").is_file() and (
        tmp_path / "o" / "uncertainty.png"
    ).is_file()
    # the content moved by (dx, dy) = (2, 1)
    assert np.allclose(np.median(flow[10:-10, 10:-10].reshape(-1, 2), 0), [2, 1], atol=0.5)


def test_flow_command_bad_input_raises_value_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = write_pair(tmp_path)
    out = str(tmp_path / "o")
    # Methods and presets are the registries' keys; the parser names the bad value.
    assert cli_flow.FLOW_METHODS == ("dis", "learned", "learned-rho", "pwc")
    assert cli_flow.DIS_PRESETS == ("ultrafast", "fast", "medium")
    for option, bad in (("--method", "raft"), ("--preset", "slow")):
        with pytest.raises(SystemExit) as exit_info:
            parse(["flow", str(a), str(b), option, bad, "--out", out])
        assert exit_info.value.code == 2
        assert f"invalid choice: '{bad}'" in capsys.readouterr().err
    args = parse(["flow", str(a), str(b), "--out", out])
    args.method = "raft"  # called without the parser
    with pytest.raises(ValueError, match="'raft'"):
        args.func(args)
    args = parse(["flow", str(a), str(tmp_path / "nope.png"), "--out", out])
    with pytest.raises(ValueError, match="nope.png"):
        args.func(args)
    a2, b2 = write_pair(tmp_path, shape_b=(50, 80))
    args = parse(["flow", str(a2), str(b2), "--method", "dis", "--out", out])
    with pytest.raises(ValueError, match="same size"):
        args.func(args)
    args = parse(["flow", str(a), str(a), "--method", "dis", "--out", out])
    args.preset = "slow"
    with pytest.raises(ValueError, match="slow"):
        args.func(args)


def test_train_flow_command_parses() -> None:
    args = parse(["train-flow", "--out", "w.pt", "--minutes", "2.5"])
    assert args.minutes == 2.5 and args.func is cli_flow.cmd_train_flow and not args.no_resume
    assert args.model == "learned" and args.threads is None
    assert parse(["train-flow", "--out", "w.pt", "--minutes", "1", "--model", "pwc"]).model == "pwc"
    args.minutes = 0
    with pytest.raises(ValueError, match="--minutes"):
        args.func(args)
    args = parse(["train-flow", "--out", "w.pt", "--minutes", "1", "--rho-head-from", "x.pt"])
    assert args.rho_head_from == "x.pt"
    with pytest.raises(ValueError, match="x.pt is not a file"):
        args.func(args)
    args.model = "pwc"
    with pytest.raises(ValueError, match="--model learned"):
        args.func(args)
