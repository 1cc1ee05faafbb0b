"""Reading and writing images, label maps, flow and JSON."""

from __future__ import annotations

import json
import math
import os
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


def write_png(path: str | Path, image: NDArray[np.generic]) -> None:
    """Write grey uint8, RGB uint8 or 16-bit label images as PNG (atomically)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if img.dtype == np.bool_:
        img = img.astype(np.uint8) * 255
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp.png")
    if not cv2.imwrite(str(tmp), img):
        raise OSError(f"could not write image {p}")
    os.replace(tmp, p)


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
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(_jsonable(obj), indent=2) + "\n")
    os.replace(tmp, p)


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
