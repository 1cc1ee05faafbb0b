"""Reading and writing images, label maps, flow and JSON."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray


def ensure_dir(path: str | Path) -> Path:
    """Create ``path`` (and parents) if needed; error clearly if it is a file."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ValueError(f"output path {p} exists and is not a directory")
    p.mkdir(parents=True, exist_ok=True)
    return p


def check_output_dir(path: str | Path, *, need_bytes: int = 0, what: str = "--out") -> Path:
    """Check, before any work, that folder ``path`` exists or can be created, is a
    folder, is writable and has ``need_bytes`` free. Nothing is created.

    The nearest existing folder of ``path`` is tried with a real temporary file (so a
    read-only mount is caught even when running as root, where ``os.access`` says yes).

    Raises
    ------
    ValueError
        Naming ``what``, the path and the problem.
    """
    p = Path(path)
    if not str(path).strip():
        raise ValueError(f"{what} is empty; give a folder")
    if p.exists() and not p.is_dir():
        raise ValueError(f"{what} {p} exists and is not a folder")
    base = p
    while not base.exists():
        if base.parent == base:
            break
        base = base.parent
    if not base.is_dir():
        raise ValueError(f"{what} {p} cannot be created: {base} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".nudgeseg-write-test-", dir=base)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"{what} {p} is not writable ({base}: {exc.strerror or exc})") from None
    if need_bytes > 0:
        free = shutil.disk_usage(base).free
        if free < need_bytes:
            raise ValueError(
                f"{what} {p}: not enough free space, {_mb(free)} free but this needs about "
                f"{_mb(need_bytes)}"
            )
    return p


def _mb(n: int) -> str:
    return f"{n / 1e6:.0f} MB" if n >= 1e7 else f"{n / 1e6:.1f} MB"


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: a temporary file in the same folder,
    flushed and ``fsync``-ed, then ``os.replace``. A crash or a full disk leaves the old
    file (or none), never a truncated one; the temporary file is removed on failure."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def save_npy(path: str | Path, array: NDArray[np.generic]) -> None:
    """:func:`numpy.save` ``array`` to ``path`` atomically (see :func:`atomic_write_bytes`)."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def write_gif(path: str | Path, frames: NDArray[np.uint8], *, duration_ms: int = 700) -> None:
    """Write an animation (N, H, W, 3) uint8 as a looping GIF, atomically.

    Each frame gets its own 256-colour palette from Pillow's fast octree quantizer,
    without dithering: 20x faster than imageio's default (median cut with dithering;
    1.4 s against 0.07 s for 24 frames of 400 x 300), which made the animation the
    largest cost of writing a trial's pictures.
    """
    from PIL import Image

    arr = np.asarray(frames)
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8 or len(arr) == 0:
        raise ValueError(
            f"frames must be (N, H, W, 3) uint8 with N >= 1, got {arr.dtype} {arr.shape}"
        )
    images = [
        Image.fromarray(np.ascontiguousarray(f)).quantize(
            colors=256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE
        )
        for f in arr
    ]
    buf = io.BytesIO()
    images[0].save(
        buf, format="GIF", save_all=True, append_images=images[1:], duration=duration_ms, loop=0
    )
    atomic_write_bytes(path, buf.getvalue())


def write_png(path: str | Path, image: NDArray[np.generic]) -> None:
    """Write grey uint8, RGB uint8 or 16-bit label images as PNG (atomically)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if img.dtype == np.bool_:
        img = img.astype(np.uint8) * 255
    p = Path(path)
    ok, encoded = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"could not encode image {p} ({img.dtype}, shape {img.shape})")
    atomic_write_bytes(p, encoded.tobytes())


def read_image(path: str | Path, *, gray: bool = True) -> NDArray[np.uint8]:
    """Read an image file as grey ``(H, W)`` or RGB ``(H, W, 3)`` uint8."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"image file {p} not found")
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"image file {p} could not be decoded")
    out = img if gray else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return np.asarray(out, dtype=np.uint8)


def read_labels(path: str | Path) -> NDArray[np.uint16]:
    """Read a 16-bit label PNG."""
    p = Path(path)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"label image {p} could not be read")
    return img.astype(np.uint16)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: str | Path, obj: Any) -> None:
    """Write JSON (numpy values converted, NaN as null) atomically."""
    atomic_write_bytes(path, (json.dumps(_jsonable(obj), indent=2) + "\n").encode())


def to_jsonable(obj: Any) -> Any:
    """The JSON-friendly form of nested numpy/dataclass-free values."""
    return _jsonable(obj)


def read_flo(path: str | Path) -> NDArray[np.float32]:
    """Read a Middlebury ``.flo`` file as ``(H, W, 2)`` float32."""
    p = Path(path)
    with open(p, "rb") as f:
        magic = np.fromfile(f, np.float32, 1)
        if magic.size != 1 or abs(float(magic[0]) - 202021.25) > 1e-3:
            raise ValueError(f"{p} is not a .flo file (bad magic number)")
        w, h = (int(v) for v in np.fromfile(f, np.int32, 2))
        data = np.fromfile(f, np.float32, 2 * w * h)
    if data.size != 2 * w * h:
        raise ValueError(f"{p} is truncated: expected {w}x{h} flow")
    return data.reshape(h, w, 2)
