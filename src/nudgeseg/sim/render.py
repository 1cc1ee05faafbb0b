"""Offscreen MuJoCo rendering of colour, metric depth and geom ids.

``mujoco.Renderer`` renders the scene once per output kind; a frame with labels then
costs three passes. Here colour and depth come from one pass (``mjr_readPixels`` reads
both buffers) and geom ids from a second, cheap, unlit segmentation pass.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import gl_context  # noqa: E402
from numpy.typing import NDArray  # noqa: E402


class OffscreenRenderer:
    """Renders an ``MjModel`` from a free camera into numpy arrays.

    Parameters
    ----------
    model : the compiled model; its offscreen buffer must be at least ``width x height``.
    width, height : image size in pixels.
    """

    def __init__(self, model: mujoco.MjModel, width: int, height: int) -> None:
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"image {width}x{height} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}"
            )
        self.model = model
        self.width, self.height = width, height
        self._gl = gl_context.GLContext(width, height)
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._zbuf = np.empty((height, width), dtype=np.float32)
        self._seg = np.empty((height, width, 3), dtype=np.uint8)

    def _update(self, data: mujoco.MjData, camera_id: int) -> None:
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = camera_id
        mujoco.mjv_updateScene(
            self.model,
            data,
            self._option,
            None,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL.value,
            self._scene,
        )

    def render(
        self, data: mujoco.MjData, camera_id: int, *, labels: bool = True
    ) -> tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.int32] | None]:
        """Render colour ``(H, W, 3)`` uint8, depth ``(H, W)`` float32 metres along the
        optical axis, and (if ``labels``) geom ids ``(H, W)`` int32 with -1 for none."""
        self._gl.make_current()
        self._update(data, camera_id)
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(self._rgb, self._zbuf, self._rect, self._ctx)
        rgb = np.flipud(self._rgb).copy()
        depth = self._linear_depth(np.flipud(self._zbuf))
        geom_ids = None
        if labels:
            flags = self._scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
            try:
                mujoco.mjr_render(self._rect, self._scene, self._ctx)
                mujoco.mjr_readPixels(self._seg, None, self._rect, self._ctx)
            finally:
                flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = False
                flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = False
            seg = np.flipud(self._seg).astype(np.int32)
            segid = seg[..., 0] + (seg[..., 1] << 8) + (seg[..., 2] << 16)
            # Seg id 0 is the background; geom g of the scene has seg id g.segid + 1.
            lut = np.full(self._scene.ngeom + 2, -1, dtype=np.int32)
            for g in self._scene.geoms[: self._scene.ngeom]:
                if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                    lut[g.segid + 1] = g.objid
            geom_ids = lut[np.clip(segid, 0, len(lut) - 1)]
        return rgb, depth, geom_ids

    def _linear_depth(self, zbuf: NDArray[np.float32]) -> NDArray[np.float32]:
        # Reverse-Z perspective depth back to metres, as mujoco.Renderer does.
        extent = self.model.stat.extent
        znear = np.float32(self.model.vis.map.znear * extent)
        zfar = np.float32(self.model.vis.map.zfar * extent)
        c = -(zfar + znear) / (zfar - znear)
        d = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c = np.float32(-0.5) * c - np.float32(0.5)
        d = np.float32(-0.5) * d
        return (d / (zbuf.astype(np.float64) + c)).astype(np.float32)

    def close(self) -> None:
        """Free the GL context (and leave whichever context was current as it was).

        ``MjrContext.free`` deletes its textures, buffers and framebuffers by their GL
        names in the *current* context, and every context numbers its objects from 1.
        Freed while another renderer's context was current, it deleted that renderer's
        offscreen framebuffer instead of its own, and from then on the other renderer
        read back its last image for every new frame: a scene closed (or garbage
        collected) while another was rendering froze the other's frames. So it is freed
        with its own context current, and the previous one is restored.
        """
        if self._gl is not None:
            with self._gl.as_current():
                self._ctx.free()
            self._gl.free()
            self._gl = None  # type: ignore[assignment]

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
