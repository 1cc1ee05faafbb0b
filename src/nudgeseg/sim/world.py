"""The simulated tabletop: a textured table, a settled pile of objects, a light, a camera
and a PID-servoed nudging probe, in MuJoCo.

The world knows nothing of perception. It offers named accessors (object poses, the
tool tip, the camera) so that no caller indexes ``qpos`` by hand.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import os
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from nudgeseg.geometry import CameraIntrinsics, TablePlane, look_at, project  # noqa: E402
from nudgeseg.sim import procedural  # noqa: E402
from nudgeseg.sim.objects import ObjectFolderError, ObjectGroup, ObjectPart  # noqa: E402
from nudgeseg.sim.render import OffscreenRenderer  # noqa: E402

# OpenCV camera axes (x right, y down, z forward) to MuJoCo's (x right, y up, -z forward).
_CV_TO_MJ = np.diag([1.0, -1.0, -1.0])


MAX_IMAGE_SIDE = 4096  # pixels; a side beyond this is refused before anything is rendered
MAX_IMAGE_PIXELS = 3840 * 2160  # a frame costs ~170 bytes a pixel over a trial (13 GB at 75 MP)


def _finite(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")


class SceneFault(RuntimeError):
    """A scene that is not usable: objects off the table or out of view, a pile that
    does not settle, or interpenetration at the start."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind = kind


@dataclass(frozen=True)
class CameraConfig:
    """The monochrome pinhole camera (the paper's 3 mm lens on a 1/3" sensor)."""

    width: int = 800  # image width, pixels
    height: int = 600  # image height, pixels
    hfov_deg: float = 77.0  # horizontal field of view, degrees
    distance_m: float | None = None  # distance from the pile centre, m (None: the object set's)
    tilt_deg: float = 30.0  # angle of the optical axis from the vertical, degrees
    azimuth_deg: float = -90.0  # direction from the pile to the camera in the table plane
    noise_std: float = 1.0  # Gaussian sensor noise, grey levels (0 = none)
    blur_px: float = 0.0  # horizontal motion-blur length, pixels (0 = none)

    def validate(self) -> None:
        """Raise ValueError naming the first bad value."""
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise ValueError(f"camera {name} must be an integer, got {value!r}")
        if self.width < 16 or self.height < 16:
            raise ValueError(f"camera size must be at least 16x16, got {self.width}x{self.height}")
        if max(self.width, self.height) > MAX_IMAGE_SIDE or (
            self.width * self.height > MAX_IMAGE_PIXELS
        ):
            raise ValueError(
                f"camera size {self.width}x{self.height} is too large: at most "
                f"{MAX_IMAGE_SIDE} pixels a side and {MAX_IMAGE_PIXELS} pixels (3840x2160)"
            )
        for name in ("hfov_deg", "tilt_deg", "azimuth_deg", "noise_std", "blur_px"):
            _finite(f"camera {name}", getattr(self, name))
        if self.distance_m is not None:
            _finite("camera distance_m", self.distance_m)
        if not 10.0 <= self.hfov_deg <= 150.0:
            raise ValueError(f"camera hfov_deg must be in [10, 150], got {self.hfov_deg}")
        if self.distance_m is not None and not self.distance_m > 0.05:
            raise ValueError(f"camera distance_m must exceed 0.05 m, got {self.distance_m}")
        if not 0.0 <= self.tilt_deg < 80.0:
            raise ValueError(
                f"camera tilt_deg must be in [0, 80) so the camera stays above the table, "
                f"got {self.tilt_deg}"
            )
        if self.noise_std < 0 or self.blur_px < 0:
            raise ValueError(
                f"noise_std and blur_px must be >= 0, got {self.noise_std}, {self.blur_px}"
            )
        if self.noise_std > 255:
            raise ValueError(
                f"camera noise_std must be at most 255 grey levels, got {self.noise_std}"
            )
        if self.blur_px > self.width:
            raise ValueError(
                f"camera blur_px must not exceed the image width {self.width}, got {self.blur_px}"
            )

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The camera's pinhole intrinsics."""
        return CameraIntrinsics.from_fov(self.width, self.height, self.hfov_deg)

    def viewing_pose(self, target: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Camera-to-world pose looking at ``target`` (default the table centre)."""
        tgt = np.zeros(3) if target is None else np.asarray(target, dtype=np.float64)
        dist = 0.42 if self.distance_m is None else self.distance_m
        t, a = np.deg2rad(self.tilt_deg), np.deg2rad(self.azimuth_deg)
        eye = tgt + dist * np.array([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])
        up = np.array([-np.cos(a), -np.sin(a), 0.0]) if self.tilt_deg < 1e-6 else (0.0, 0.0, 1.0)
        return look_at(eye, tgt, up)


@dataclass(frozen=True)
class WorldConfig:
    """Physics, pile and rendering settings of the tabletop."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    table_half_size_m: float = 1.0  # half side of the square table, metres
    pile_radius_m: float = 0.045  # objects are dropped within this radius of the centre
    timestep_s: float = 0.002  # physics step, seconds
    friction: float = 0.7  # sliding friction of objects and table
    settle_lin_vel: float = 0.005  # a pile is at rest below this speed, m/s
    settle_surface_vel: float = 0.005  # ... and this rotational surface speed, m/s
    settle_max_s: float = 4.0  # a pile that is not at rest after this long is a fault, s
    drop_interval_s: float = 0.35  # simulated time between dropping two objects, s
    sleep_tolerance: float = 0.01  # MuJoCo's sleep threshold on body velocity (0 = never)
    max_penetration_m: float = 0.002  # deeper initial contact is a fault, metres
    shadows: bool = True  # the key light casts shadows
    shadow_size: int = 1024  # shadow-map size, texels
    max_texture_size: int = 1024  # textures read from files are downsampled to this
    table_texture_seed: int = 7  # the table's procedural texture

    def validate(self) -> None:
        """Raise ValueError naming the first bad value."""
        self.camera.validate()
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float):
                _finite(f.name, value)
        if not 16 <= self.max_texture_size <= 16384:
            raise ValueError(
                f"max_texture_size must be in [16, 16384], got {self.max_texture_size}"
            )
        if not 0 <= self.shadow_size <= 16384:
            raise ValueError(f"shadow_size must be in [0, 16384], got {self.shadow_size}")
        if not self.table_half_size_m > self.pile_radius_m + 0.05:
            raise ValueError(f"table_half_size_m too small: {self.table_half_size_m}")
        if not 0 < self.timestep_s <= 0.01:
            raise ValueError(f"timestep_s must be in (0, 0.01], got {self.timestep_s}")
        if self.pile_radius_m <= 0:
            raise ValueError(f"pile_radius_m must be positive, got {self.pile_radius_m}")


@dataclass(frozen=True)
class Rendered:
    """A clean rendering from one camera pose, with its ground truth."""

    rgb: NDArray[np.uint8]  # (H, W, 3)
    gray: NDArray[np.uint8]  # (H, W) before sensor noise
    depth: NDArray[np.float32]  # (H, W) metres along the optical axis; inf off the scene
    labels: NDArray[np.uint16]  # (H, W) instance ids, 0 = table/background


TOOL_NAME = "nudge_tool"
TOOL_RADIUS_M = 0.007
TOOL_HALF_LENGTH_M = 0.05
# Rolling friction and a little free-joint damping (N s/m, N m s/rad): without them cans
# and round rocks roll off the table at the slightest push and piles take long to rest.
OBJECT_DAMPING = 3e-4
ROLLING_FRICTION_M = 0.004  # rolling friction (condim 6), metres
CONDIM = 6
PARK_POSITION = np.array([1.5, 1.5, 0.8])  # far outside any view of the table


def _add_part_geoms(spec: mujoco.MjSpec, body: mujoco.MjsBody, part: ObjectPart, tag: str) -> None:
    mesh = spec.add_mesh(name=f"mesh_{tag}")
    if part.mesh is not None:
        mesh.uservert = np.asarray(part.mesh.vertices, dtype=np.float64).ravel().tolist()
        mesh.userface = np.asarray(part.mesh.faces, dtype=np.int32).ravel().tolist()
        mesh.usertexcoord = np.asarray(part.mesh.texcoords, dtype=np.float64).ravel().tolist()
        # Smooth shading inside facets, sharp creases between them.
        mesh.usernormal = procedural.vertex_normals(part.mesh).astype(np.float64).ravel().tolist()
    else:
        assert part.mesh_file is not None
        mesh.file = str(part.mesh_file.resolve())
        mesh.scale = [part.scale] * 3
    geom = body.add_geom(
        name=f"geom_{tag}",
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=f"mesh_{tag}",
        pos=part.offset.tolist(),
        friction=[0.7, 0.01, ROLLING_FRICTION_M],
        condim=CONDIM,
    )
    if part.mass_kg is not None:
        geom.mass = part.mass_kg
    else:
        geom.density = part.density
    if part.texture is not None:
        tex = spec.add_texture(
            name=f"tex_{tag}",
            type=mujoco.mjtTexture.mjTEXTURE_2D,
            width=part.texture.shape[1],
            height=part.texture.shape[0],
            nchannel=3,
        )
        tex.data = np.ascontiguousarray(part.texture).tobytes()
        mat = spec.add_material(name=f"mat_{tag}", specular=0.0, shininess=0.0)
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"tex_{tag}"
        geom.material = f"mat_{tag}"
    else:
        geom.rgba = list(part.rgba)


_TABLE_TEXTURE_SIZE = 1024


@functools.lru_cache(maxsize=4)
def _table_texture_bytes(seed: int) -> bytes:
    """The RGB texels of the table top of ``seed``, made once per process: every scene of
    an evaluation has the same table, and making it costs 0.15 s."""
    rgb = procedural.table_texture(seed, size=_TABLE_TEXTURE_SIZE)
    return np.ascontiguousarray(rgb).tobytes()


def build_spec(groups: list[ObjectGroup], config: WorldConfig) -> mujoco.MjSpec:
    """The MuJoCo model of table, light, camera, tool and the given object groups."""
    spec = mujoco.MjSpec()
    spec.modelname = "nudgeseg_tabletop"
    spec.option.timestep = config.timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    # Resting objects sleep until something touches them. Without it MuJoCo's soft
    # contacts let a settled pile creep by 1-4 mm/s, which a camera sees as motion
    # (several pixels between two frames) although nothing was nudged.
    spec.option.enableflags |= mujoco.mjtEnableBit.mjENBL_SLEEP
    spec.option.sleep_tolerance = config.sleep_tolerance
    cam = config.camera
    spec.visual.global_.offwidth = max(cam.width, 64)
    spec.visual.global_.offheight = max(cam.height, 64)
    spec.visual.quality.shadowsize = config.shadow_size if config.shadows else 0
    spec.visual.quality.offsamples = 0
    # The headlight moves with the camera: keep it ambient only, so shading does not
    # change when the camera moves (brightness constancy holds for a fixed light).
    spec.visual.headlight.ambient = [0.4, 0.4, 0.4]
    spec.visual.headlight.diffuse = [0.0, 0.0, 0.0]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    spec.visual.map.znear = 0.01
    spec.stat.extent = 1.0
    spec.stat.center = [0.0, 0.0, 0.0]

    tex = spec.add_texture(
        name="table_tex",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        width=_TABLE_TEXTURE_SIZE,
        height=_TABLE_TEXTURE_SIZE,
        nchannel=3,
    )
    tex.data = _table_texture_bytes(config.table_texture_seed)
    mat = spec.add_material(name="table_mat", texuniform=True, texrepeat=[1.0, 1.0], specular=0.0)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "table_tex"
    h = config.table_half_size_m
    spec.worldbody.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[h, h, 0.01],
        material="table_mat",
        friction=[config.friction, 0.01, ROLLING_FRICTION_M],
        condim=CONDIM,
    )
    spec.worldbody.add_light(
        name="key",
        pos=[0.25, -0.15, 1.2],
        dir=[-0.2, 0.12, -1.0],
        castshadow=config.shadows,
        diffuse=[0.75, 0.75, 0.75],
        specular=[0.0, 0.0, 0.0],
        cutoff=60.0,
        exponent=1.0,
    )
    # The camera rides a mocap body: world-body cameras are static (and with sleeping
    # enabled MuJoCo does not recompute them), a mocap body is moved by setting its pose.
    rig = spec.worldbody.add_body(name="camera_rig", mocap=True)
    rig.add_camera(name="view", fovy=cam.intrinsics.vfov_deg)

    tool = spec.worldbody.add_body(name=TOOL_NAME, pos=[0.0, 0.0, 0.0], gravcomp=1.0)
    for axis, name in zip(np.eye(3), "xyz", strict=True):
        tool.add_joint(
            name=f"tool_{name}",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=axis.tolist(),
            damping=0.0,
            armature=0.01,
        )
    tool.add_geom(
        name="tool_probe",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        size=[TOOL_RADIUS_M, TOOL_HALF_LENGTH_M, 0.0],
        pos=[0.0, 0.0, TOOL_RADIUS_M + TOOL_HALF_LENGTH_M],
        mass=0.3,
        rgba=[0.15, 0.15, 0.18, 1.0],
        friction=[0.3, 0.005, 0.0001],
    )
    for name in "xyz":
        spec.add_actuator(
            name=f"tool_motor_{name}",
            target=f"tool_{name}",
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            ctrllimited=True,
            ctrlrange=[-1e3, 1e3],
        )

    for k, group in enumerate(groups):
        body = spec.worldbody.add_body(name=f"obj{k + 1}")
        body.add_freejoint(name=f"obj{k + 1}_free")
        body.first_joint().damping = [OBJECT_DAMPING, 0.0, 0.0]
        for p, part in enumerate(group.parts):
            _add_part_geoms(spec, body, part, f"{k + 1}_{p}")
    return spec


def _as_slice(index: NDArray[np.intp]) -> slice | NDArray[np.intp]:
    """``index`` as a slice if it is a run of consecutive integers, else itself."""
    first = int(index[0])
    if np.array_equal(index, np.arange(first, first + len(index))):
        return slice(first, first + len(index))
    return index


def _quat_mul(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def _axis_quat(axis: NDArray[np.float64], angle: float) -> NDArray[np.float64]:
    out = np.empty(4)
    mujoco.mju_axisAngle2Quat(out, np.asarray(axis, dtype=np.float64), float(angle))
    return out


def _rest_orientation(group: ObjectGroup, rng: np.random.Generator) -> NDArray[np.float64]:
    """A random resting orientation: one bounding-box axis (more likely the shortest)
    vertical, a small tilt and a random yaw, so boxes lie flat and cans stand or lie."""
    v = group.vertices()
    ext = v.max(0) - v.min(0)
    w = 1.0 / np.maximum(ext, 1e-3) ** 2
    up_axis = int(rng.choice(3, p=w / w.sum()))
    q = np.array([1.0, 0.0, 0.0, 0.0])
    if up_axis == 0:
        q = _axis_quat(np.array([0.0, 1.0, 0.0]), np.pi / 2)
    elif up_axis == 1:
        q = _axis_quat(np.array([1.0, 0.0, 0.0]), np.pi / 2)
    if rng.uniform() < 0.5:
        q = _quat_mul(_axis_quat(np.array([1.0, 0.0, 0.0]), np.pi), q)
    tilt_axis = np.append(rng.normal(size=2), 0.0)
    q = _quat_mul(_axis_quat(tilt_axis, rng.uniform(0, np.deg2rad(20))), q)
    return _quat_mul(_axis_quat(np.array([0.0, 0.0, 1.0]), rng.uniform(0, 2 * np.pi)), q)


def _lowest_point(group: ObjectGroup, quat: NDArray[np.float64]) -> float:
    """Lowest z of the group's vertices rotated by ``quat`` about the body origin."""
    r = np.empty(9)
    mujoco.mju_quat2Mat(r, quat)
    return float((group.vertices() @ r.reshape(3, 3).T)[:, 2].min())


class TabletopWorld:
    """A compiled tabletop with a settled pile.

    Use :func:`build_world` to make one from an object set and a seed.
    """

    def __init__(self, groups: list[ObjectGroup], config: WorldConfig, rng: np.random.Generator):
        config.validate()
        if not groups:
            raise ValueError("a scene needs at least one object, got 0")
        self.config = config
        self.groups = groups
        spec = build_spec(groups, config)
        try:
            self.model = spec.compile()
        except ValueError as exc:
            files = [str(p.mesh_file) for g in groups for p in g.parts if p.mesh_file is not None]
            raise ObjectFolderError(
                f"MuJoCo rejected the scene ({exc}); meshes involved: {files}"
            ) from exc
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.object_names = [f"obj{k + 1}" for k in range(len(groups))]
        self._body_ids = [m.body(n).id for n in self.object_names]
        self._free_qpos = [m.jnt_qposadr[m.joint(f"{n}_free").id] for n in self.object_names]
        self._free_dof = [m.jnt_dofadr[m.joint(f"{n}_free").id] for n in self.object_names]
        # The tool's three axes in qpos, qvel and ctrl. The servo reads and writes them
        # every physics step: slices when the axes are contiguous (they are, as built
        # here) are the cheapest to index.
        self._tool_q = _as_slice(np.array([m.jnt_qposadr[m.joint(f"tool_{a}").id] for a in "xyz"]))
        self._tool_v = _as_slice(np.array([m.jnt_dofadr[m.joint(f"tool_{a}").id] for a in "xyz"]))
        self._tool_u = _as_slice(np.array([m.actuator(f"tool_motor_{a}").id for a in "xyz"]))
        self._tool_geom = m.geom("tool_probe").id
        self._tool_body = int(m.geom_bodyid[self._tool_geom])
        self._cam_id = m.camera("view").id
        self._rig = int(m.body_mocapid[m.body("camera_rig").id])
        # geom id -> instance label (0 for table, tool, anything else)
        body_label = np.zeros(m.nbody, dtype=np.uint16)
        body_label[self._body_ids] = np.arange(1, len(groups) + 1, dtype=np.uint16)
        self._geom_label = np.append(body_label[m.geom_bodyid], np.uint16(0))
        # Bounding radii, asked at every settling check (their vertices are fixed).
        self._radii = [g.radius for g in groups]
        self._renderer: OffscreenRenderer | None = None
        self._owns_renderer = True  # False in a fork: the renderer is its parent's
        self.park_tool()
        self._drop_pile(rng)
        self.settle(max_s=config.settle_max_s, fault=True)
        self.check_on_table_and_in_view()

    # ------------------------------------------------------------------ accessors
    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Intrinsics of the scene camera."""
        return self.config.camera.intrinsics

    @property
    def table(self) -> TablePlane:
        """The table plane (z = 0)."""
        return TablePlane()

    @property
    def time(self) -> float:
        """Simulated time, seconds."""
        return float(self.data.time)

    def object_pose(self, name: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """World position ``(3,)`` and quaternion ``(4,)`` (w, x, y, z) of an object body."""
        b = self.model.body(name).id
        return self.data.xpos[b].copy(), self.data.xquat[b].copy()

    def set_object_pose(
        self, name: str, position: NDArray[np.float64], quat: NDArray[np.float64]
    ) -> None:
        """Put object ``name`` at rest at a world position and (w, x, y, z) quaternion."""
        self._set_object(self.object_names.index(name), position, quat)
        mujoco.mj_forward(self.model, self.data)

    def object_poses(self) -> NDArray[np.float64]:
        """``(K, 4, 4)`` world transforms of all object bodies, in label order 1..K."""
        out = np.tile(np.eye(4), (len(self._body_ids), 1, 1))
        for i, b in enumerate(self._body_ids):
            out[i, :3, :3] = self.data.xmat[b].reshape(3, 3)
            out[i, :3, 3] = self.data.xpos[b]
        return out

    def object_speeds(self) -> tuple[float, float]:
        """Largest linear speed (m/s) and largest rotational surface speed (angular speed
        times bounding radius, m/s) over all objects."""
        lin, surf = 0.0, 0.0
        qvel = self.data.qvel
        for d, radius in zip(self._free_dof, self._radii, strict=True):
            v = qvel[d : d + 6]
            lin = max(lin, float(np.linalg.norm(v[:3])))
            surf = max(surf, float(np.linalg.norm(v[3:])) * radius)
        return lin, surf

    def tool_tip(self) -> NDArray[np.float64]:
        """World position of the tool tip ``(3,)``."""
        return self.data.qpos[self._tool_q].copy()

    def tool_velocity(self) -> NDArray[np.float64]:
        """Tool tip velocity ``(3,)``, m/s."""
        return self.data.qvel[self._tool_v].copy()

    def tool_views(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Live views of the tool tip's position, velocity and motor forces in ``data``
        (three ``(3,)`` arrays that follow every step): the servo's per-step access."""
        views = (
            self.data.qpos[self._tool_q],
            self.data.qvel[self._tool_v],
            self.data.ctrl[self._tool_u],
        )
        if not all(
            np.shares_memory(v, b)
            for v, b in zip(views, (self.data.qpos, self.data.qvel, self.data.ctrl), strict=True)
        ):
            raise RuntimeError("the tool's joints and motors are not contiguous in the model")
        return views

    def set_tool_force(self, force: NDArray[np.float64] | list[float]) -> None:
        """Command the tool motors with a world-frame force ``(3,)``, newtons."""
        self.data.ctrl[self._tool_u] = force

    def place_tool(self, position: NDArray[np.float64]) -> None:
        """Put the tool tip at ``position`` at rest (transit through free space)."""
        self.data.qpos[self._tool_q] = position
        self.data.qvel[self._tool_v] = 0.0
        self.data.ctrl[self._tool_u] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def park_tool(self) -> None:
        """Move the tool out of every view of the table."""
        self.place_tool(PARK_POSITION)

    def tool_in_contact(self) -> bool:
        """Whether the tool touches any object now."""
        if self.data.ncon == 0:  # the common case, asked every step of a push
            return False
        return bool(np.any(self.data.contact.geom == self._tool_geom))

    def step(self, n: int = 1) -> None:
        """Advance physics by ``n`` steps."""
        mujoco.mj_step(self.model, self.data, nstep=n)

    # ------------------------------------------------------------------ pile
    def _drop_pile(self, rng: np.random.Generator) -> None:
        """Drop the objects one by one onto the pile and let each come to rest.

        Dropping one at a time from just above the pile makes a touching, occluding
        pile without the explosions of releasing interpenetrating or high-stacked
        objects together. The drop radius scales with the objects' size so YCB boxes
        pile as rocks do.
        """
        cfg = self.config
        radii = np.array(self._radii)
        spread = cfg.pile_radius_m * np.sqrt(max(1.0, float(np.median(radii)) / 0.03))
        # Objects not yet dropped wait far away on the (infinite) collision plane.
        for k, r in enumerate(radii):
            self._set_object(k, np.array([3.0 + 0.6 * k, 3.0, r + 0.01]), np.array([1.0, 0, 0, 0]))
        mujoco.mj_forward(self.model, self.data)
        step_s = cfg.drop_interval_s
        for k, group in enumerate(self.groups):
            ang, rad = rng.uniform(0, 2 * np.pi), spread * np.sqrt(rng.uniform())
            xy = rad * np.array([np.cos(ang), np.sin(ang)])
            quat = _rest_orientation(group, rng)
            lo = _lowest_point(group, quat)
            top = self._pile_top(xy, self._radii[k])
            pos = np.array([xy[0], xy[1], top - lo + 0.004])
            self._set_object(k, pos, quat)
            mujoco.mj_forward(self.model, self.data)
            worst = self._deepest_contact(self._body_ids[k])
            if worst < -cfg.max_penetration_m:
                raise SceneFault(
                    "interpenetration",
                    f"{self.object_names[k]} starts {-worst * 1000:.1f} mm inside another object",
                )
            self.settle(max_s=step_s)

    def _deepest_contact(self, body: int) -> float:
        """Signed distance of the deepest contact involving ``body`` (negative = inside)."""
        c = self.data.contact[: self.data.ncon]
        if len(c) == 0:
            return 0.0
        gb = self.model.geom_bodyid
        mine = (gb[c.geom1] == body) | (gb[c.geom2] == body)
        return float(c.dist[mine].min()) if np.any(mine) else 0.0

    def _set_object(self, k: int, pos: NDArray[np.float64], quat: NDArray[np.float64]) -> None:
        a, d = self._free_qpos[k], self._free_dof[k]
        self.data.qpos[a : a + 3] = pos
        self.data.qpos[a + 3 : a + 7] = quat
        self.data.qvel[d : d + 6] = 0.0

    def object_top_near(self, xy: NDArray[np.float64], radius: float) -> float:
        """Height above the table of the highest object surface under a vertical disc of
        ``radius`` at the table point ``xy``, metres (0 where no object is under it).

        Rays cast straight down from 1 m at the centre and at eight points of the rim;
        the tool and the table are not hit.
        """
        x, y = (float(v) for v in np.asarray(xy, dtype=np.float64)[:2])
        down = np.array([0.0, 0.0, -1.0])
        hit = np.zeros(1, dtype=np.int32)
        top = 0.0
        angles = np.linspace(0.0, 2 * np.pi, 8, endpoint=False)
        rim = radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        for dx, dy in np.vstack([np.zeros((1, 2)), rim]).tolist():
            dist = mujoco.mj_ray(
                self.model,
                self.data,
                np.array([x + dx, y + dy, 1.0]),
                down,
                None,
                False,  # static geoms (the table) are not hit
                self._tool_body,
                hit,
            )
            if dist >= 0:
                top = max(top, 1.0 - dist)
        return top

    def _pile_top(self, xy: NDArray[np.float64], radius: float) -> float:
        """Highest object point near ``xy`` (within ``radius`` plus the object's own)."""
        top = 0.0
        m, d = self.model, self.data
        for b in self._body_ids:
            for g in range(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b]):
                c, rb = d.geom_xpos[g], m.geom_rbound[g]
                if np.linalg.norm(c[:2] - xy) < radius + rb and abs(c[0]) < 2.0:
                    top = max(top, float(c[2] + rb))
        return top

    def settle(self, *, max_s: float, fault: bool = False) -> float:
        """Simulate until every object is at rest; return the simulated seconds it took.

        With ``fault`` a pile still moving after ``max_s`` raises :class:`SceneFault`.
        """
        cfg = self.config
        check_every = max(1, int(round(0.05 / cfg.timestep_s)))
        t0 = self.data.time
        calm = 0
        while self.data.time - t0 < max_s:
            self.step(check_every)
            lin, ang = self.object_speeds()
            calm = calm + 1 if (lin < cfg.settle_lin_vel and ang < cfg.settle_surface_vel) else 0
            if calm >= 3:
                return float(self.data.time - t0)
        if fault:
            lin, ang = self.object_speeds()
            raise SceneFault(
                "not-settled",
                f"pile still moving after {max_s:.1f} s (max speed {lin:.3f} m/s, "
                f"rotation {ang:.3f} m/s at the surface)",
            )
        return float(self.data.time - t0)

    def check_on_table_and_in_view(self, camera_pose: NDArray[np.float64] | None = None) -> None:
        """Raise :class:`SceneFault` if an object fell off the table or left the view."""
        h = self.config.table_half_size_m
        pose = self.config.camera.viewing_pose() if camera_pose is None else camera_pose
        intr = self.intrinsics
        for name, b in zip(self.object_names, self._body_ids, strict=True):
            p = self.data.xpos[b]
            if abs(p[0]) > h or abs(p[1]) > h or p[2] < -0.02:
                raise SceneFault(
                    "off-table", f"{name} fell off the table at {np.round(p, 3).tolist()}"
                )
            uv, z = project(p[None], intr, pose)
            if z[0] <= 0 or not (0 <= uv[0, 0] < intr.width and 0 <= uv[0, 1] < intr.height):
                raise SceneFault(
                    "out-of-view", f"{name} at {np.round(p, 3).tolist()} left the view"
                )

    # ------------------------------------------------------------------ camera and rendering
    def _set_camera(self, pose: NDArray[np.float64]) -> None:
        pose = np.asarray(pose, dtype=np.float64)
        if pose[2, 3] <= 0.0:
            raise ValueError(f"camera would be under the table: z = {pose[2, 3]:.3f} m")
        r_mj = pose[:3, :3] @ _CV_TO_MJ
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, r_mj.ravel())
        self.data.mocap_pos[self._rig] = pose[:3, 3]
        self.data.mocap_quat[self._rig] = quat
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def render(self, camera_pose: NDArray[np.float64], *, labels: bool = True) -> Rendered:
        """Render the scene from ``camera_pose`` (camera-to-world, OpenCV axes)."""
        self._set_camera(camera_pose)
        rgb, depth, geom_ids = self._offscreen().render(self.data, self._cam_id, labels=labels)
        far = 0.99 * self.model.vis.map.zfar * self.model.stat.extent
        depth = np.where(depth >= far, np.float32(np.inf), depth).astype(np.float32)
        lab = (
            self._geom_label[geom_ids]
            if geom_ids is not None
            else np.zeros(depth.shape, dtype=np.uint16)
        )
        gray = np.asarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), dtype=np.uint8)
        return Rendered(rgb=rgb, gray=gray, depth=depth, labels=lab)

    def sensor(self, gray: NDArray[np.uint8], rng: np.random.Generator) -> NDArray[np.uint8]:
        """Apply the camera's sensor model (motion blur, Gaussian noise) to a clean image."""
        cam = self.config.camera
        img = gray.astype(np.float32)
        if cam.blur_px > 0:
            n = max(1, int(round(cam.blur_px)))
            kernel = np.full((1, n), 1.0 / n, dtype=np.float32)
            img = np.asarray(cv2.filter2D(img, -1, kernel), dtype=np.float32)
        if cam.noise_std > 0:
            img = img + rng.normal(0.0, cam.noise_std, size=img.shape).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def _offscreen(self) -> OffscreenRenderer:
        if self._renderer is None:
            cam = self.config.camera
            self._renderer = OffscreenRenderer(self.model, cam.width, cam.height)
        return self._renderer

    def fork(self) -> TabletopWorld:
        """A world in this one's present state that shares its model and renderer:
        stepping, pushing or rendering the fork leaves this one as it is.

        The state is copied whole (``mj_copyData``: positions, velocities, contacts,
        warm starts, sleep), so a fork continues exactly as this world would: what it
        then simulates and renders is bit for bit what this world would have. Building
        and settling a scene costs 0.2-0.9 s and its renderer 0.1-0.2 s; evaluation
        runs several methods on one scene from forks of one settled world
        (:func:`nudgeseg.sim.scene.make_world` with ``reuse``). The model must not be
        changed while forks are in use, one thread at a time renders, and the parent is
        closed after its forks (closing a fork leaves the shared renderer open).
        """
        child = copy.copy(self)
        child.data = copy.copy(self.data)
        child._renderer = self._offscreen()
        child._owns_renderer = False
        return child

    def close(self) -> None:
        """Release the renderer (a fork leaves its parent's alone)."""
        if self._renderer is not None and self._owns_renderer:
            self._renderer.close()
        self._renderer = None


def build_world(
    groups_fn,  # noqa: ANN001  (callable rng -> list[ObjectGroup])
    *,
    seed: int,
    config: WorldConfig = WorldConfig(),
    max_attempts: int = 5,
    on_fault: str = "retry",
) -> tuple[TabletopWorld, list[str]]:
    """Build and settle a scene; on a :class:`SceneFault` retry with the next attempt's
    seed (``[seed, attempt]``) or raise, as ``on_fault`` says.

    Returns the world and the fault messages of the attempts that failed.
    """
    if on_fault not in ("retry", "raise"):
        raise ValueError(f"on_fault must be 'retry' or 'raise', got {on_fault!r}")
    faults: list[str] = []
    for attempt in range(max_attempts if on_fault == "retry" else 1):
        rng = np.random.default_rng([seed, attempt])
        groups = groups_fn(rng)
        try:
            return TabletopWorld(groups, config, rng), faults
        except SceneFault as exc:
            faults.append(f"seed {seed} attempt {attempt}: {exc}")
            if on_fault == "raise":
                raise
    raise SceneFault("gave-up", f"no usable scene after {max_attempts} attempts: {faults}")
