"""Procedural meshes and textures for the ``rocks`` and ``grassmoss`` object sets (Table I).

Conventions, stated once:

- Meshes are :class:`MeshData`: metres, the volume centroid at the origin, triangles
  counter-clockwise seen from outside (outward normals), so MuJoCo can compute mass and
  inertia from the enclosed volume. The longest axis is ``x`` and the shortest ``z``, so the
  mesh rests on its broad side with an identity orientation.
- Meshes are *unwelded*: every face owns its three vertices, because each face gets its own
  box projection of the texture (see :func:`box_texcoords`). Welded by position they are
  closed 2-manifolds; :func:`weld` recovers that form. MuJoCo shades unwelded faces flat,
  which suits stones; :func:`vertex_normals` gives smooth normals with sharp creases.
- Textures are ``(size, size, 3)`` uint8 RGB, row 0 at the top, and tile seamlessly: every
  noise field is synthesised in the Fourier domain of the ``size x size`` torus.

Shapes are star-shaped about the origin by construction (a unit icosphere whose vertices
are moved radially, then linearly stretched), so the surface never self-intersects, and
planar cuts are radial clamps ``r <= d / (n . u)`` that keep that property.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import scipy.fft
from numpy.typing import NDArray
from scipy.special import ndtri

__all__ = [
    "MeshData",
    "box_texcoords",
    "clump_mesh",
    "moss_texture",
    "rock_mesh",
    "signed_volume",
    "stone_texture",
    "table_texture",
    "vertex_normals",
    "volume_centroid",
    "weld",
]

Seed = int | np.random.Generator | None
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class MeshData:
    """A closed, outward-oriented triangle mesh with one texture coordinate per vertex."""

    vertices: F64  # (N, 3) float64, metres; the volume centroid is at the origin (to 0.1 um)
    faces: NDArray[np.int32]  # (F, 3) int32, counter-clockwise seen from outside
    texcoords: F32  # (N, 2) float32 in [0, 1], (u, v) per vertex

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices, dtype=np.float64)
        f = np.ascontiguousarray(self.faces, dtype=np.int32)
        t = np.ascontiguousarray(self.texcoords, dtype=np.float32)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must have shape (N, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
        if t.shape != (v.shape[0], 2):
            raise ValueError(f"texcoords must have shape ({v.shape[0]}, 2), got {t.shape}")
        if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
            raise ValueError("faces index vertices out of range")
        for name, a in (("vertices", v), ("faces", f), ("texcoords", t)):
            if a is getattr(self, name):
                a = a.copy()
            a.flags.writeable = False
            object.__setattr__(self, name, a)


# --------------------------------------------------------------------------- helpers


def _rng(seed: Seed) -> np.random.Generator:
    return np.random.default_rng(seed)


def signed_volume(vertices: F64, faces: NDArray[np.integer]) -> float:
    """Signed volume enclosed by a triangle mesh, cubic metres.

    Parameters
    ----------
    vertices : (N, 3) array_like, metres
    faces : (F, 3) array_like of int

    Returns
    -------
    float
        Positive when the faces are counter-clockwise seen from outside.
    """
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def volume_centroid(vertices: F64, faces: NDArray[np.integer]) -> F64:
    """Centroid of the solid enclosed by a closed, oriented mesh; ``(3,)`` metres."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    vol6 = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    total = vol6.sum()
    if total == 0.0:
        raise ValueError("mesh encloses zero volume")
    # Each face spans a tetrahedron with the origin; its centroid is (a + b + c) / 4.
    return (vol6[:, None] * tri.sum(axis=1)).sum(axis=0) / (4.0 * total)


def weld(mesh: MeshData) -> tuple[F64, NDArray[np.int32]]:
    """Merge vertices at identical positions.

    Returns
    -------
    vertices : (M, 3) float64, metres
    faces : (F, 3) int32
        The same faces, indexing the merged vertices.
    """
    uniq, inverse = np.unique(mesh.vertices, axis=0, return_inverse=True)
    return uniq, inverse.reshape(-1).astype(np.int32)[mesh.faces]


def box_texcoords(
    vertices: F64, *, span_m: float | None = None, chart_normals: F64 | None = None
) -> F32:
    """Per-face box (triplanar) projection of unwelded triangles onto texture space.

    Each face is projected onto a coordinate plane, so the texture has the same density,
    ``size / span_m`` texels per metre, on every face and no triangle ever spans a
    wrap-around seam. Opposite sides are mirrored so the texture reads the same way seen
    from outside. Seams, where neighbouring faces use different planes, are unavoidable.

    Parameters
    ----------
    vertices : (3F, 3) array_like, metres
        Unwelded triangles: rows ``3k, 3k+1, 3k+2`` are face ``k``, counter-clockwise.
    span_m : float, optional
        Side of the square, centred on the origin, that the texture covers, metres. Pass
        the same value for every mesh to give all of them the same texel density. By default
        the tightest square that holds the mesh.
    chart_normals : (F, 3) array_like, optional
        Normals that choose each face's plane (the axis of their largest component); a
        smoothed normal field gives a few large charts with smooth seams instead of a
        mosaic of single triangles where the surface is near 45 degrees. A face whose own
        normal is more than 55 degrees from the chosen axis uses its own normal instead,
        which bounds the stretch at 1 / cos(55 deg), about 1.74. By default each face's
        own normal (stretch at most ``sqrt(3)``).

    Returns
    -------
    (3F, 2) float32
        ``(u, v)`` in [0, 1].
    """
    tri = np.asarray(vertices, dtype=np.float64).reshape(-1, 3, 3)
    idx = np.arange(len(tri))
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    axis = np.argmax(np.abs(normal), axis=1)
    if chart_normals is not None:
        chart = np.asarray(chart_normals, dtype=np.float64)
        if chart.shape != normal.shape:
            raise ValueError(f"chart_normals must have shape {normal.shape}, got {chart.shape}")
        chart_axis = np.argmax(np.abs(chart), axis=1)
        sign_ok = np.sign(chart[idx, chart_axis]) == np.sign(normal[idx, chart_axis])
        steep = np.abs(normal[idx, chart_axis]) < np.cos(np.deg2rad(55.0))
        axis = np.where(sign_ok & ~steep, chart_axis, axis)
    sign = np.sign(normal[idx, axis])
    sign[sign == 0] = 1.0
    # (right, up) image axes of the plane each face projects to, as seen from outside:
    # +x: (+y, +z), -x: (-y, +z), +y: (-x, +z), -y: (+x, +z), +z: (+x, +y), -z: (+x, -y).
    one = np.ones_like(sign)
    right_axis = np.array([1, 0, 0])[axis]
    up_axis = np.array([2, 2, 1])[axis]
    right_sign = np.choose(axis, [sign, -sign, one])
    up_sign = np.choose(axis, [one, one, sign])
    ru = tri[idx, :, right_axis] * right_sign[:, None]
    rv = tri[idx, :, up_axis] * up_sign[:, None]
    if span_m is None:
        span_m = 2.0 * float(np.abs(tri).max()) * 1.001
    if not span_m > 0.0:
        raise ValueError(f"span_m must be positive, got {span_m}")
    # MuJoCo samples texture row 0 at v = 0 (checked with MuJoCo 4.0 and raw texture
    # data), so v grows downwards and the image reads upright on every face.
    uv = np.stack([0.5 + ru / span_m, 0.5 - rv / span_m], axis=-1).reshape(-1, 2)
    if uv.min() < -1e-9 or uv.max() > 1.0 + 1e-9:
        raise ValueError(f"span_m={span_m} m is smaller than the mesh")
    return np.clip(uv, 0.0, 1.0).astype(np.float32)


def vertex_normals(mesh: MeshData, *, crease_deg: float = 40.0) -> F32:
    """Smooth per-vertex normals that keep creases sharper than ``crease_deg``.

    Each vertex averages the area-weighted normals of the faces around its position whose
    normal is within ``crease_deg`` of its own face's normal, so planar cuts on rocks stay
    sharp and the rest shades smoothly. Pass the result to MuJoCo's ``usernormal``; its
    ``userfacenormal`` (like ``userfacetexcoord``) defaults to ``userface``, which is right.

    Returns
    -------
    (N, 3) float32
        Unit normals, one per vertex of ``mesh``.
    """
    tri = mesh.vertices[mesh.faces]
    area_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # 2 * area * unit normal
    unit = area_n / np.maximum(np.linalg.norm(area_n, axis=1, keepdims=True), 1e-300)
    _, w = np.unique(mesh.vertices, axis=0, return_inverse=True)
    w = w.reshape(-1)
    corner_face = np.empty(len(mesh.vertices), dtype=np.int64)
    corner_face[mesh.faces.reshape(-1)] = np.repeat(np.arange(len(mesh.faces)), 3)
    order = np.argsort(w, kind="stable")
    ws = w[order]
    acc = area_n[corner_face].copy()
    cos_crease = np.cos(np.deg2rad(crease_deg))
    k = 1
    while k < len(order):
        same = ws[k:] == ws[:-k]
        if not same.any():
            break
        a, b = order[:-k][same], order[k:][same]
        fa, fb = corner_face[a], corner_face[b]
        ok = np.einsum("ij,ij->i", unit[fa], unit[fb]) > cos_crease
        np.add.at(acc, a[ok], area_n[fb[ok]])
        np.add.at(acc, b[ok], area_n[fa[ok]])
        k += 1
    return (acc / np.linalg.norm(acc, axis=1, keepdims=True)).astype(np.float32)


# --------------------------------------------------------------------------- meshes


@lru_cache(maxsize=8)
def _icosphere(subdivisions: int) -> tuple[F64, NDArray[np.int64]]:
    """Unit icosphere: (N, 3) vertices on the sphere, (F, 3) outward faces. Cached."""
    p = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p],
         [0, -1, -p], [0, 1, -p], [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]],
        dtype=np.float64,
    )  # fmt: skip
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=np.int64,
    )  # fmt: skip
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdivisions):
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        uniq, inv = np.unique(np.sort(edges, axis=1), axis=0, return_inverse=True)
        mid = v[uniq].sum(axis=1)
        v = np.concatenate([v, mid / np.linalg.norm(mid, axis=1, keepdims=True)])
        m = len(v) - len(uniq) + inv.reshape(3, -1)  # midpoints of edges ab, bc, ca
        a, b, c = f.T
        f = np.concatenate(
            [
                np.stack([a, m[0], m[2]], 1),
                np.stack([b, m[1], m[0]], 1),
                np.stack([c, m[2], m[1]], 1),
                np.stack([m[0], m[1], m[2]], 1),
            ]
        )
    if signed_volume(v, f) < 0:  # pragma: no cover - guards the hand-written table
        f = f[:, ::-1]
    v.flags.writeable = False
    f.flags.writeable = False
    return v, f


def _sphere_fbm(
    rng: np.random.Generator,
    directions: F64,
    *,
    base_cycles: float,
    octaves: int,
    gain: float = 0.5,
    waves: int = 24,
) -> F64:
    """Multi-octave smooth 3-D noise sampled at unit vectors, zero mean and unit variance.

    Each octave is a sum of ``waves`` plane waves with random directions and phases
    (random-phase spectral noise); octave ``o`` has ``base_cycles * 2**o`` cycles per unit
    length and amplitude ``gain**o``.
    """
    freq = base_cycles * 2.0 ** np.repeat(np.arange(octaves), waves)
    freq = freq * rng.uniform(0.8, 1.25, size=freq.shape)
    k = rng.standard_normal((len(freq), 3))
    k *= (2.0 * np.pi * freq / np.linalg.norm(k, axis=1))[:, None]
    phase = rng.uniform(0.0, 2.0 * np.pi, size=len(freq))
    amp = gain ** np.repeat(np.arange(octaves), waves)
    amp /= np.sqrt(0.5 * np.sum(amp**2))  # each cosine has variance 1/2
    return np.cos(directions @ k.T + phase) @ amp


def _cut(radius: F64, directions: F64, normal: F64, keep: float) -> F64:
    """Clamp a radial function to the half-space ``x . normal <= d`` (a flat facet).

    ``d`` is chosen so the cut removes the part of the surface beyond the ``keep`` quantile
    of ``x . normal``. Clamping radially keeps the surface star-shaped.
    """
    cosine = directions @ normal
    d = float(np.quantile(radius * cosine, keep))
    limit = np.where(cosine > 1e-9, d / np.maximum(cosine, 1e-9), np.inf)
    return np.minimum(radius, limit)


def _smoothed_face_normals(points: F64, faces: NDArray[np.int64], *, rings: int = 2) -> F64:
    """Face normals averaged over about ``rings`` rings of neighbours; ``(F, 3)``, not unit."""
    tri = points[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # area-weighted
    flat = faces.reshape(-1)
    for _ in range(rings):
        per_vertex = np.stack(
            [
                np.bincount(flat, weights=np.repeat(n[:, k], 3), minlength=len(points))
                for k in range(3)
            ],
            axis=1,
        )
        n = per_vertex[faces].sum(axis=1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
    return n


# Vertex positions are rounded to multiples of this, metres (2**-24 m, about 0.06 um).
# numpy picks its cos, exp and sum kernels by the CPU it runs on (AVX-512 or AVX2), and
# their last bits differ; MuJoCo's physics turns a difference of 1e-17 m in one vertex
# into a different pile after a few pushes, so without the rounding the rocks and
# grassmoss scenes of one seed were not the same on every machine (measured: rock_mesh(3)
# changed under NPY_DISABLE_CPU_FEATURES=X86_V4, and so did every Rocks and GrassMoss
# trial of an evaluation). A last-bit difference now changes a rounded coordinate with a
# chance of about 1e-10.
_VERTEX_QUANTUM_M = 2.0**-24


def _finish(points: F64, faces: NDArray[np.int64], size_m: float, span_m: float | None) -> MeshData:
    """Scale to ``size_m`` extent, centre the volume centroid, round the positions to the
    same values on every CPU (``_VERTEX_QUANTUM_M``), unweld and texture."""
    points = points * (size_m / float(np.ptp(points, axis=0).max()))
    points = points - volume_centroid(points, faces)
    points = np.round(points / _VERTEX_QUANTUM_M) * _VERTEX_QUANTUM_M
    unwelded = points[faces.reshape(-1)]
    texcoords = box_texcoords(
        unwelded, span_m=span_m, chart_normals=_smoothed_face_normals(points, faces)
    )
    tri_idx = np.arange(len(unwelded), dtype=np.int32).reshape(-1, 3)
    return MeshData(vertices=unwelded, faces=tri_idx, texcoords=texcoords)


def _check_mesh_args(size_m: float, subdivisions: int, roughness: float) -> None:
    if not (np.isfinite(size_m) and size_m > 0.0):
        raise ValueError(f"size_m must be a positive length in metres, got {size_m}")
    if not (isinstance(subdivisions, int | np.integer) and 0 <= subdivisions <= 6):
        raise ValueError(f"subdivisions must be an int in [0, 6], got {subdivisions}")
    if not (np.isfinite(roughness) and roughness >= 0.0):
        raise ValueError(f"roughness must be >= 0, got {roughness}")


def _axes(aspect: tuple[float, float, float] | None, draw: F64, name: str) -> F64:
    if aspect is None:
        return draw
    a = np.asarray(aspect, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a <= 0.0):
        raise ValueError(f"{name} must be three positive numbers, got {aspect!r}")
    return a / a.max()


def rock_mesh(
    seed: Seed,
    *,
    size_m: float = 0.05,
    subdivisions: int = 3,
    roughness: float = 0.16,
    aspect: tuple[float, float, float] | None = None,
    cuts: int | None = None,
    texture_span_m: float | None = None,
) -> MeshData:
    """An irregular rock: a noise-displaced icosphere, stretched and with a few flat facets.

    The unit icosphere's radius is scaled by ``exp(roughness * n(u))`` with ``n`` a
    four-octave smooth 3-D noise of unit variance, clamped by ``cuts`` random planes (flat
    fracture facets), stretched to ``aspect`` along ``x, y, z`` and scaled to ``size_m``.

    Parameters
    ----------
    seed : int, numpy.random.Generator or None
        Source of randomness; the same int gives the same mesh.
    size_m : float
        Largest axis-aligned bounding-box extent, metres (exact to 0.1 um). The paper's rocks are
        about 0.03 to 0.07 m across.
    subdivisions : int
        Icosphere subdivision level in [0, 6]; ``20 * 4**subdivisions`` faces.
    roughness : float
        Standard deviation of the log radius before stretching and cutting; 0 gives an
        ellipsoid (plus cuts).
    aspect : (3,) tuple of float, optional
        Relative semi-axes along ``x, y, z``. By default drawn as ``(1, U(0.6, 0.9),
        U(0.4, 0.7))``.
    cuts : int, optional
        Number of planar cuts, each removing the outer 5 to 20 percent along a random
        direction. By default drawn from {0, 1, 2, 3}.
    texture_span_m : float, optional
        Passed to :func:`box_texcoords` as ``span_m``.

    Returns
    -------
    MeshData
        Unwelded mesh with ``3 * 20 * 4**subdivisions`` vertices.
    """
    _check_mesh_args(size_m, subdivisions, roughness)
    rng = _rng(seed)
    dirs, faces = _icosphere(int(subdivisions))
    log_r = roughness * _sphere_fbm(rng, dirs, base_cycles=0.35, octaves=4, gain=0.5)
    radius = np.exp(log_r)
    n_cuts = int(rng.integers(0, 4)) if cuts is None else int(cuts)
    if n_cuts < 0:
        raise ValueError(f"cuts must be >= 0, got {cuts}")
    for _ in range(n_cuts):
        normal = rng.standard_normal(3)
        radius = _cut(radius, dirs, normal / np.linalg.norm(normal), rng.uniform(0.80, 0.95))
    drawn = np.array([1.0, rng.uniform(0.6, 0.9), rng.uniform(0.4, 0.7)])
    axes = _axes(aspect, drawn, "aspect")
    return _finish(dirs * radius[:, None] * axes, faces, size_m, texture_span_m)


def clump_mesh(
    seed: Seed,
    *,
    size_m: float = 0.05,
    subdivisions: int = 3,
    roughness: float = 0.08,
    lobes: int | None = None,
    flatness: float = 0.6,
    texture_span_m: float | None = None,
) -> MeshData:
    """A lumpy grass or moss clump: a flat-bottomed mound made of several soft lobes.

    The unit icosphere's radius is ``1 + sum_j a_j exp(kappa_j (u . c_j - 1))`` over
    ``lobes`` bumps centred mostly on the upper half, times ``exp(roughness * n(u))`` for
    small lumps; the bottom is cut flat and the height scaled by ``flatness``.

    Parameters
    ----------
    seed : int, numpy.random.Generator or None
        Source of randomness; the same int gives the same mesh.
    size_m : float
        Largest axis-aligned bounding-box extent, metres (exact to 0.1 um); a horizontal one unless
        ``flatness`` is large.
    subdivisions : int
        Icosphere subdivision level in [0, 6].
    roughness : float
        Standard deviation of the log radius of the small lumps.
    lobes : int, optional
        Number of lobes; by default drawn from 5 to 9.
    flatness : float
        Vertical scale relative to the horizontal ones, in (0, 1]; about the height to
        width ratio of the mound.
    texture_span_m : float, optional
        Passed to :func:`box_texcoords` as ``span_m``.

    Returns
    -------
    MeshData
        Unwelded mesh with ``3 * 20 * 4**subdivisions`` vertices, flat side down (``-z``).
    """
    _check_mesh_args(size_m, subdivisions, roughness)
    if not 0.0 < flatness <= 1.0:
        raise ValueError(f"flatness must be in (0, 1], got {flatness}")
    rng = _rng(seed)
    dirs, faces = _icosphere(int(subdivisions))
    n_lobes = int(rng.integers(5, 10)) if lobes is None else int(lobes)
    if n_lobes < 0:
        raise ValueError(f"lobes must be >= 0, got {lobes}")
    centres = rng.standard_normal((n_lobes, 3))
    centres[:, 2] = np.abs(centres[:, 2]) * 0.7  # lobes sit on the sides and the top
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    amp = rng.uniform(0.25, 0.6, size=n_lobes)
    kappa = rng.uniform(4.0, 12.0, size=n_lobes)
    radius = 1.0 + np.exp(kappa * (dirs @ centres.T - 1.0)) @ amp
    radius *= np.exp(roughness * _sphere_fbm(rng, dirs, base_cycles=1.0, octaves=3, gain=0.6))
    radius = _cut(radius, dirs, np.array([0.0, 0.0, -1.0]), rng.uniform(0.55, 0.7))
    axes = np.array([1.0, rng.uniform(0.7, 1.0), flatness])
    return _finish(dirs * radius[:, None] * axes, faces, size_m, texture_span_m)


# --------------------------------------------------------------------------- textures


@lru_cache(maxsize=8)
def _radial_freq(m: int) -> tuple[F32, F32]:
    """Frequencies, cycles per image, of the ``(m, m // 2 + 1)`` real FFT grid."""
    fy = (np.fft.fftfreq(m) * m).astype(np.float32)[:, None]
    fx = (np.fft.rfftfreq(m) * m).astype(np.float32)[None, :]
    fy, fx = np.broadcast_arrays(fy, fx)
    return fy, fx


def _noise(
    rng: np.random.Generator,
    size: int,
    f_lo: float,
    f_hi: float,
    *,
    slope: float = 1.0,
    stretch: float = 1.0,
    angle: float = 0.0,
) -> F32:
    """Tileable band-limited noise, ``(size, size)`` float32, zero mean, unit variance.

    The amplitude spectrum is ``f**-slope`` between soft edges at ``f_lo`` and ``f_hi``
    cycles per image. ``stretch > 1`` elongates features ``stretch`` times along
    ``angle`` (radians, from the column axis towards the row axis). A field with little
    high-frequency content is synthesised on a coarser torus and upsampled by an integer
    factor with wrap padding, which keeps it tileable.
    """
    m = size
    while m % 2 == 0 and m // 2 >= max(32.0, 3.0 * f_hi):
        m //= 2
    fy, fx = _radial_freq(m)
    c, s = np.float32(np.cos(angle)), np.float32(np.sin(angle))
    along = fx * c + fy * s
    across = -fx * s + fy * c
    f = np.sqrt((along * np.float32(stretch)) ** 2 + across**2)
    f[0, 0] = 1.0
    amp = f ** np.float32(-slope) * np.exp(-((f / f_hi) ** 2)) * (1.0 - np.exp(-((f / f_lo) ** 2)))
    amp[0, 0] = 0.0
    white = rng.random((2, m, m // 2 + 1), dtype=np.float32) - np.float32(0.5)
    field = scipy.fft.irfft2((white[0] + 1j * white[1]) * amp, s=(m, m), workers=1)
    field = field.astype(np.float32)
    field -= field.mean()
    field /= max(float(field.std()), 1e-12)
    if m == size:
        return field
    k = size // m
    pad = np.pad(field, 2, mode="wrap")
    big = cv2.resize(pad, ((m + 4) * k, (m + 4) * k), interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(big[2 * k : 2 * k + size, 2 * k : 2 * k + size])


def _ramp(t: F32, stops: list[tuple[float, tuple[float, float, float]]]) -> F32:
    """Map ``t`` in [0, 1] through a piecewise-linear colour ramp; ``(..., 3)`` float32."""
    pos = np.array([p for p, _ in stops], dtype=np.float64)
    col = np.array([c for _, c in stops], dtype=np.float64)
    x = np.linspace(0.0, 1.0, 1024)
    lut = np.stack([np.interp(x, pos, col[:, i]) for i in range(3)], axis=1).astype(np.float32)
    idx = np.clip(t * np.float32(1023.0) + np.float32(0.5), 0, 1023).astype(np.intp)
    return lut[idx]


def _to_uint8(rgb: F32) -> NDArray[np.uint8]:
    return np.clip(rgb * np.float32(255.0) + np.float32(0.5), 0, 255).astype(np.uint8)


def _check_size(size: int, minimum: int = 16) -> None:
    if not (isinstance(size, int | np.integer) and size >= minimum):
        raise ValueError(f"size must be an int >= {minimum} texels, got {size}")


def _sigmoid(x: F32) -> F32:
    return np.float32(1.0) / (np.float32(1.0) + np.exp(-x))


# Mineral palettes (RGB in [0, 1]) with area fractions, one per kind of stone.
_STONES: dict[str, list[tuple[float, tuple[float, float, float]]]] = {
    "grey granite": [
        (0.20, (0.10, 0.10, 0.11)),
        (0.35, (0.42, 0.42, 0.43)),
        (0.33, (0.70, 0.69, 0.67)),
        (0.12, (0.90, 0.89, 0.86)),
    ],
    "pink granite": [
        (0.18, (0.10, 0.09, 0.09)),
        (0.34, (0.55, 0.40, 0.35)),
        (0.30, (0.78, 0.60, 0.52)),
        (0.18, (0.88, 0.85, 0.81)),
    ],
    "sandstone": [
        (0.30, (0.40, 0.32, 0.24)),
        (0.40, (0.56, 0.47, 0.36)),
        (0.30, (0.71, 0.63, 0.51)),
    ],
    "basalt": [
        (0.45, (0.12, 0.12, 0.13)),
        (0.40, (0.27, 0.26, 0.26)),
        (0.15, (0.52, 0.51, 0.49)),
    ],
    "river stone": [
        (0.30, (0.22, 0.18, 0.15)),
        (0.40, (0.40, 0.35, 0.30)),
        (0.30, (0.60, 0.56, 0.50)),
    ],
}


def stone_texture(seed: Seed, *, size: int = 256) -> NDArray[np.uint8]:
    """A stone-like, strongly textured, tileable colour image.

    Draws one of five kinds (grey or pink granite, sandstone, basalt, river stone) and
    jitters its mineral colours, then layers: mineral grains (noise quantised into the
    kind's mineral fractions, features of 6 to 25 texels at ``size=256``), large-scale
    tone, fine grain, dark and light speckles, and for some seeds veins or sedimentary
    bands. Most contrast is at wavelengths of 6 to 40 texels, which stay resolved when
    the texture covers a 5 cm rock seen at about 1 mm per pixel, so optical flow on the
    rock is well posed.

    Parameters
    ----------
    seed : int, numpy.random.Generator or None
        Source of randomness; the same int gives the same image.
    size : int
        Side length, texels (>= 16). Feature sizes scale with ``size``: a larger image is
        the same stone at a finer resolution.

    Returns
    -------
    (size, size, 3) uint8
        RGB.
    """
    _check_size(size)
    rng = _rng(seed)
    kinds = list(_STONES)
    kind = kinds[int(rng.integers(len(kinds)))]
    fractions = np.array([p for p, _ in _STONES[kind]])
    fractions = fractions * rng.uniform(0.7, 1.3, size=len(fractions))
    fractions /= fractions.sum()
    colours = np.array([c for _, c in _STONES[kind]], dtype=np.float32)
    # Brightness, a warm-to-cool tint and per-mineral shade; multiplicative, so dark
    # minerals stay grey instead of turning green or purple.
    warmth = rng.uniform(-1.0, 1.0)
    tint = np.array([1.0 + 0.05 * warmth, 1.0, 1.0 - 0.06 * warmth], dtype=np.float32)
    colours *= tint * np.float32(rng.uniform(0.85, 1.12))
    colours *= rng.uniform(0.92, 1.08, size=(len(colours), 1)).astype(np.float32)
    scale = rng.uniform(0.8, 1.25)  # grain size varies from stone to stone

    grain = _noise(rng, size, 10.0 * scale, 40.0 * scale, slope=0.5)
    grain += 0.35 * _noise(rng, size, 30.0 * scale, 80.0 * scale, slope=0.0)
    thresholds = ndtri(np.cumsum(fractions)[:-1]) * np.sqrt(1.0 + 0.35**2)
    mineral = np.searchsorted(thresholds.astype(np.float32), grain.ravel()).reshape(grain.shape)
    rgb = colours[mineral]

    tone = _noise(rng, size, 1.0, 4.0, slope=1.0)
    rgb *= (1.0 + 0.12 * tone)[..., None]
    fine = _noise(rng, size, 40.0, 110.0, slope=0.0)
    rgb += (0.05 * fine)[..., None]

    speck = _noise(rng, size, 40.0 * scale, 90.0 * scale, slope=0.0)
    dark = _sigmoid((speck - 2.2) * 6.0)[..., None]
    light = _sigmoid((-speck - 2.5) * 6.0)[..., None]
    rgb = rgb * (1.0 - dark) + np.float32(0.06) * dark
    rgb = rgb * (1.0 - light) + np.float32(0.92) * light

    if kind == "sandstone":
        # Sedimentary bands: an integer number of cycles per image keeps them tileable.
        a, b = rng.integers(3, 10), rng.integers(-3, 4)
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / np.float32(size)
        phase = 2.0 * np.pi * (a * yy + b * xx) + 1.5 * tone
        rgb *= (1.0 + 0.15 * np.sin(phase))[..., None]
    if rng.random() < 0.5:
        # Veins follow the zero set of a smooth, slightly warped field.
        # Stretching the field makes long, roughly parallel fractures rather than loops.
        angle = rng.uniform(0.0, np.pi)
        vein = _noise(rng, size, 1.0, 4.0, slope=1.5, stretch=3.0, angle=angle)
        vein += 0.04 * fine
        width = rng.uniform(0.04, 0.10) * np.exp(0.4 * tone)
        mask = (np.float32(0.85) * np.exp(-((vein / width) ** 2)))[..., None]
        vein_col = np.float32(0.88) if rng.random() < 0.7 else np.float32(0.08)
        rgb = rgb * (1.0 - mask) + vein_col * mask
    return _to_uint8(rgb)


def moss_texture(seed: Seed, *, size: int = 256) -> NDArray[np.uint8]:
    """A grass or moss-like tileable colour image; different seeds look much alike.

    Fibres are the pointwise maximum of five fields stretched four to one along evenly
    spaced random directions (crossing blades), shaded by a mid-frequency cushion field
    whose troughs read as dark gaps, and sprinkled with a few yellow-brown tips. Colours
    vary only slightly between seeds, as in the paper's grass/moss set where appearance
    gives little help to segmentation.

    Parameters
    ----------
    seed : int, numpy.random.Generator or None
        Source of randomness; the same int gives the same image.
    size : int
        Side length, texels (>= 16).

    Returns
    -------
    (size, size, 3) uint8
        RGB.
    """
    _check_size(size)
    rng = _rng(seed)
    cushion = _noise(rng, size, 4.0, 14.0, slope=1.0)
    base_angle = rng.uniform(0.0, np.pi)
    blades = np.full((size, size), -np.inf, dtype=np.float32)
    for k in range(5):
        field = _noise(
            rng, size, 20.0, 60.0, slope=0.0, stretch=4.0, angle=base_angle + k * np.pi / 5
        )
        np.maximum(blades, field, out=blades)
    blades -= blades.mean()
    blades /= blades.std()
    v = 0.55 * cushion + 0.85 * blades
    t = _sigmoid(v * np.float32(1.1))
    jitter = rng.uniform(-0.02, 0.02, size=3)
    shade = rng.uniform(0.95, 1.05)

    def col(r: float, g: float, b: float) -> tuple[float, float, float]:
        return (
            float(np.clip((r + jitter[0]) * shade, 0, 1)),
            float(np.clip((g + jitter[1]) * shade, 0, 1)),
            float(np.clip((b + jitter[2]) * shade, 0, 1)),
        )

    rgb = _ramp(
        t,
        [
            (0.0, col(0.03, 0.06, 0.02)),
            (0.3, col(0.12, 0.22, 0.05)),
            (0.6, col(0.30, 0.42, 0.10)),
            (0.85, col(0.50, 0.60, 0.18)),
            (1.0, col(0.70, 0.76, 0.32)),
        ],
    )
    tips = _noise(rng, size, 30.0, 80.0, slope=0.0)
    mask = (_sigmoid((tips - 2.3) * 5.0) * np.float32(0.8))[..., None]
    rgb = rgb * (1.0 - mask) + np.array(col(0.62, 0.55, 0.22), dtype=np.float32) * mask
    return _to_uint8(rgb)


def table_texture(seed: Seed, *, size: int = 1024) -> NDArray[np.uint8]:
    """A high-contrast, tileable wood-grain table top with fine isotropic noise.

    Growth rings run along the columns (an integer number of rings per image, warped by
    smooth noise that is stretched along the grain), fibres and pores streak along them,
    and fine isotropic noise of 3 to 10 texels breaks the aperture problem along the
    grain so optical flow on the table is well posed in both directions. Nothing repeats
    inside one tile.

    Parameters
    ----------
    seed : int, numpy.random.Generator or None
        Source of randomness; the same int gives the same image.
    size : int
        Side length, texels (>= 64). Feature sizes scale with ``size``; at 1024 the finest
        noise is 3 to 10 texels, meant for about 2 texels per camera pixel.

    Returns
    -------
    (size, size, 3) uint8
        RGB, grain along the columns (``u``).
    """
    _check_size(size, minimum=64)
    rng = _rng(seed)
    s = size / 1024.0
    warp_big = _noise(rng, size, 1.0, 3.0, slope=1.0, stretch=5.0)
    warp_mid = _noise(rng, size, 3.0, 12.0, slope=1.0, stretch=6.0)
    n_rings = int(rng.integers(12, 20))
    y = (np.arange(size, dtype=np.float32) / np.float32(size))[:, None]
    phase = n_rings * y + np.float32(0.9) * warp_big + np.float32(0.15) * warp_mid
    ring = (phase - np.floor(phase)) ** np.float32(2.5)  # pale earlywood, dark latewood
    fibres = _noise(rng, size, 60.0 * s, 200.0 * s, slope=0.0, stretch=8.0)
    fine = _noise(rng, size, 100.0 * s, 300.0 * s, slope=0.0)
    pores = _sigmoid((fibres - 2.2) * 5.0)
    lum = 0.8 * ring - 0.2 * fibres - 0.4 * fine + 0.7 * pores
    t = _sigmoid(np.float32(2.2) * (lum - np.float32(0.45)))
    hue = rng.uniform(-0.04, 0.04)
    rgb = _ramp(
        t,
        [
            (0.0, (0.86 + hue, 0.70, 0.50 - hue)),
            (0.5, (0.62 + hue, 0.43, 0.26 - hue)),
            (1.0, (0.20 + hue, 0.11, 0.05)),
        ],
    )
    return _to_uint8(rgb)
