"""A MuJoCo-free robot for testing the NudgeSeg loop: textured blobs on a textured table.

The world is a flat, randomly textured table seen from straight above and ``K``
textured ellipses piled in contact in the middle of it. Frames are composited from
the table and the ellipses (later ellipses on top), plus Gaussian sensor noise.

- ``move_camera`` translates the camera parallel to the table. The table image shifts by
  ``-t * px_per_m`` pixels; the blobs, which stand out of the table towards the camera,
  shift ``(1 + parallax)`` times as much. That parallax is what makes the flow between
  the two views occlude along the pile's outline, which the active step looks for.
- ``nudge`` walks a tool disc from ``point_px`` along ``direction_px`` for
  ``distance_m * px_per_m`` pixels. The first blob it touches moves by the rest of the
  path and turns a little if the contact is off-centre; every blob touching a moving
  blob is pushed along the line of centres by ``transfer`` times the normal component
  of that motion (frictionless discs would pass it on fully), recursively.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from nudgeseg.geometry import CameraIntrinsics, pixel_to_table
from nudgeseg.robot.interface import Frame, NudgeReport


@dataclass
class Blob:
    """One textured ellipse, in table pixels of the home view."""

    centre: NDArray[np.float64]  # (2,) (u, v) at the home camera pose
    axes: tuple[float, float]  # semi-axes (a, b), pixels
    angle: float  # orientation of axis a, radians
    texture: NDArray[np.float32]  # (P, P) grey levels, centred on the blob


def _smooth_noise(
    rng: np.random.Generator, shape: tuple[int, int], sigma: float, mean: float, spread: float
) -> NDArray[np.float32]:
    """Noise with structure at ``sigma``, 3 and 9 times ``sigma``, so that it can be tracked
    at every level of a flow pyramid (fine noise alone averages out to flat)."""
    total = np.zeros(shape, np.float32)
    for scale, weight in ((1.0, 1.0), (3.0, 0.8), (9.0, 0.6)):
        n = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigma * scale)
        total += weight * n / (n.std() + 1e-9)
    total /= total.std() + 1e-9
    return (mean + spread * total).astype(np.float32)


class FakeRobot:
    """Implements :class:`nudgeseg.robot.interface.Robot` on a synthetic 2-D world.

    Parameters
    ----------
    n_blobs : number of blobs in the pile.
    size : (H, W) image size, pixels.
    seed : seed of the scene layout, textures and sensor noise.
    px_per_m : image scale on the table, pixels per metre.
    camera_height_m : height of the camera above the table, metres.
    parallax : extra relative image shift of the blobs under a camera translation.
    noise_sigma : standard deviation of the sensor noise, grey levels.
    transfer : fraction of the normal motion a blob passes on to a blob it touches.
    turn_gain : rotation per pixel of push per pixel of lever arm over radius^2.
    radius_range : range of the blobs' major semi-axis, pixels.
    """

    def __init__(
        self,
        *,
        n_blobs: int = 3,
        size: tuple[int, int] = (240, 320),
        seed: int = 0,
        px_per_m: float = 1000.0,
        camera_height_m: float = 0.3,
        parallax: float = 0.5,
        noise_sigma: float = 1.5,
        transfer: float = 0.7,
        turn_gain: float = 0.2,
        radius_range: tuple[float, float] = (24.0, 32.0),
    ) -> None:
        self.rng = np.random.default_rng(seed)
        self.h, self.w = size
        self.px_per_m = px_per_m
        self.parallax = parallax
        self.noise_sigma = noise_sigma
        self.transfer = transfer
        self.turn_gain = turn_gain
        f = px_per_m * camera_height_m
        self._intrinsics = CameraIntrinsics(
            self.w, self.h, f, f, (self.w - 1) / 2, (self.h - 1) / 2
        )
        self.camera_height_m = camera_height_m
        self.margin = 64
        self.table = _smooth_noise(
            self.rng, (self.h + 2 * self.margin, self.w + 2 * self.margin), 1.5, 90.0, 35.0
        )
        self.cam_px = np.zeros(2)  # camera translation so far, in table pixels (u, v)
        self.blobs = self._make_pile(n_blobs, radius_range)
        self.index = -1
        self.nudges: list[dict[str, object]] = []
        self._grid = np.indices((self.h, self.w), dtype=np.float32)[::-1]  # (u, v) maps

    # ------------------------------------------------------------------ the scene

    def _make_pile(self, n: int, radius_range: tuple[float, float]) -> list[Blob]:
        blobs: list[Blob] = []
        centre = np.array([(self.w - 1) / 2, (self.h - 1) / 2])
        tries = 0
        while len(blobs) < n:
            tries += 1
            if tries > 10000:
                raise RuntimeError("could not place the pile")
            a = float(self.rng.uniform(*radius_range))
            b = a * float(self.rng.uniform(0.75, 1.0))
            r_new = 0.5 * (a + b)
            if not blobs:
                c = centre.copy()
            else:
                other = blobs[int(self.rng.integers(len(blobs)))]
                phi = float(self.rng.uniform(0, 2 * np.pi))
                r_other = 0.5 * sum(other.axes)
                c = other.centre + (r_other + r_new) * 0.93 * np.array([np.cos(phi), np.sin(phi)])
            if any(
                np.linalg.norm(c - q.centre) < 0.88 * (r_new + 0.5 * sum(q.axes)) for q in blobs
            ):
                continue
            if not (60 < c[0] < self.w - 60 and 60 < c[1] < self.h - 60):
                continue
            p = int(2 * np.ceil(a) + 8)
            mean = float(self.rng.uniform(140, 210))
            tex = _smooth_noise(self.rng, (p, p), 1.2, mean, 30.0)
            blobs.append(Blob(c, (a, b), float(self.rng.uniform(0, np.pi)), tex))
        return blobs

    def _blob_image_centre(self, blob: Blob) -> NDArray[np.float64]:
        return blob.centre - (1.0 + self.parallax) * self.cam_px

    def _blob_mask_and_local(
        self, blob: Blob
    ) -> tuple[NDArray[np.bool_], NDArray[np.float32], NDArray[np.float32]]:
        q = self._blob_image_centre(blob)
        du = self._grid[0] - np.float32(q[0])
        dv = self._grid[1] - np.float32(q[1])
        ca, sa = np.float32(np.cos(blob.angle)), np.float32(np.sin(blob.angle))
        lx = ca * du + sa * dv
        ly = -sa * du + ca * dv
        a, b = blob.axes
        inside = (lx / a) ** 2 + (ly / b) ** 2 <= 1.0
        return inside, lx, ly

    def blob_masks(self) -> list[NDArray[np.bool_]]:
        """Unoccluded mask ``(H, W)`` of every blob in the current view."""
        return [self._blob_mask_and_local(b)[0] for b in self.blobs]

    def labels(self) -> NDArray[np.uint16]:
        """Ground-truth instance labels ``(H, W)`` of the current view; 0 is table."""
        out = np.zeros((self.h, self.w), np.uint16)
        for k, m in enumerate(self.blob_masks(), start=1):
            out[m] = k
        return out

    def render(self) -> NDArray[np.float32]:
        """The current view ``(H, W)`` without sensor noise, float grey levels."""
        m = self.margin
        img = cv2.remap(
            self.table,
            self._grid[0] + np.float32(self.cam_px[0] + m),
            self._grid[1] + np.float32(self.cam_px[1] + m),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT,
        )
        for blob in self.blobs:
            inside, lx, ly = self._blob_mask_and_local(blob)
            half = blob.texture.shape[0] / 2.0
            tex = cv2.remap(
                blob.texture,
                lx + np.float32(half),
                ly + np.float32(half),
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REFLECT,
            )
            img[inside] = tex[inside]
        return np.asarray(img, dtype=np.float32)

    def _frame(self) -> Frame:
        img = self.render()
        if self.noise_sigma > 0:
            img = img + self.noise_sigma * self.rng.standard_normal(img.shape).astype(np.float32)
        self.index += 1
        return Frame(
            image=np.clip(np.rint(img), 0, 255).astype(np.uint8),
            intrinsics=self._intrinsics,
            pose=self.pose,
            index=self.index,
        )

    @property
    def pose(self) -> NDArray[np.float64]:
        """Camera-to-world pose: looking straight down, image u along world x, v along -y."""
        pose = np.eye(4)
        pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
        pose[0, 3] = self.cam_px[0] / self.px_per_m
        pose[1, 3] = -self.cam_px[1] / self.px_per_m
        pose[2, 3] = self.camera_height_m
        return pose

    # ------------------------------------------------------------------ Robot API

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The camera's intrinsics."""
        return self._intrinsics

    def observe(self) -> Frame:
        """A frame from the current pose."""
        return self._frame()

    def move_camera(
        self,
        translation: NDArray[np.float64],
        rotation: NDArray[np.float64] | None = None,
    ) -> Frame:
        """Translate the camera parallel to the table (camera frame, metres)."""
        t = np.asarray(translation, dtype=np.float64).reshape(3)
        if abs(t[2]) > 1e-9:
            raise ValueError("translation: the fake camera only moves parallel to the table")
        if rotation is not None and not np.allclose(rotation, np.eye(3)):
            raise ValueError("rotation: the fake camera cannot rotate")
        self.cam_px = self.cam_px + t[:2] * self.px_per_m
        return self._frame()

    def _contact(
        self,
        moved: int,
        disp: NDArray[np.float64],
        masks: list[NDArray[np.bool_]],
        done: set[int],
        moves: dict[int, NDArray[np.float64]],
    ) -> None:
        """Pass the motion ``disp`` of blob ``moved`` on to the blobs touching it."""
        grown = cv2.dilate(masks[moved].astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        cm = self._blob_image_centre(self.blobs[moved])
        for j, mj in enumerate(masks):
            if j in done or not (grown & mj).any():
                continue
            n = self._blob_image_centre(self.blobs[j]) - cm
            n /= np.linalg.norm(n)
            push = self.transfer * float(disp @ n)
            if push <= 0.25:
                continue
            done.add(j)
            moves[j] = push * n
            self._contact(j, push * n, masks, done, moves)

    def nudge(
        self,
        point_px: NDArray[np.float64],
        direction_px: NDArray[np.float64],
        distance_m: float,
    ) -> NudgeReport:
        """Push the tool from ``point_px`` along ``direction_px`` for ``distance_m``."""
        p = np.asarray(point_px, dtype=np.float64).reshape(2)
        d = np.asarray(direction_px, dtype=np.float64).reshape(2)
        d = d / np.linalg.norm(d)
        length = float(distance_m) * self.px_per_m
        masks = self.blob_masks()
        top = np.zeros((self.h, self.w), np.int32)  # topmost blob index + 1
        for k, m in enumerate(masks, start=1):
            top[m] = k
        tool = cv2.dilate(
            (top > 0).astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
        )
        hit, s_hit = -1, 0.0
        for s in np.arange(0.0, length + 1e-9, 0.5):
            u, v = np.rint(p + s * d).astype(int)
            if 0 <= u < self.w and 0 <= v < self.h and tool[v, u]:
                # The blob whose pixels are nearest to the tool tip.
                win = top[max(v - 3, 0) : v + 4, max(u - 3, 0) : u + 4]
                ids = win[win > 0]
                if ids.size:
                    hit, s_hit = int(np.bincount(ids).argmax()) - 1, float(s)
                    break
        moves: dict[int, NDArray[np.float64]] = {}
        if hit >= 0:
            disp = (length - s_hit) * d
            moves[hit] = disp
            blob = self.blobs[hit]
            lever = (p + s_hit * d) - self._blob_image_centre(blob)
            r2 = (0.5 * sum(blob.axes)) ** 2
            turn = self.turn_gain * float(lever[0] * disp[1] - lever[1] * disp[0]) / r2
            blob.angle += float(np.clip(turn, -0.15, 0.15))
            self._contact(hit, disp, masks, {hit}, moves)
            for k, shift in moves.items():
                self.blobs[k].centre = self.blobs[k].centre + shift
        self.nudges.append({"point": p, "direction": d, "hit": hit, "moves": moves})
        frame = self._frame()
        ends = pixel_to_table(np.stack([p, p + length * d]), self._intrinsics, self.pose)
        return NudgeReport(
            frame=frame,
            start_world=ends[0],
            end_world=ends[1],
            contact=hit >= 0,
            tracking_error_m=0.0,
            pushed_m=(length - s_hit) / self.px_per_m if hit >= 0 else 0.0,
        )
