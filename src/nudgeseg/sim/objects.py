"""Object sets: procedural rocks and moss clumps, YCB scans, and user object folders.

Object-folder format (what ``--objects PATH`` reads, and what the YCB sets read):

``PATH/`` holds one sub-folder per object. Each sub-folder holds

- a mesh, ``.obj`` or MuJoCo ``.msh`` (required; if there are several, ``object.json``
  must name one);
- optionally a texture image (``.png``/``.jpg``), used with the mesh's texture
  coordinates;
- optionally ``object.json`` with keys ``mesh`` (file name), ``texture`` (file name),
  ``scale`` (mesh units to metres, default 1.0) and ``mass_kg`` (default: from the mesh
  volume at 600 kg/m^3).

Collision: MuJoCo collides a mesh geom through the convex hull of its vertices. We keep
that (no convex decomposition): the piles are of compact objects, a hull is what a
pushing tool mostly feels, and a decomposition would cost seconds per scene. A concave
object therefore collides as its hull; this is documented in the README.

A *group* is one rigid body and one ground-truth instance; a glued pair (the paper's
adversarial samples) is a group of two parts.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from nudgeseg.sim import procedural
from nudgeseg.sim.procedural import MeshData

MESH_SUFFIXES = (".obj", ".msh")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


MAX_OBJECTS_PER_SCENE = 30  # Table I's scenes hold 4-9; 1000 ran past 5 min at 3.3 GB
MAX_TEXTURE_SIDE = 16384  # texels; larger files are refused before they are decoded
MAX_MASS_KG = 100.0  # an object the probe can nudge


class ObjectFolderError(ValueError):
    """An object folder, mesh or texture that does not fit the object-folder format."""


@dataclass(frozen=True)
class ObjectPart:
    """One mesh with its appearance, placed inside a group's body frame."""

    name: str
    vertices: NDArray[np.float64]  # (N, 3) in metres, body frame of the part (scaled)
    mesh: MeshData | None = None  # procedural mesh data, or None for a file mesh
    mesh_file: Path | None = None  # .obj or .msh file, read by MuJoCo
    scale: float = 1.0  # mesh units to metres
    texture: NDArray[np.uint8] | None = None  # (h, w, 3) RGB
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    mass_kg: float | None = None  # None: from volume and density
    density: float = 600.0  # kg/m^3, used when mass_kg is None
    offset: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))  # part origin in body


@dataclass(frozen=True)
class ObjectGroup:
    """One rigid body made of one or more parts: one ground-truth instance."""

    name: str
    parts: tuple[ObjectPart, ...]

    @property
    def glued(self) -> bool:
        """Whether this group is several objects glued together."""
        return len(self.parts) > 1

    def vertices(self) -> NDArray[np.float64]:
        """All part vertices in the group's body frame, ``(N, 3)`` metres."""
        return np.concatenate([p.vertices + p.offset for p in self.parts])

    @property
    def radius(self) -> float:
        """Bounding-sphere radius about the body origin, metres."""
        return float(np.linalg.norm(self.vertices(), axis=1).max())


# ----------------------------------------------------------------------------- file meshes


def read_mesh_vertices(path: Path) -> NDArray[np.float64]:
    """Vertices ``(N, 3)`` of an ``.obj`` or ``.msh`` file in file units.

    Raises ObjectFolderError naming the file when it cannot be read or holds no vertices.
    """
    path = Path(path)
    try:
        if path.suffix.lower() == ".msh":
            raw = path.read_bytes()
            if len(raw) < 16:
                raise ObjectFolderError(f"{path}: too short for a MuJoCo .msh file")
            nv, nn, nt, nf = struct.unpack("<4i", raw[:16])
            expected = 16 + 4 * (3 * nv + 3 * nn + 2 * nt + 3 * nf)
            if nv < 4 or min(nn, nt, nf) < 0 or len(raw) != expected:
                raise ObjectFolderError(
                    f"{path}: not a valid .msh file (header says {nv} vertices, {nf} faces, "
                    f"size {len(raw)} bytes, expected {expected})"
                )
            verts = np.frombuffer(raw, dtype="<f4", count=3 * nv, offset=16).reshape(nv, 3)
        elif path.suffix.lower() == ".obj":
            rows = [
                line.split()[1:4]
                for line in path.read_text(errors="replace").splitlines()
                if line.startswith("v ")
            ]
            verts = np.array(rows, dtype=np.float64)
            if verts.ndim != 2 or len(verts) < 4:
                raise ObjectFolderError(f"{path}: an .obj mesh needs at least 4 vertices")
        else:
            raise ObjectFolderError(f"{path}: unsupported mesh type (use .obj or .msh)")
    except (OSError, ValueError) as exc:
        if isinstance(exc, ObjectFolderError):
            raise
        raise ObjectFolderError(f"{path}: cannot read mesh ({exc})") from exc
    verts = np.asarray(verts, dtype=np.float64)
    if not np.all(np.isfinite(verts)):
        raise ObjectFolderError(f"{path}: mesh has non-finite vertex coordinates")
    return verts


@contextmanager
def _open_texture(path: str | Path) -> Iterator[Any]:
    """The texture at ``path`` opened with PIL (header read, no pixels decoded), its size
    checked against :data:`MAX_TEXTURE_SIDE`; every way it can fail is one
    :class:`ObjectFolderError` naming the file."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as src:
            if max(src.size) > MAX_TEXTURE_SIDE:
                raise ObjectFolderError(
                    f"{path}: texture is {src.size[0]}x{src.size[1]} texels; at most "
                    f"{MAX_TEXTURE_SIDE} a side (YCB scans are 4096)"
                )
            yield src
    except ObjectFolderError:
        raise
    except Image.DecompressionBombError as exc:
        raise ObjectFolderError(
            f"{path}: texture is too large to decode safely ({exc}); at most "
            f"{MAX_TEXTURE_SIDE} texels a side"
        ) from exc
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise ObjectFolderError(f"{path}: texture will not load ({exc})") from exc


@lru_cache(maxsize=64)
def _load_texture_cached(path: str, mtime: float, max_size: int) -> NDArray[np.uint8]:
    from PIL import Image

    with _open_texture(path) as src:
        im = src.convert("RGB")
        if max(im.size) > max_size:
            f = max_size / max(im.size)
            im = im.resize(
                (max(1, round(im.size[0] * f)), max(1, round(im.size[1] * f))),
                Image.Resampling.BOX,
            )
        arr = np.asarray(im, dtype=np.uint8).copy()
    arr.setflags(write=False)
    return arr


def check_texture_header(path: Path) -> None:
    """Refuse a texture file whose header claims more than :data:`MAX_TEXTURE_SIDE`
    texels a side, reading the header only (no pixels are decoded)."""
    with _open_texture(path):
        pass


def load_texture(path: Path, *, max_size: int = 1024) -> NDArray[np.uint8]:
    """Read a texture image as ``(h, w, 3)`` uint8 RGB, downsampled to ``max_size`` texels.

    Decoded textures are cached per process (YCB scans are 4096^2 PNGs).
    """
    path = Path(path)
    if not path.is_file():
        raise ObjectFolderError(f"{path}: texture file not found")
    return _load_texture_cached(str(path.resolve()), path.stat().st_mtime, max_size)


@dataclass(frozen=True)
class FolderObject:
    """One entry of an object folder, validated."""

    name: str
    mesh_file: Path
    texture_file: Path | None
    scale: float
    mass_kg: float | None


def scan_object_folder(path: str | Path) -> list[FolderObject]:
    """Validate an object folder and list its objects (sorted by name).

    Raises ObjectFolderError naming the folder or file and what is wrong.
    """
    root = Path(path)
    if not root.exists():
        raise ObjectFolderError(f"object folder {root} does not exist")
    if not root.is_dir():
        raise ObjectFolderError(f"object folder {root} is not a directory")
    subdirs = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    subdirs = [p for p in subdirs if p.name != "licenses"]
    if not subdirs:
        raise ObjectFolderError(f"object folder {root} has no object sub-folders")
    objects = []
    for sub in subdirs:
        meta: dict[str, object] = {}
        meta_path = sub / "object.json"
        if meta_path.exists():
            try:
                meta = json.loads(meta_path.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise ObjectFolderError(f"{meta_path}: not valid JSON ({exc})") from exc
            if not isinstance(meta, dict):
                raise ObjectFolderError(f"{meta_path}: must hold a JSON object")
        if "mesh" in meta:
            mesh_file = sub / str(meta["mesh"])
            if not mesh_file.is_file():
                raise ObjectFolderError(f"{meta_path}: mesh file {mesh_file} not found")
        else:
            meshes = sorted(p for p in sub.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
            if not meshes:
                raise ObjectFolderError(f"{sub}: no mesh (.obj or .msh) in this object folder")
            if len(meshes) > 1:
                raise ObjectFolderError(
                    f"{sub}: several meshes {[m.name for m in meshes]}; name one in object.json"
                )
            mesh_file = meshes[0]
        if mesh_file.suffix.lower() not in MESH_SUFFIXES:
            raise ObjectFolderError(f"{mesh_file}: unsupported mesh type (use .obj or .msh)")
        texture_file: Path | None = None
        if "texture" in meta and meta["texture"]:
            texture_file = sub / str(meta["texture"])
            if not texture_file.is_file():
                raise ObjectFolderError(f"{meta_path}: texture file {texture_file} not found")
        else:
            images = sorted(p for p in sub.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            texture_file = images[0] if len(images) == 1 else None
        if texture_file is not None:
            check_texture_header(texture_file)
        scale = meta.get("scale", 1.0)
        if (
            isinstance(scale, bool)
            or not isinstance(scale, int | float)
            or not np.isfinite(scale)
            or scale <= 0
        ):
            raise ObjectFolderError(f"{meta_path}: scale must be a positive number, got {scale!r}")
        mass = meta.get("mass_kg")
        if mass is not None and (
            isinstance(mass, bool)
            or not isinstance(mass, int | float)
            or not np.isfinite(mass)
            or not 0 < mass <= MAX_MASS_KG
        ):
            raise ObjectFolderError(
                f"{meta_path}: mass_kg must be a finite number in (0, {MAX_MASS_KG:g}] kg, "
                f"got {mass!r}"
            )
        name = str(meta.get("name", sub.name))
        objects.append(FolderObject(name, mesh_file, texture_file, float(scale), mass))
    return objects


def folder_part(obj: FolderObject, *, max_texture_size: int = 1024) -> ObjectPart:
    """An :class:`ObjectPart` for an object-folder entry (mesh read by MuJoCo)."""
    verts = read_mesh_vertices(obj.mesh_file) * obj.scale
    extent = verts.max(0) - verts.min(0)
    if not np.all(extent > 1e-4):
        raise ObjectFolderError(
            f"{obj.mesh_file}: mesh is degenerate (extent {extent.tolist()} m after scale "
            f"{obj.scale})"
        )
    if extent.max() > 1.0:
        raise ObjectFolderError(
            f"{obj.mesh_file}: mesh is {extent.max():.2f} m across after scale {obj.scale}; "
            "is 'scale' (mesh units to metres) right?"
        )
    texture = (
        load_texture(obj.texture_file, max_size=max_texture_size)
        if obj.texture_file is not None
        else None
    )
    return ObjectPart(
        name=obj.name,
        vertices=verts,
        mesh_file=obj.mesh_file,
        scale=obj.scale,
        texture=texture,
        mass_kg=obj.mass_kg,
    )


# ----------------------------------------------------------------------------- grouping


def _centred(part: ObjectPart) -> ObjectPart:
    c = 0.5 * (part.vertices.max(0) + part.vertices.min(0))
    return _with_offset(part, -c)


def _with_offset(part: ObjectPart, offset: NDArray[np.float64]) -> ObjectPart:
    return replace(part, offset=np.asarray(offset, dtype=np.float64))


def single(part: ObjectPart) -> ObjectGroup:
    """A group of one part, centred on its bounding box."""
    return ObjectGroup(part.name, (_centred(part),))


def glue(a: ObjectPart, b: ObjectPart, rng: np.random.Generator) -> ObjectGroup:
    """Glue two parts side by side along a random horizontal direction into one body.

    ``b`` is placed so that the support functions of the two vertex sets along the
    direction meet with a 2 mm overlap: the parts touch, as glued objects do.
    """
    a, b = _centred(a), _centred(b)
    ang = rng.uniform(0, 2 * np.pi)
    u = np.array([np.cos(ang), np.sin(ang), 0.0])
    va, vb = a.vertices + a.offset, b.vertices + b.offset
    d = float((va @ u).max() - (vb @ u).min()) - 0.002
    # Rest both on the same base height so the glued pair stands on the table.
    dz = float(va[:, 2].min() - vb[:, 2].min())
    b = _with_offset(b, b.offset + d * u + np.array([0.0, 0.0, dz]))
    shift = -0.5 * d * u
    parts = (_with_offset(a, a.offset + shift), _with_offset(b, b.offset + shift))
    return ObjectGroup(f"{a.name}+{b.name}", parts)


# ----------------------------------------------------------------------------- object sets


@dataclass(frozen=True)
class ObjectSet:
    """A named family of objects and how many go into a scene (paper Table I)."""

    name: str
    count_range: tuple[int, int]  # N: objects per scene, inclusive
    glued_pairs: tuple[int, int]  # how many pairs are glued, inclusive range
    make_parts: Callable[[np.random.Generator, int, Path | None, int], list[ObjectPart]]
    needs_folder: bool = False
    description: str = ""
    camera_distance_m: float = 0.32  # a view distance that frames a pile of these objects

    def sample(
        self,
        rng: np.random.Generator,
        *,
        count: int | None = None,
        folder: Path | None = None,
        max_texture_size: int = 1024,
    ) -> list[ObjectGroup]:
        """Draw ``count`` objects (or a count from ``count_range``) and group glued pairs."""
        if count is None:
            count = int(rng.integers(self.count_range[0], self.count_range[1] + 1))
        if not 1 <= count <= MAX_OBJECTS_PER_SCENE:
            raise ValueError(f"object count must be in [1, {MAX_OBJECTS_PER_SCENE}], got {count}")
        if self.needs_folder and folder is None:
            raise ValueError(
                f"object set {self.name!r} reads scanned objects from a folder: pass "
                "--ycb-dir PATH (or set NUDGESEG_YCB_DIR), e.g. ../shared/data/ycb"
            )
        parts = self.make_parts(rng, count, folder, max_texture_size)
        n_pairs = int(rng.integers(self.glued_pairs[0], self.glued_pairs[1] + 1))
        n_pairs = min(n_pairs, len(parts) // 2)
        groups = [glue(parts[2 * i], parts[2 * i + 1], rng) for i in range(n_pairs)]
        groups += [single(p) for p in parts[2 * n_pairs :]]
        order = rng.permutation(len(groups))
        return [groups[i] for i in order]


def _procedural_parts(
    mesh_fn: Callable[..., MeshData],
    texture_fn: Callable[..., NDArray[np.uint8]],
    size_range: tuple[float, float],
    prefix: str,
    density: float,
) -> Callable[[np.random.Generator, int, Path | None, int], list[ObjectPart]]:
    def make(
        rng: np.random.Generator, count: int, _folder: Path | None, _mts: int
    ) -> list[ObjectPart]:
        parts = []
        for i in range(count):
            mesh = mesh_fn(rng, size_m=float(rng.uniform(*size_range)))
            tex = texture_fn(rng, size=256)
            parts.append(
                ObjectPart(
                    name=f"{prefix}{i}",
                    vertices=np.asarray(mesh.vertices, dtype=np.float64),
                    mesh=mesh,
                    texture=tex,
                    density=density,
                )
            )
        return parts

    return make


def _folder_parts(
    rng: np.random.Generator, count: int, folder: Path | None, mts: int
) -> list[ObjectPart]:
    assert folder is not None
    entries = scan_object_folder(folder)
    if count > len(entries):
        raise ValueError(
            f"{count} objects requested but object folder {folder} holds only {len(entries)}"
        )
    chosen = rng.choice(len(entries), size=count, replace=False)
    return [folder_part(entries[i], max_texture_size=mts) for i in chosen]


#: Name stems of the procedural objects: part ``i`` of a scene is ``f"{stem}{i}"``, so the
#: number says nothing about the object (the report groups them by stem).
PROCEDURAL_STEMS: dict[str, str] = {"rocks": "rock", "grassmoss": "moss"}

OBJECT_SETS: dict[str, ObjectSet] = {
    "rocks": ObjectSet(
        "rocks",
        (5, 7),
        (0, 0),
        _procedural_parts(
            procedural.rock_mesh,
            procedural.stone_texture,
            (0.04, 0.065),
            PROCEDURAL_STEMS["rocks"],
            2600.0,
        ),
        description="procedural irregular rocks with stone textures",
    ),
    "grassmoss": ObjectSet(
        "grassmoss",
        (5, 8),
        (1, 2),
        _procedural_parts(
            procedural.clump_mesh,
            procedural.moss_texture,
            (0.045, 0.07),
            PROCEDURAL_STEMS["grassmoss"],
            700.0,
        ),
        description="look-alike grass/moss clumps, some pairs glued",
    ),
    "ycb": ObjectSet(
        "ycb",
        (5, 9),
        (0, 0),
        _folder_parts,
        needs_folder=True,
        description="YCB scans",
        camera_distance_m=0.75,
    ),
    "ycb-attached": ObjectSet(
        "ycb-attached",
        (4, 8),
        (1, 2),
        _folder_parts,
        needs_folder=True,
        description="YCB scans, some pairs glued",
        camera_distance_m=0.75,
    ),
}


def resolve_object_set(
    objects: str, *, ycb_dir: str | Path | None = None
) -> tuple[ObjectSet, Path | None]:
    """Turn ``--objects`` (a registered name or a folder path) into a set and its folder."""
    import os

    if not objects.strip():
        raise ValueError(
            f"the object set is empty: choose one of {sorted(OBJECT_SETS)} or give a path to "
            "an object folder"
        )
    if objects in OBJECT_SETS:
        oset = OBJECT_SETS[objects]
        folder = None
        if oset.needs_folder:
            ycb = ycb_dir if ycb_dir is not None else os.environ.get("NUDGESEG_YCB_DIR")
            folder = Path(ycb) if ycb else None
            if folder is not None:
                scan_object_folder(folder)
        return oset, folder
    path = Path(objects)
    if path.exists() or "/" in objects or objects.startswith("."):
        entries = scan_object_folder(path)
        n = len(entries)
        oset = ObjectSet(
            path.name or str(path),
            (min(5, n), n),
            (0, 0),
            _folder_parts,
            needs_folder=True,
            description=f"user object folder {path}",
            camera_distance_m=0.75,
        )
        return oset, path
    raise ValueError(
        f"unknown object set {objects!r}: choose one of {sorted(OBJECT_SETS)} or give a path to "
        "an object folder"
    )
