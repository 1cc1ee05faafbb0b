"""Which OpenGL back end MuJoCo renders with (``MUJOCO_GL``), chosen lazily.

``import mujoco`` raises on a ``MUJOCO_GL`` it does not know, so a bad value used to
break every command, even ``--help`` and ``report``, which render nothing. The command
line calls :func:`set_aside_unknown_value` before it imports anything of MuJoCo; the
commands that render call :func:`require_renderer` before any work, and only they fail,
naming the variable, its value and the values that work on this machine.

This module imports no MuJoCo at import time.
"""

from __future__ import annotations

import gc
import os
import platform
import subprocess
import sys

__all__ = [
    "CANDIDATES",
    "RendererUnavailable",
    "known_values",
    "require_renderer",
    "set_aside_unknown_value",
    "working_values",
]

CANDIDATES: tuple[str, ...] = ("egl", "osmesa", "glx", "glfw")
"""The headless or windowed back ends worth trying on Linux, the recommended one first."""

_DEFAULT = "egl"
_set_aside: str | None = None  # an unknown MUJOCO_GL value the command line set aside


class RendererUnavailable(ValueError):
    """``MUJOCO_GL`` names no back end that renders here (bad input: exit status 2)."""


def known_values() -> tuple[str, ...]:
    """The ``MUJOCO_GL`` values ``import mujoco`` accepts on this platform."""
    values: tuple[str, ...] = ("", "glfw", "enable", "enabled", "on", "true", "1")
    values += ("disable", "disabled", "off", "false", "0")
    system = platform.system()
    if system == "Linux":
        values += ("glx", "egl", "osmesa")
    elif system == "Windows":
        values += ("wgl",)
    elif system == "Darwin":
        values += ("cgl",)
    return values


def set_aside_unknown_value() -> str | None:
    """If ``MUJOCO_GL`` holds a value ``import mujoco`` would raise on, remember it and
    switch rendering off, so that commands which do not render still work.

    Returns the value set aside, or None.
    """
    global _set_aside
    value = os.environ.get("MUJOCO_GL")
    if value is None or value.lower().strip() in known_values():
        if value != "disable":  # not the value this function put there itself
            _set_aside = None
        return None
    _set_aside = value
    os.environ["MUJOCO_GL"] = "disable"
    return value


def _probe_here() -> str | None:
    """Make and free a tiny GL context in this process; the error, or None if it works."""
    # A context that failed half-way complains again when collected; that is noise here.
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _: None
    try:
        from mujoco import gl_context

        ctx = gl_context.GLContext(16, 16)  # type: ignore[attr-defined]
        try:
            ctx.make_current()
        finally:
            ctx.free()
    except Exception as exc:  # noqa: BLE001 - any failure means "does not render here"
        text = " ".join(f"{type(exc).__name__}: {exc}".split())
        return text.split(". ")[0].rstrip(":.")
    finally:
        gc.collect()
        sys.unraisablehook = hook
    return None


_PROBE = (
    "from mujoco import gl_context\nc = gl_context.GLContext(16, 16)\nc.make_current()\nc.free()\n"
)


def working_values(*, timeout_s: float = 30.0) -> list[str]:
    """The :data:`CANDIDATES` that make a GL context here, each tried in a fresh process."""
    ok = []
    for value in CANDIDATES:
        env = dict(os.environ, MUJOCO_GL=value)
        env.pop("PYOPENGL_PLATFORM", None)  # set by an earlier back end of this process
        try:
            done = subprocess.run(
                [sys.executable, "-c", _PROBE],
                env=env,
                capture_output=True,
                timeout=timeout_s,
                check=False,
            )
        except (OSError, subprocess.TimeoutExpired):
            continue
        if done.returncode == 0:
            ok.append(value)
    return ok


def _unavailable(value: str, why: str) -> RendererUnavailable:
    works = working_values()
    hint = (
        f"values that work here: {', '.join(works)} (e.g. MUJOCO_GL={works[0]})"
        if works
        else "no value works here (is an EGL or OSMesa driver installed?)"
    )
    return RendererUnavailable(f"MUJOCO_GL={value!r} cannot render: {why}; {hint}")


def require_renderer() -> None:
    """Check before any work that MuJoCo can render with ``MUJOCO_GL`` (default egl).

    Raises
    ------
    RendererUnavailable
        Naming ``MUJOCO_GL``, its value and the values that work on this machine.
    """
    if _set_aside is not None:
        raise _unavailable(_set_aside, f"not a value MuJoCo knows ({', '.join(CANDIDATES)})")
    os.environ.setdefault("MUJOCO_GL", _DEFAULT)
    value = os.environ["MUJOCO_GL"]
    why = _probe_here()
    if why is not None:
        raise _unavailable(value, why)
