"""Input validation and the conventions shared by the perception modules.

Every validator takes the argument's name first so that the ``ValueError`` it raises
names the argument the caller got wrong, and returns the array in the dtype the
perception code works in (so callers write ``flow = check_flow("flow", flow)``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "MIN_OBJECT_AREA_PX",
    "check_image",
    "check_flow",
    "check_labels",
    "check_mask",
    "check_map",
    "check_same_shape",
]


#: The smallest object the method segments, pixels: motion clusters, segments and
#: split-off parts of segments below it are dropped, and a verification push that loses
#: its flow over this much of the pile lost an object's worth. The rocks and grass
#: objects show >= ~1100 px at 800 x 600 (10th percentile); fragments of flow noise are
#: smaller, and each one kept costs a whole object's IoU when it holds its match. The
#: method's value is :attr:`nudgeseg.perception.loop.NudgeSegConfig.min_object_area_px`
#: (half of this, for thin objects); this is the default of the functions that take it.
MIN_OBJECT_AREA_PX = 800


def _describe(value: Any) -> str:
    """Short description of a value for error messages: type, dtype and shape."""
    if isinstance(value, np.ndarray):
        return f"array of dtype {value.dtype} and shape {value.shape}"
    return f"{type(value).__name__}"


def _check_shape(name: str, arr: np.ndarray, shape: tuple[int, int] | None) -> None:
    if shape is not None and tuple(arr.shape[:2]) != tuple(shape):
        raise ValueError(f"{name} must have spatial shape {tuple(shape)}, got {arr.shape[:2]}")


def check_image(name: str, img: Any, shape: tuple[int, int] | None = None) -> NDArray[np.uint8]:
    """Validate a monochrome camera image.

    Parameters
    ----------
    name : the argument's name, used in the error message.
    img : (H, W) uint8 grey levels, H, W > 0.
    shape : optional required (H, W).

    Returns
    -------
    The same array (no copy).

    Raises
    ------
    ValueError
        If ``img`` is not a non-empty 2-D uint8 array (of ``shape`` if given).
    """
    if not isinstance(img, np.ndarray):
        raise ValueError(f"{name} must be a (H, W) uint8 numpy array, got {_describe(img)}")
    if img.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (H, W) image, got shape {img.shape}")
    if img.dtype != np.uint8:
        raise ValueError(f"{name} must have dtype uint8, got {img.dtype}")
    if img.size == 0:
        raise ValueError(f"{name} must be non-empty, got shape {img.shape}")
    _check_shape(name, img, shape)
    return img


def check_flow(name: str, flow: Any, shape: tuple[int, int] | None = None) -> NDArray[np.float32]:
    """Validate a dense optical flow field.

    Parameters
    ----------
    name : the argument's name, used in the error message.
    flow : (H, W, 2) real array, ``(dx, dy)`` pixels; cast to float32.
    shape : optional required (H, W).

    Returns
    -------
    (H, W, 2) float32 C-contiguous flow (a copy only if a cast was needed).

    Raises
    ------
    ValueError
        On a wrong shape, a non-real dtype, or non-finite values (the message says how
        many).
    """
    if not isinstance(flow, np.ndarray):
        raise ValueError(f"{name} must be a (H, W, 2) numpy array, got {_describe(flow)}")
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"{name} must have shape (H, W, 2), got {flow.shape}")
    if flow.size == 0:
        raise ValueError(f"{name} must be non-empty, got shape {flow.shape}")
    return _finite_float32(name, flow, shape)


def _finite_float32(
    name: str, arr: np.ndarray, shape: tuple[int, int] | None
) -> NDArray[np.float32]:
    """``arr`` as a C-contiguous float32 array, if it is real, finite and of ``shape``."""
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{name} must have a real numeric dtype, got {arr.dtype}")
    _check_shape(name, arr, shape)
    out = np.ascontiguousarray(arr, dtype=np.float32)
    n_bad = int(np.count_nonzero(~np.isfinite(out)))
    if n_bad:
        raise ValueError(f"{name} has {n_bad} non-finite values (NaN or inf) of {out.size}")
    return out


def check_map(name: str, values: Any, shape: tuple[int, int] | None = None) -> NDArray[np.float32]:
    """Validate a finite real per-pixel map such as the flow uncertainty rho.

    Parameters
    ----------
    name : the argument's name, used in the error message.
    values : (H, W) real array; cast to float32.
    shape : optional required (H, W).

    Returns
    -------
    (H, W) float32 C-contiguous array.
    """
    if not isinstance(values, np.ndarray):
        raise ValueError(f"{name} must be a (H, W) numpy array, got {_describe(values)}")
    if values.ndim != 2 or values.size == 0:
        raise ValueError(f"{name} must be a non-empty 2-D (H, W) array, got shape {values.shape}")
    return _finite_float32(name, values, shape)


def check_mask(name: str, mask: Any, shape: tuple[int, int] | None = None) -> NDArray[np.bool_]:
    """Validate a boolean (H, W) mask; returns it as a bool array."""
    if not isinstance(mask, np.ndarray):
        raise ValueError(f"{name} must be a (H, W) bool numpy array, got {_describe(mask)}")
    if mask.ndim != 2 or mask.size == 0:
        raise ValueError(f"{name} must be a non-empty 2-D (H, W) array, got shape {mask.shape}")
    if mask.dtype != np.bool_:
        raise ValueError(f"{name} must have dtype bool, got {mask.dtype}")
    _check_shape(name, mask, shape)
    return mask


def check_labels(
    name: str, labels: Any, shape: tuple[int, int] | None = None
) -> NDArray[np.uint16]:
    """Validate a label image.

    Parameters
    ----------
    name : the argument's name, used in the error message.
    labels : (H, W) unsigned or non-negative integer array; 0 = background, 1..K segments.
    shape : optional required (H, W).

    Returns
    -------
    (H, W) uint16 labels (a copy only if a cast was needed).

    Raises
    ------
    ValueError
        On a wrong shape or dtype, negative labels (e.g. DBSCAN's -1 noise leaking out),
        or labels above 65535.
    """
    if not isinstance(labels, np.ndarray):
        raise ValueError(f"{name} must be a (H, W) uint16 numpy array, got {_describe(labels)}")
    if labels.ndim != 2 or labels.size == 0:
        raise ValueError(f"{name} must be a non-empty 2-D (H, W) array, got shape {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"{name} must have an integer dtype (uint16), got {labels.dtype}")
    _check_shape(name, labels, shape)
    if labels.dtype == np.uint16:
        return labels
    lo, hi = int(labels.min()), int(labels.max())
    if lo < 0:
        raise ValueError(f"{name} has negative labels (min {lo}); 0 is background, 1..K segments")
    if hi > np.iinfo(np.uint16).max:
        raise ValueError(f"{name} has labels up to {hi}, more than uint16 holds")
    return labels.astype(np.uint16)


def check_same_shape(**arrays: Any) -> tuple[int, int]:
    """Check that all given arrays share the same spatial (H, W) shape.

    Parameters
    ----------
    **arrays : name=array pairs; only ``shape[:2]`` is compared.

    Returns
    -------
    The common (H, W).

    Raises
    ------
    ValueError
        Naming each argument and its shape when they differ.
    """
    if not arrays:
        raise ValueError("check_same_shape needs at least one array")
    shapes = {k: tuple(np.shape(v)[:2]) for k, v in arrays.items()}
    for k, s in shapes.items():
        if len(s) < 2:
            raise ValueError(
                f"{k} must be at least 2-D (H, W, ...), got shape {np.shape(arrays[k])}"
            )
    distinct = set(shapes.values())
    if len(distinct) > 1:
        listing = ", ".join(f"{k} {s}" for k, s in shapes.items())
        raise ValueError(f"spatial shapes differ: {listing}")
    h, w = next(iter(distinct))
    return int(h), int(w)
