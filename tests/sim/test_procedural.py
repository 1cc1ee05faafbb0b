"""Tests for procedural rock and moss meshes and their textures."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable

import cv2
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from nudgeseg.sim import procedural as P

MESHES: dict[str, Callable[..., P.MeshData]] = {"rock": P.rock_mesh, "clump": P.clump_mesh}
TEXTURES: dict[str, tuple[Callable[..., np.ndarray], int]] = {
    "stone": (P.stone_texture, 128),
    "moss": (P.moss_texture, 128),
    "table": (P.table_texture, 256),
}
SEEDS = range(8)


# --------------------------------------------------------------------------- helpers


def weld_by_position(mesh: P.MeshData) -> tuple[np.ndarray, np.ndarray]:
    """Independent of :func:`P.weld`: merge exactly coincident vertices."""
    uniq, inv = np.unique(mesh.vertices, axis=0, return_inverse=True)
    return uniq, inv.reshape(-1)[mesh.faces]


def volume(v: np.ndarray, f: np.ndarray) -> float:
    t = v[f]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def ellipsoid_fit_residual(points: np.ndarray) -> float:
    """RMS relative radial error of the best general quadric fit, ~0 for an ellipsoid."""
    x, y, z = points.T
    a = np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z], 1)
    coef, *_ = np.linalg.lstsq(a, np.ones(len(points)), rcond=None)
    return float(np.sqrt(np.mean((a @ coef - 1.0) ** 2)) / 2.0)


def gradients(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    g = img.astype(np.float32).mean(axis=2) / 255.0
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return gx, gy


def mean_gradient(img: np.ndarray) -> float:
    gx, gy = gradients(img)
    return float(np.hypot(gx, gy).mean())


def cornerness(img: np.ndarray, win: int = 9) -> float:
    """Median ratio of the small to the large structure-tensor eigenvalue in 9x9 windows.

    Near 0 where flow is ill-posed along one direction (stripes), near 1 for isotropic
    texture.
    """
    gx, gy = gradients(img)
    xx, yy, xy = (cv2.boxFilter(a, -1, (win, win)) for a in (gx * gx, gy * gy, gx * gy))
    half_tr = (xx + yy) / 2
    disc = np.sqrt(np.maximum(half_tr**2 - (xx * yy - xy * xy), 0.0))
    return float(np.median((half_tr - disc) / np.maximum(half_tr + disc, 1e-12)))


# --------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("name", list(MESHES))
def test_mesh_same_seed_same_mesh_different_seed_different(name: str) -> None:
    make = MESHES[name]
    a, b, c = make(3), make(3), make(4)
    for field in ("vertices", "faces", "texcoords"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert a.vertices.shape == c.vertices.shape
    assert np.abs(a.vertices - c.vertices).max() > 1e-3


@pytest.mark.parametrize("name", list(TEXTURES))
def test_texture_same_seed_same_image_different_seed_different(name: str) -> None:
    make, size = TEXTURES[name]
    a, b, c = make(3, size=size), make(3, size=size), make(4, size=size)
    np.testing.assert_array_equal(a, b)
    assert np.mean(a != c) > 0.5


@pytest.mark.parametrize("name", list(MESHES) + list(TEXTURES))
def test_generator_seed_is_used_as_is_and_global_state_untouched(name: str) -> None:
    if name in MESHES:
        make: Callable[..., object] = MESHES[name]
        kwargs: dict[str, int] = {}
    else:
        make, size = TEXTURES[name]
        kwargs = {"size": size}
    # The legacy global generator is exactly what the code must not touch.
    before = np.random.get_state(legacy=False)  # noqa: NPY002
    from_int = make(11, **kwargs)
    from_gen = make(np.random.default_rng(11), **kwargs)
    make(None, **kwargs)
    after = np.random.get_state(legacy=False)  # noqa: NPY002
    assert before["state"]["pos"] == after["state"]["pos"]
    np.testing.assert_array_equal(before["state"]["key"], after["state"]["key"])
    if isinstance(from_int, P.MeshData):
        assert isinstance(from_gen, P.MeshData)
        np.testing.assert_array_equal(from_int.vertices, from_gen.vertices)
    else:
        np.testing.assert_array_equal(from_int, from_gen)


# --------------------------------------------------------------------------- meshes


@pytest.mark.parametrize("name", list(MESHES))
@pytest.mark.parametrize("subdivisions", [2, 3])
def test_mesh_shapes_and_dtypes(name: str, subdivisions: int) -> None:
    mesh = MESHES[name](0, subdivisions=subdivisions)
    n_faces = 20 * 4**subdivisions
    assert mesh.faces.shape == (n_faces, 3) and mesh.faces.dtype == np.int32
    assert mesh.vertices.shape == (3 * n_faces, 3) and mesh.vertices.dtype == np.float64
    assert mesh.texcoords.shape == (3 * n_faces, 2) and mesh.texcoords.dtype == np.float32
    assert np.all(np.isfinite(mesh.vertices))
    assert not mesh.vertices.flags.writeable


@pytest.mark.parametrize("name", list(MESHES))
@pytest.mark.parametrize("seed", SEEDS)
def test_mesh_is_closed_consistently_oriented_sphere_with_positive_volume(
    name: str, seed: int
) -> None:
    mesh = MESHES[name](seed)
    v, f = weld_by_position(mesh)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    undirected, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert np.all(counts == 2), "every edge must be shared by exactly two faces"
    # Each directed edge once: neighbouring faces traverse their shared edge oppositely.
    assert len(np.unique(directed, axis=0)) == len(directed)
    assert len(v) - len(undirected) + len(f) == 2  # Euler characteristic of a sphere
    # With consistent orientation, positive volume means every normal points outwards.
    assert volume(v, f) > 0
    assert P.signed_volume(mesh.vertices, mesh.faces) == pytest.approx(volume(v, f), rel=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_rocks_are_not_ellipsoids_but_the_zero_roughness_control_is(seed: int) -> None:
    v, f = weld_by_position(P.rock_mesh(seed))
    assert ellipsoid_fit_residual(v) > 0.03
    assert ConvexHull(v).volume / volume(v, f) > 1.02  # concave dents, not a convex blob
    ellipsoid, _ = weld_by_position(P.rock_mesh(seed, roughness=0.0, cuts=0))
    assert ellipsoid_fit_residual(ellipsoid) < 1e-5  # the positions are rounded to 0.06 um


def test_rock_aspect_is_respected_without_noise() -> None:
    mesh = P.rock_mesh(0, size_m=0.06, roughness=0.0, cuts=0, aspect=(1.0, 0.5, 0.25))
    extent = np.ptp(mesh.vertices, axis=0)
    np.testing.assert_allclose(extent / extent[0], [1.0, 0.5, 0.25], atol=0.02)


def test_clumps_are_flat_bottomed_lumpy_mounds() -> None:
    for seed in SEEDS:
        v, f = weld_by_position(P.clump_mesh(seed))
        extent = np.ptp(v, axis=0)
        assert extent[2] < 0.7 * extent[:2].max()
        on_base = np.abs(v[:, 2] - v[:, 2].min()) < 1e-9
        assert on_base.mean() > 0.05  # a flat base to rest on
        assert ConvexHull(v).volume / volume(v, f) > 1.05


@pytest.mark.parametrize("name", list(MESHES))
@pytest.mark.parametrize("size_m", [0.03, 0.05, 0.07])
def test_size_is_the_largest_extent_and_volume_centroid_is_origin(name: str, size_m: float) -> None:
    for seed in range(3):
        mesh = MESHES[name](seed, size_m=size_m)
        # Exact but for the rounding of the positions to P._VERTEX_QUANTUM_M.
        assert np.ptp(mesh.vertices, axis=0).max() == pytest.approx(size_m, abs=2.5e-7)
        v, f = weld_by_position(mesh)
        t = v[f]
        w = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2]))
        centroid = (w[:, None] * t.sum(axis=1)).sum(axis=0) / (4 * w.sum())
        np.testing.assert_allclose(centroid, 0.0, atol=1e-7)


@pytest.mark.parametrize("name", list(MESHES))
def test_texcoords_are_unsmeared_uniform_density_projections(name: str) -> None:
    span = 0.1
    mesh = MESHES[name](5, size_m=0.06, texture_span_m=span)
    uv = mesh.texcoords.astype(np.float64)
    assert uv.min() >= 0.0 and uv.max() <= 1.0
    tri, tuv = mesh.vertices[mesh.faces], uv[mesh.faces]
    edges3d = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)
    edges_uv = np.linalg.norm(tuv - np.roll(tuv, 1, axis=1), axis=2) * span
    # A projection never lengthens an edge: no triangle spans a wrap-around seam.
    assert np.all(edges_uv <= edges3d * (1 + 1e-5) + 1e-7)
    area3d = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    d1, d2 = tuv[:, 1] - tuv[:, 0], tuv[:, 2] - tuv[:, 0]
    area_uv = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) * span**2
    ratio = area_uv / area3d
    # Texels per metre are the same on every face, up to the 1/cos(55 deg) foreshortening.
    assert ratio.min() > np.cos(np.deg2rad(55.0)) - 1e-4 and ratio.max() < 1 + 1e-4


def test_default_texcoords_fill_the_texture_and_too_small_span_raises() -> None:
    mesh = P.rock_mesh(1)
    assert mesh.texcoords.min() >= 0.0 and mesh.texcoords.max() <= 1.0
    assert np.ptp(mesh.texcoords, axis=0).max() > 0.9
    with pytest.raises(ValueError, match="span_m"):
        P.rock_mesh(1, size_m=0.05, texture_span_m=0.02)


def test_vertex_normals_are_unit_and_near_their_face_normal() -> None:
    mesh = P.rock_mesh(2, cuts=3)
    n = P.vertex_normals(mesh, crease_deg=40.0).astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    tri = mesh.vertices[mesh.faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", n[mesh.faces.reshape(-1)], np.repeat(fn, 3, axis=0))
    assert cos.min() > np.cos(np.deg2rad(40.0)) - 1e-6
    assert np.mean(cos < 0.9999) > 0.5  # actually smoothed, not the flat face normals


@pytest.mark.parametrize(
    ("kwargs", "argname"),
    [
        ({"size_m": -0.01}, "size_m"),
        ({"subdivisions": 7}, "subdivisions"),
        ({"roughness": -1.0}, "roughness"),
        ({"aspect": (1.0, 0.0, 1.0)}, "aspect"),
        ({"cuts": -1}, "cuts"),
    ],
)
def test_rock_bad_arguments_raise_naming_them(kwargs: dict[str, object], argname: str) -> None:
    with pytest.raises(ValueError, match=argname):
        P.rock_mesh(0, **kwargs)  # type: ignore[arg-type]


def test_clump_and_texture_bad_arguments_raise_naming_them() -> None:
    with pytest.raises(ValueError, match="flatness"):
        P.clump_mesh(0, flatness=0.0)
    with pytest.raises(ValueError, match="lobes"):
        P.clump_mesh(0, lobes=-2)
    with pytest.raises(ValueError, match="size"):
        P.stone_texture(0, size=8)
    with pytest.raises(ValueError, match="size"):
        P.table_texture(0, size=32)


# --------------------------------------------------------------------------- MuJoCo


@pytest.mark.parametrize("name", list(MESHES))
def test_mesh_compiles_in_mujoco_with_mass_from_volume_and_centroid_at_origin(name: str) -> None:
    mujoco = pytest.importorskip("mujoco")
    mesh = MESHES[name](7, size_m=0.05)
    tex = P.stone_texture(7, size=64)
    spec = mujoco.MjSpec()
    t = spec.add_texture(
        name="tex", type=mujoco.mjtTexture.mjTEXTURE_2D, width=64, height=64, nchannel=3
    )
    t.data = tex.tobytes()
    mat = spec.add_material(name="mat")
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "tex"
    m = spec.add_mesh(name="obj")
    m.uservert = mesh.vertices.ravel()
    m.userface = mesh.faces.ravel()
    m.usertexcoord = mesh.texcoords.ravel()
    m.usernormal = P.vertex_normals(mesh).ravel()
    m.userfacenormal = mesh.faces.ravel()
    body = spec.worldbody.add_body(name="obj", pos=[0, 0, 0.1])
    body.add_freejoint()
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname="obj", material="mat", density=1000)
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.2, 0.2, 0.01])
    model = spec.compile()
    mass = model.body_mass[model.body("obj").id]
    assert mass > 0
    assert mass == pytest.approx(1000.0 * P.signed_volume(mesh.vertices, mesh.faces), rel=1e-6)
    np.testing.assert_allclose(model.mesh_pos[0], 0.0, atol=1e-7)  # MuJoCo's own centroid
    assert model.nmeshvert == len(mesh.vertices)
    assert model.nmeshtexcoord == len(mesh.vertices)


# --------------------------------------------------------------------------- textures


@pytest.mark.parametrize("name", list(TEXTURES))
@pytest.mark.parametrize("size", [64, 256])
def test_texture_shape_and_dtype(name: str, size: int) -> None:
    make, _ = TEXTURES[name]
    img = make(1, size=size)
    assert img.shape == (size, size, 3) and img.dtype == np.uint8


def test_contrast_metrics_reject_flat_and_striped_images() -> None:
    flat = np.full((128, 128, 3), 128, np.uint8)
    assert mean_gradient(flat) == 0.0
    lines = np.zeros((128, 128, 3), np.uint8)
    lines[:, ::8] = 255
    stripes = cv2.GaussianBlur(lines, (0, 0), 1.5)
    assert mean_gradient(stripes) > 0.04 and cornerness(stripes) < 0.05


@pytest.mark.parametrize("name", list(TEXTURES))
def test_texture_has_high_local_contrast_in_every_direction(name: str) -> None:
    make, size = TEXTURES[name]
    for seed in SEEDS:
        img = make(seed, size=size)
        assert img.std() > 20
        assert mean_gradient(img) > 0.04
        assert cornerness(img) > 0.3  # optical flow is well posed in both directions


@pytest.mark.parametrize("name", list(TEXTURES))
def test_texture_tiles_seamlessly_and_is_not_periodic(name: str) -> None:
    make, size = TEXTURES[name]
    img = make(2, size=size).astype(np.float64)
    rolled = np.roll(img, (size // 2, size // 2), axis=(0, 1))
    col_steps = np.abs(np.diff(rolled, axis=1)).mean(axis=(0, 2))
    row_steps = np.abs(np.diff(rolled, axis=0)).mean(axis=(1, 2))
    mid = size // 2 - 1  # the step across the original wrap-around edge
    assert col_steps[mid] < 1.3 * np.median(col_steps)
    assert row_steps[mid] < 1.3 * np.median(row_steps)
    # No strong repeat inside the tile: autocorrelation stays low away from zero lag.
    g = img.mean(axis=2)
    g -= g.mean()
    ac = np.fft.ifft2(np.abs(np.fft.fft2(g)) ** 2).real
    ac /= ac[0, 0]
    k = np.minimum(np.arange(size), size - np.arange(size))
    lag = np.hypot(k[:, None], k[None, :])
    assert ac[lag > size / 16].max() < 0.5


def test_moss_textures_look_alike_and_stones_vary() -> None:
    moss = np.array([P.moss_texture(s, size=128).reshape(-1, 3).mean(0) for s in range(6)])
    stone = np.array([P.stone_texture(s, size=128).reshape(-1, 3).mean(0) for s in range(6)])
    moss_pairs = np.linalg.norm(moss[:, None] - moss[None], axis=2)
    cross = np.linalg.norm(moss[:, None] - stone[None], axis=2)
    assert moss_pairs.max() < cross.min()
    assert np.all(moss[:, 1] > moss[:, 0]) and np.all(moss[:, 1] > moss[:, 2])  # green
    assert stone.std(axis=0).mean() > 2.0 * moss.std(axis=0).mean()


_MESH_DIGEST = """
import hashlib
from nudgeseg.sim import procedural as P
h = hashlib.sha256()
for seed in range(12):
    for make in (P.rock_mesh, P.clump_mesh):
        m = make(seed)
        h.update(m.vertices.tobytes() + m.texcoords.tobytes())
print(h.hexdigest())
"""


def _mesh_digest(env: dict[str, str]) -> str:
    out = subprocess.run(
        [sys.executable, "-c", _MESH_DIGEST], env=env, capture_output=True, text=True, check=True
    )
    return out.stdout.strip()


def test_meshes_are_the_same_whichever_simd_kernels_numpy_uses() -> None:
    # numpy's cos / exp / sum kernels differ in their last bits between AVX-512 and AVX2;
    # the rounded vertex positions must not (else a seed's rocks pile differs by machine).
    from numpy._core._multiarray_umath import __cpu_features__

    if not __cpu_features__.get("X86_V4", False):
        pytest.skip("needs a CPU with AVX-512 (X86_V4) to compare against AVX2 kernels")
    env = dict(os.environ)
    env.pop("NPY_DISABLE_CPU_FEATURES", None)
    native = _mesh_digest(env)
    env["NPY_DISABLE_CPU_FEATURES"] = "X86_V4 AVX512_ICL AVX512_SPR"
    assert _mesh_digest(env) == native
