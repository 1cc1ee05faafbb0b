"""Image pairs with exact ground-truth flow, made by the simulator, for PWC-Net (Sec. II-D).

The paper trains its PWC-Net on FlyingChairs/FlyingThings ("ChairThingsMix"), which is
not available here, so the network is trained on pairs this module renders:

- *camera* pairs: the camera of a settled pile moves by a random translation and
  rotation (flow from parallax, as in the active step of Sec. II-A);
- *nudge* pairs: the tool pushes an object of the pile (flow of rigid bodies against a
  static table, as in the interactive steps of Sec. II-B);
- *flying* pairs (FlyingChairs-style): patches cut from rendered frames fly over a
  rendered background, each under its own random affine motion (:func:`flying_pair`).

Scenes are randomised: object set (every procedural set; the YCB scans are kept out so
that they measure generalisation), object count, table texture (wood of a random seed,
or a stone or moss texture), key-light strength, direction and ambient level, camera
tilt, azimuth and distance, image size, sensor noise and motion blur. Photometric
changes applied identically to both frames (gain, offset, gamma) are left to training
augmentation.

Seeds: training scenes use seeds from :data:`TRAIN_SEED_BASE`, held-out scenes from
:data:`HELDOUT_SEED_BASE`; every random choice of a scene (pile, textures, camera,
motions) derives from its seed, so the two sets share no scene, texture or motion.

Conventions: images are ``(H, W)`` uint8 grey levels; flow is ``(H, W, 2)`` float32,
``(dx, dy)`` pixels from ``image0`` to ``image1``: the true motion of the surface seen at
each pixel, also where that surface is hidden in ``image1`` or leaves it (``valid``
False there; what the simulator's ground truth defines, see
:func:`nudgeseg.sim.groundtruth.ground_truth_flow`). Training and the benchmark use
only ``valid`` pixels.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "TRAIN_SEED_BASE",
    "HELDOUT_SEED_BASE",
    "TRAIN_OBJECT_SETS",
    "FlowPair",
    "SimPairConfig",
    "PairArrays",
    "scene_pairs",
    "flying_pair",
    "build_cache",
    "load_cache",
]

TRAIN_SEED_BASE = 0
"""First scene seed of the training pairs (scenes ``0, 1, 2, ...``)."""
HELDOUT_SEED_BASE = 1_000_000
"""First scene seed of the held-out pairs; training never reaches it."""
TRAIN_OBJECT_SETS: tuple[str, ...] = ("rocks", "grassmoss")
"""The procedural object sets; the YCB sets stay out of training."""

KIND_CODES = {"camera": 0, "nudge": 1, "flying": 2}
"""How :attr:`FlowPair.kind` is stored in a cache."""

Seed = int | np.random.Generator | None


@dataclass(frozen=True)
class FlowPair:
    """Two frames and the exact flow between them."""

    image0: NDArray[np.uint8]  # (H, W) reference frame i, grey levels
    image1: NDArray[np.uint8]  # (H, W) moving frame j, grey levels
    flow: NDArray[np.float32]  # (H, W, 2) (dx, dy) px from image0 to image1
    valid: NDArray[np.bool_]  # (H, W) pixels of image0 visible at their landing point in image1
    kind: str  # "camera", "nudge" or "flying"


@dataclass(frozen=True)
class SimPairConfig:
    """How simulator scenes and their image pairs are randomised."""

    object_sets: tuple[str, ...] = TRAIN_OBJECT_SETS  # object sets drawn from, uniformly
    render_sizes: tuple[tuple[int, int], ...] = ((320, 240), (480, 360), (640, 480))  # (W, H)
    crop_size: tuple[int, int] | None = (320, 240)  # (W, H) random crop kept; None = whole
    pairs_per_scene: int = 8  # camera moves and nudges per scene, each gives one pair
    count_range: tuple[int, int] = (1, 8)  # objects per scene, inclusive
    tilt_deg_range: tuple[float, float] = (5.0, 60.0)  # camera tilt from vertical, degrees
    distance_scale_range: tuple[float, float] = (0.7, 1.6)  # x the set's camera distance
    flow_px_range: tuple[float, float] = (0.5, 90.0)  # camera flow size, px (log-uniform)
    max_rotation_share: float = 0.5  # up to this share of the camera flow is from rotation
    nudge_probability: float = 0.35  # chance that a step is a nudge, not a camera move
    nudge_distance_m_range: tuple[float, float] = (0.01, 0.05)  # push length, metres
    quadrotor_probability: float = 0.3  # chance of a hovering (drifting) camera
    noise_std_range: tuple[float, float] = (0.0, 3.0)  # sensor noise std, grey levels
    blur_probability: float = 0.2  # chance of horizontal motion blur
    blur_px_range: tuple[float, float] = (1.0, 3.0)  # its length, pixels
    retexture_probability: float = 0.5  # chance the table gets a stone or moss texture
    light_diffuse_range: tuple[float, float] = (0.35, 1.0)  # key-light diffuse level
    ambient_range: tuple[float, float] = (0.15, 0.6)  # ambient (head-light) level

    def __post_init__(self) -> None:
        if not self.object_sets:
            raise ValueError("object_sets must name at least one object set")
        if self.pairs_per_scene < 1:
            raise ValueError(f"pairs_per_scene must be >= 1, got {self.pairs_per_scene}")
        for name in (
            "nudge_probability",
            "quadrotor_probability",
            "blur_probability",
            "retexture_probability",
            "max_rotation_share",
        ):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if self.crop_size is not None:
            cw, ch = self.crop_size
            for w, h in self.render_sizes:
                if cw > w or ch > h:
                    raise ValueError(f"crop_size {self.crop_size} exceeds render size {(w, h)}")
        lo, hi = self.flow_px_range
        if not 0 < lo <= hi:
            raise ValueError(f"flow_px_range must be 0 < lo <= hi, got {self.flow_px_range}")


# ----------------------------------------------------------------------------- simulator


def _randomise_appearance(
    world: object, rng: np.random.Generator, seed: int, p: SimPairConfig
) -> None:
    """Random light and (sometimes) a stone or moss table top, before the first render.

    The renderer uploads textures when it is created (at the first frame), so the table
    texture is replaced in ``model.tex_data`` before that.
    """
    from nudgeseg.sim import procedural

    model = world.model  # type: ignore[attr-defined]
    light = model.light("key")
    light.diffuse[:] = rng.uniform(*p.light_diffuse_range)
    az = rng.uniform(0, 2 * np.pi)
    el = np.deg2rad(rng.uniform(45.0, 85.0))
    direction = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    light.dir[:] = direction
    light.pos[:] = -1.2 * direction
    model.vis.headlight.ambient[:] = rng.uniform(*p.ambient_range)
    if rng.random() < p.retexture_probability:
        tex = model.texture("table_tex")
        w, h = int(tex.width[0]), int(tex.height[0])
        trng = np.random.default_rng([seed, 17])
        maker = procedural.stone_texture if rng.random() < 0.6 else procedural.moss_texture
        img = maker(trng, size=w)
        if img.shape[:2] != (h, w):
            img = np.asarray(cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA), np.uint8)
        adr = int(tex.adr[0])
        model.tex_data[adr : adr + img.size] = img.ravel()


def _crop(
    rng: np.random.Generator, shape: tuple[int, int], size: tuple[int, int] | None
) -> tuple[slice, slice]:
    h, w = shape
    if size is None:
        return slice(0, h), slice(0, w)
    cw, ch = size
    y = int(rng.integers(0, h - ch + 1))
    x = int(rng.integers(0, w - cw + 1))
    return slice(y, y + ch), slice(x, x + cw)


def _rotation_angle(r: NDArray[np.float64]) -> float:
    return float(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))


def scene_pairs(scene_seed: int, *, config: SimPairConfig = SimPairConfig()) -> Iterator[FlowPair]:
    """Build one random scene and yield its image pairs with exact flow.

    Parameters
    ----------
    scene_seed : fixes everything about the scene and its pairs.
    config : how scenes and motions are randomised.

    Yields
    ------
    :class:`FlowPair` of ``config.crop_size`` (or the render size), up to
    ``config.pairs_per_scene`` of them: consecutive frames of a sequence of random
    camera moves and nudges. A scene the simulator cannot settle yields nothing.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    from nudgeseg.geometry import rotation_about
    from nudgeseg.robot.sim_robot import SimRobot
    from nudgeseg.sim.objects import OBJECT_SETS
    from nudgeseg.sim.scene import make_world
    from nudgeseg.sim.world import CameraConfig, SceneFault, WorldConfig

    p = config
    rng = np.random.default_rng([scene_seed, 0x5EED])
    objects = p.object_sets[int(rng.integers(len(p.object_sets)))]
    w, h = p.render_sizes[int(rng.integers(len(p.render_sizes)))]
    distance = OBJECT_SETS[objects].camera_distance_m * rng.uniform(*p.distance_scale_range)
    cam = CameraConfig(
        width=w,
        height=h,
        distance_m=float(distance),
        tilt_deg=float(rng.uniform(*p.tilt_deg_range)),
        azimuth_deg=float(rng.uniform(-180.0, 180.0)),
        noise_std=float(rng.uniform(*p.noise_std_range)),
        blur_px=float(rng.uniform(*p.blur_px_range)) if rng.random() < p.blur_probability else 0.0,
    )
    count = int(rng.integers(p.count_range[0], p.count_range[1] + 1))
    wcfg = WorldConfig(camera=cam, table_texture_seed=int(scene_seed))
    try:
        world, _ = make_world(objects, int(scene_seed), count=count, config=wcfg)
    except SceneFault:
        return
    try:
        _randomise_appearance(world, rng, int(scene_seed), p)
        body = "quadrotor" if rng.random() < p.quadrotor_probability else "arm"
        robot = SimRobot(world, body, seed=rng)
        f_px = cam.intrinsics.fx
        prev = robot.observe()
        offset = np.zeros(3)  # camera position relative to the viewing pose, m (approx.)
        rot = np.eye(3)  # camera rotation relative to the viewing pose
        for _ in range(p.pairs_per_scene):
            new = None
            if rng.random() < p.nudge_probability:
                labels = robot.oracle.labels(prev.index)
                vs, us = np.nonzero(labels > 0)
                if us.size:
                    k = int(rng.integers(us.size))
                    ang = rng.uniform(0, 2 * np.pi)
                    try:
                        rep = robot.nudge(
                            np.array([us[k], vs[k]], dtype=np.float64),
                            np.array([np.cos(ang), np.sin(ang)]),
                            float(rng.uniform(*p.nudge_distance_m_range)),
                        )
                        new, kind = rep.frame, "nudge"
                    except (ValueError, SceneFault):
                        new = None
            if new is None:
                lo, hi = np.log(p.flow_px_range[0]), np.log(p.flow_px_range[1])
                mag = float(np.exp(rng.uniform(lo, hi)))
                share = rng.uniform(0.0, p.max_rotation_share)
                d = rng.normal(size=3) * np.array([1.0, 1.0, 0.5])
                t = d / np.linalg.norm(d) * (1.0 - share) * mag * distance / f_px
                if np.linalg.norm(offset + rot @ t) > 0.35 * distance:
                    t = -t
                axis = rng.normal(size=3)
                r = rotation_about(axis, share * mag / f_px)
                if _rotation_angle(rot @ r) > np.deg2rad(8.0):
                    r = r.T
                try:
                    new, kind = robot.move_camera(t, r), "camera"
                except ValueError:
                    continue
                offset = offset + rot @ t
                rot = rot @ r
            flow, valid = robot.oracle.flow(prev.index, new.index)
            ys, xs = _crop(rng, (h, w), p.crop_size)
            yield FlowPair(
                image0=np.ascontiguousarray(prev.image[ys, xs]),
                image1=np.ascontiguousarray(new.image[ys, xs]),
                flow=np.ascontiguousarray(flow[ys, xs], dtype=np.float32),
                valid=np.ascontiguousarray(valid[ys, xs]),
                kind=kind,
            )
            prev = new
    finally:
        world.close()


# ----------------------------------------------------------------------------- flying patches


def _affine(
    rng: np.random.Generator,
    centre: tuple[float, float],
    *,
    max_rot_deg: float,
    scale_range: tuple[float, float],
    max_shift_px: float,
) -> NDArray[np.float64]:
    """A random forward affine map ``(2, 3)`` about ``centre``: x' = A x + b."""
    a = np.deg2rad(rng.uniform(-max_rot_deg, max_rot_deg))
    s = rng.uniform(*scale_range)
    m = np.array(
        cv2.getRotationMatrix2D((float(centre[0]), float(centre[1])), np.rad2deg(a), s),
        dtype=np.float64,
    )
    m[:, 2] += rng.uniform(-max_shift_px, max_shift_px, 2)
    return m


def _random_shape(rng: np.random.Generator, shape: tuple[int, int]) -> NDArray[np.uint8]:
    """A random ellipse or star-shaped polygon mask (0/1 uint8) inside an image."""
    h, w = shape
    mask = np.zeros((h, w), np.uint8)
    c = (float(rng.uniform(0.1, 0.9) * w), float(rng.uniform(0.1, 0.9) * h))
    r = float(rng.uniform(0.06, 0.3) * min(h, w))
    if rng.random() < 0.4:
        axes = (max(2, int(r)), max(2, int(r * rng.uniform(0.4, 1.0))))
        cv2.ellipse(mask, (int(c[0]), int(c[1])), axes, rng.uniform(0, 180), 0, 360, 1, -1)
    else:
        n = int(rng.integers(5, 12))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = r * rng.uniform(0.4, 1.0, n)
        pts = np.stack([c[0] + rad * np.cos(ang), c[1] + rad * np.sin(ang)], 1)
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 1)
    return mask


def flying_pair(
    textures: Sequence[NDArray[np.uint8]],
    *,
    size: tuple[int, int] = (320, 240),
    n_objects: tuple[int, int] = (1, 5),
    max_shift_px: float = 40.0,
    seed: Seed = None,
) -> FlowPair:
    """A FlyingChairs-style pair: textured patches under random affine motions.

    A background cut from one texture moves by a small random affine map; 1 to 5
    patches (random ellipses and polygons filled with other textures) each move by
    their own larger affine map, drawn in random depth order. The flow of every pixel
    of ``image0`` is that of the top layer there; it is valid where the same layer is on
    top at the landing point in ``image1`` (inside it).

    Parameters
    ----------
    textures : grey (h, w) uint8 images at least ``size`` large (e.g. rendered frames).
    size : (W, H) of the pair, pixels.
    n_objects : inclusive range of the number of flying patches.
    max_shift_px : largest translation of a patch, pixels (the background's is half).
    seed : source of randomness.

    Returns
    -------
    :class:`FlowPair` of kind ``"flying"``.
    """
    rng = np.random.default_rng(seed)
    if not textures:
        raise ValueError("textures must hold at least one image")
    w, h = size
    for k, t in enumerate(textures):
        if t.ndim != 2 or t.shape[0] < h or t.shape[1] < w:
            raise ValueError(f"textures[{k}] of shape {t.shape} is smaller than size {(h, w)}")

    def cut() -> NDArray[np.uint8]:
        src = textures[int(rng.integers(len(textures)))]
        s = rng.uniform(1.0, 1.6)
        big = cv2.resize(src, None, fx=s, fy=s, interpolation=cv2.INTER_LINEAR)
        if rng.random() < 0.5:
            big = big[:, ::-1]
        y = int(rng.integers(0, big.shape[0] - h + 1))
        x = int(rng.integers(0, big.shape[1] - w + 1))
        return np.ascontiguousarray(big[y : y + h, x : x + w])

    centre = (w / 2.0, h / 2.0)
    m_bg = _affine(
        rng, centre, max_rot_deg=4.0, scale_range=(0.94, 1.06), max_shift_px=max_shift_px / 2
    )
    img0 = cut()
    img1 = cv2.warpAffine(img0, m_bg, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    layer0 = np.zeros((h, w), np.int32)
    layer1 = np.zeros((h, w), np.int32)
    motions = [m_bg]
    for k in range(1, int(rng.integers(n_objects[0], n_objects[1] + 1)) + 1):
        tex = cut()
        mask = _random_shape(rng, (h, w))
        ys, xs = np.nonzero(mask)
        c = (float(xs.mean()), float(ys.mean())) if xs.size else centre
        m = _affine(rng, c, max_rot_deg=20.0, scale_range=(0.85, 1.15), max_shift_px=max_shift_px)
        tex1 = cv2.warpAffine(tex, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        mask1 = cv2.warpAffine(mask, m, (w, h), flags=cv2.INTER_NEAREST)
        on0, on1 = mask > 0, mask1 > 0
        img0 = np.where(on0, tex, img0)
        img1 = np.where(on1, tex1, img1)
        layer0[on0] = k
        layer1[on1] = k
        motions.append(m)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    ms = np.stack(motions)[layer0]  # (H, W, 2, 3)
    x1 = ms[..., 0, 0] * xx + ms[..., 0, 1] * yy + ms[..., 0, 2]
    y1 = ms[..., 1, 0] * xx + ms[..., 1, 1] * yy + ms[..., 1, 2]
    flow = np.stack([x1 - xx, y1 - yy], -1).astype(np.float32)
    xi, yi = np.rint(x1), np.rint(y1)
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    xi = np.where(inside, xi, 0).astype(np.int64)
    yi = np.where(inside, yi, 0).astype(np.int64)
    valid = inside & (layer1[yi, xi] == layer0)
    return FlowPair(
        image0=img0.astype(np.uint8),
        image1=img1.astype(np.uint8),
        flow=flow,
        valid=valid,
        kind="flying",
    )


# ----------------------------------------------------------------------------- cache


@dataclass(frozen=True)
class PairArrays:
    """Many pairs of one size stacked into arrays (a loaded cache)."""

    image0: NDArray[np.uint8]  # (N, H, W) reference frames
    image1: NDArray[np.uint8]  # (N, H, W) moving frames
    flow: NDArray[np.float16]  # (N, H, W, 2) (dx, dy) px
    valid: NDArray[np.bool_]  # (N, H, W)
    kind: NDArray[np.uint8]  # (N,) codes of :data:`KIND_CODES`
    scene_seed: NDArray[np.int64]  # (N,) the scene each pair came from

    def __len__(self) -> int:
        return int(self.image0.shape[0])

    def pair(self, index: int) -> FlowPair:
        """Pair ``index`` as a :class:`FlowPair` (flow in float32)."""
        names = {v: k for k, v in KIND_CODES.items()}
        return FlowPair(
            self.image0[index],
            self.image1[index],
            self.flow[index].astype(np.float32),
            self.valid[index],
            names[int(self.kind[index])],
        )


def _stack(pairs: Sequence[FlowPair], seeds: Sequence[int]) -> dict[str, NDArray[np.generic]]:
    return {
        "image0": np.stack([q.image0 for q in pairs]),
        "image1": np.stack([q.image1 for q in pairs]),
        "flow": np.stack([q.flow for q in pairs]).astype(np.float16),
        "valid": np.stack([q.valid for q in pairs]),
        "kind": np.array([KIND_CODES[q.kind] for q in pairs], np.uint8),
        "scene_seed": np.asarray(seeds, np.int64),
    }


def build_cache(
    directory: str | Path,
    n_pairs: int,
    *,
    seed_base: int = TRAIN_SEED_BASE,
    config: SimPairConfig = SimPairConfig(),
    progress: bool = True,
) -> Path:
    """Render scenes ``seed_base, seed_base + 1, ...`` until ``n_pairs`` pairs are cached.

    One ``scene_<seed>.npz`` shard per scene, written atomically, so an interrupted run
    resumes where it stopped (existing shards are kept). Flow is stored as float16
    (0.03 px resolution at 64 px), which is below the rendering's own accuracy.

    Returns
    -------
    ``directory``.
    """
    if n_pairs < 1:
        raise ValueError(f"n_pairs must be >= 1, got {n_pairs}")
    from tqdm import tqdm

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    have = 0
    seed = seed_base
    bar = tqdm(total=n_pairs, desc="sim pairs", unit="pair", disable=not progress)
    while have < n_pairs:
        shard = out / f"scene_{seed:07d}.npz"
        if shard.exists():
            with np.load(shard) as z:
                n = int(z["kind"].shape[0])
        else:
            pairs = list(scene_pairs(seed, config=config))
            n = len(pairs)
            tmp = shard.with_name(shard.name + ".tmp.npz")
            if n:
                np.savez(tmp, **_stack(pairs, [seed] * n))  # type: ignore[arg-type]
            else:  # an unusable scene: an empty shard records that it was tried
                np.savez(tmp, kind=np.zeros(0, np.uint8))
            os.replace(tmp, shard)
        have += n
        bar.update(min(n, n_pairs - bar.n))
        seed += 1
    bar.close()
    return out


def load_cache(directory: str | Path, *, limit: int | None = None) -> PairArrays:
    """Load the shards of :func:`build_cache` (in seed order) into one :class:`PairArrays`.

    Raises
    ------
    ValueError
        If ``directory`` holds no pairs, or shards of different image sizes.
    """
    d = Path(directory)
    shards = sorted(d.glob("scene_*.npz")) if d.is_dir() else []
    parts: dict[str, list[NDArray[np.generic]]] = {
        f.name: [] for f in dataclasses.fields(PairArrays)
    }
    total = 0
    for s in shards:
        with np.load(s) as z:
            if z["kind"].shape[0] == 0:
                continue
            for k in parts:
                parts[k].append(z[k])
            total += int(z["kind"].shape[0])
        if limit is not None and total >= limit:
            break
    if total == 0:
        raise ValueError(f"no cached flow pairs in {d}: build it with build_cache first")
    sizes = {a.shape[1:3] for a in parts["image0"]}
    if len(sizes) > 1:
        raise ValueError(f"cache {d} mixes image sizes {sorted(sizes)}")
    arrays = {k: np.concatenate(v)[:limit] for k, v in parts.items()}
    return PairArrays(**arrays)  # type: ignore[arg-type]
