"""Properties of the simulated tabletop that must hold for every object set."""

from __future__ import annotations

import dataclasses
import gc
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from nudgeseg.geometry import pixel_to_table
from nudgeseg.robot.interface import Robot
from nudgeseg.robot.sim_robot import SimRobot
from nudgeseg.sim.objects import ObjectFolderError, scan_object_folder
from nudgeseg.sim.scene import make_world
from nudgeseg.sim.world import CameraConfig, SceneFault, TabletopWorld, WorldConfig

SMALL = WorldConfig(camera=CameraConfig(width=320, height=240, noise_std=0.0))


def _world(
    objects: str = "rocks", seed: int = 3, config: WorldConfig = SMALL, **kw
) -> TabletopWorld:
    world, _ = make_world(objects, seed, config=config, **kw)
    return world


@pytest.fixture(scope="module")
def rocks_robot() -> SimRobot:
    return SimRobot(_world("rocks", 3), "arm", seed=0)


def _warp(image: np.ndarray, flow: np.ndarray) -> np.ndarray:
    h, w = flow.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    return cv2.remap(image, xx + flow[..., 0], yy + flow[..., 1], cv2.INTER_LINEAR)


def test_sim_robot_implements_the_robot_interface(rocks_robot: SimRobot) -> None:
    assert isinstance(rocks_robot, Robot)


def test_ground_truth_flow_warps_frame1_onto_frame0(rocks_robot: SimRobot) -> None:
    r = rocks_robot
    f0 = r.observe()
    f1 = r.move_camera(np.array([0.02, 0.005, 0.0]))
    flow, valid = r.oracle.flow(f0.index, f1.index)
    assert flow.shape == (240, 320, 2) and flow.dtype == np.float32
    assert valid.mean() > 0.8
    # Pixels whose 3x3 neighbourhood is valid and textured.
    inner = cv2.erode(valid.astype(np.uint8), np.ones((3, 3))) > 0
    grad = cv2.Laplacian(f0.image.astype(np.float32), cv2.CV_32F)
    textured = inner & (np.abs(grad) > 2)
    warped = _warp(f1.image, flow).astype(np.float32)
    err = np.abs(warped - f0.image)[textured].mean()
    no_motion = np.abs(f1.image.astype(np.float32) - f0.image)[textured].mean()
    assert err < 4.0, err
    assert no_motion > 5 * err, (err, no_motion)
    # Object pixels too, not only the table.
    obj = textured & (r.oracle.labels(f0.index) > 0)
    assert obj.sum() > 200
    # Object textures are fine-grained and minified (mip-mapped) differently from two
    # viewpoints, so their residual is larger than the table's, still far below no motion.
    obj_err = np.abs(warped - f0.image)[obj].mean()
    obj_still = np.abs(f1.image.astype(np.float32) - f0.image)[obj].mean()
    assert obj_err < 10.0 and obj_err < 0.25 * obj_still, (obj_err, obj_still)


def test_labels_agree_with_object_poses(rocks_robot: SimRobot) -> None:
    r = rocks_robot
    f = r.observe()
    labels, depth = r.oracle.labels(f.index), r.oracle.depth(f.index)
    poses = r.oracle.object_poses(f.index)
    pose = r.oracle.camera_pose(f.index)
    k = r.intrinsics
    v, u = np.nonzero(labels > 0)
    z = depth[v, u].astype(np.float64)
    pc = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], 1)
    pw = pc @ pose[:3, :3].T + pose[:3, 3]
    lab = labels[v, u].astype(int)
    assert set(np.unique(lab)) <= set(range(1, len(r.world.groups) + 1))
    for i, g in enumerate(r.world.groups, start=1):
        d = np.linalg.norm(pw[lab == i] - poses[i - 1, :3, 3], axis=1)
        if d.size:
            assert d.max() < g.radius + 0.003, (i, d.max(), g.radius)
    # Table pixels lie on the table plane.
    tv, tu = np.nonzero((labels == 0) & np.isfinite(depth))
    zt = depth[tv, tu].astype(np.float64)
    pt = np.stack([(tu - k.cx) / k.fx * zt, (tv - k.cy) / k.fy * zt, zt], 1) @ pose[:3, :3].T
    assert np.abs(pt[:, 2] + pose[2, 3]).max() < 0.002


def _push_target(robot: SimRobot, label: int) -> tuple[np.ndarray, np.ndarray]:
    """An image point outside object ``label`` and a direction through its centre."""
    f = robot.observe()
    mask = robot.oracle.labels(f.index) == label
    v, u = np.nonzero(mask)
    c = np.array([u.mean(), v.mean()])
    d = np.array([1.0, 0.0])
    width = u.max() - u.min()
    return c - d * (0.5 * width + 12), d


def test_nudge_moves_the_touched_object_and_not_the_table() -> None:
    world = _world("rocks", 5)
    robot = SimRobot(world, "arm", seed=1)
    before = world.object_poses().copy()
    f0 = robot.observe()
    labels0 = robot.oracle.labels(f0.index)
    areas = np.bincount(labels0.ravel(), minlength=len(world.groups) + 1)
    # The leftmost object: its push path from the left is free of other objects.
    cols = [np.nonzero(labels0 == i)[1].min() if areas[i] else 10**6 for i in range(1, len(areas))]
    target = int(np.argmin(cols)) + 1
    point, direction = _push_target(robot, target)
    rep = robot.nudge(point, direction, 0.04)
    assert rep.contact
    # The tool was driven the commanded distance beyond its first contact.
    assert rep.pushed_m == pytest.approx(0.04, abs=1e-3)
    # A push away from the pile, from outside it, touches nothing and pushes nothing.
    miss = robot.nudge(np.array([20.0, 20.0]), np.array([-1.0, 0.0]), 0.01)
    assert not miss.contact and miss.pushed_m == 0.0
    after = world.object_poses()
    moved = np.linalg.norm(after[:, :3, 3] - before[:, :3, 3], axis=1)
    assert moved[target - 1] > 0.01, moved
    flow, valid = robot.oracle.flow(rep.frame.index - 1, rep.frame.index)
    table = valid & (robot.oracle.labels(rep.frame.index - 1) == 0)
    assert np.abs(flow[table]).max() < 1e-3
    # Table pixels far from the pile look the same (no noise in this config).
    far = (
        cv2.erode(
            (robot.oracle.labels(rep.frame.index - 1) == 0).astype(np.uint8), np.ones((41, 41))
        )
        > 0
    )
    prev_img = robot.oracle.truth(rep.frame.index - 1)
    assert prev_img is not None
    diff = np.abs(rep.frame.image.astype(int) - f0.image.astype(int))[far]
    assert diff.mean() < 1.0


def test_a_push_from_a_support_pushes_that_much_higher() -> None:
    """support_height_m lifts the start onto a higher plane and the tool pushes above
    it: 10 cm up, a push across the rocks (lower than that) touches nothing, while the
    same push from the table does."""
    world = _world("rocks", 5)
    robot = SimRobot(world, "arm", seed=1)
    labels0 = robot.oracle.labels(robot.observe().index)
    areas = np.bincount(labels0.ravel(), minlength=len(world.groups) + 1)
    cols = [np.nonzero(labels0 == i)[1].min() if areas[i] else 10**6 for i in range(1, len(areas))]
    target = int(np.argmin(cols)) + 1
    point, direction = _push_target(robot, target)
    before = world.object_poses().copy()
    high = robot.nudge(point, direction, 0.01, support_height_m=0.10)
    assert not high.contact and high.pushed_m == 0.0
    assert high.start_world[2] == pytest.approx(0.112, abs=0.004)  # 12 mm above the plane
    assert np.allclose(world.object_poses()[:, :3, 3], before[:, :3, 3], atol=1e-4)
    low = robot.nudge(point, direction, 0.01)
    assert low.contact and low.start_world[2] == pytest.approx(0.012, abs=0.004)
    with pytest.raises(ValueError, match="support_height_m"):
        robot.nudge(point, direction, 0.01, support_height_m=0.5)


def test_glued_pair_moves_as_one_rigid_body() -> None:
    world = _world("grassmoss", 4)
    glued = [i for i, g in enumerate(world.groups, start=1) if g.glued]
    assert glued, "grassmoss scenes always hold at least one glued pair"
    robot = SimRobot(world, "arm", seed=2)
    target = glued[0]
    m = world.model
    g0, g1 = m.geom(f"geom_{target}_0").id, m.geom(f"geom_{target}_1").id

    def relative() -> np.ndarray:
        d = world.data
        r0 = d.geom_xmat[g0].reshape(3, 3)
        return r0.T @ (d.geom_xpos[g1] - d.geom_xpos[g0])

    rel0 = relative()
    pos0 = world.object_pose(f"obj{target}")[0]
    point, direction = _push_target(robot, target)
    robot.nudge(point, direction, 0.05)
    assert np.linalg.norm(world.object_pose(f"obj{target}")[0] - pos0) > 0.005
    np.testing.assert_allclose(relative(), rel0, atol=1e-9)
    # One ground-truth instance for the pair.
    labels = robot.oracle.labels(robot.oracle.num_frames - 1)
    assert m.geom_bodyid[g0] == m.geom_bodyid[g1]
    assert np.count_nonzero(labels == target) > 0


def test_same_seed_gives_identical_frames_and_ground_truth() -> None:
    cfg = dataclasses.replace(SMALL, camera=dataclasses.replace(SMALL.camera, noise_std=1.0))
    runs = []
    for _ in range(2):
        robot = SimRobot(_world("rocks", 11, cfg), "quadrotor", seed=4)
        f0 = robot.observe()
        f1 = robot.move_camera(np.array([0.02, 0.0, 0.0]))
        runs.append((f0.image, f1.image, robot.oracle.labels(1), robot.oracle.flow(0, 1)[0]))
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)
    other = SimRobot(_world("rocks", 12, cfg), "arm", seed=4).observe()
    assert not np.array_equal(other.image, runs[0][0])


@pytest.mark.parametrize("objects", ["rocks", "grassmoss", "ycb", "ycb-attached"])
def test_every_object_set_gives_finite_observations(objects: str, ycb_dir: Path) -> None:
    world = _world(objects, 2, ycb_dir=ycb_dir)
    lo, hi = {"rocks": (5, 7), "grassmoss": (5, 8), "ycb": (5, 9), "ycb-attached": (4, 8)}[objects]
    n_parts = sum(len(g.parts) for g in world.groups)
    assert lo <= n_parts <= hi
    if objects in ("grassmoss", "ycb-attached"):
        assert any(g.glued for g in world.groups)
    robot = SimRobot(world, "arm", seed=0)
    f = robot.observe()
    assert f.image.shape == (240, 320) and f.image.dtype == np.uint8
    labels, depth = robot.oracle.labels(f.index), robot.oracle.depth(f.index)
    assert labels.dtype == np.uint16 and depth.dtype == np.float32
    assert np.isfinite(depth[labels > 0]).all()
    visible = np.unique(labels[labels > 0])
    assert len(visible) >= len(world.groups) - 1
    assert f.intrinsics.width == 320 and f.pose.shape == (4, 4)
    world.close()


def test_quadrotor_frames_drift_but_report_the_viewing_pose() -> None:
    robot = SimRobot(_world("rocks", 3), "quadrotor", seed=0)
    a, b = robot.observe(), robot.observe()
    np.testing.assert_array_equal(a.pose, b.pose)
    true_a, true_b = robot.oracle.camera_pose(a.index), robot.oracle.camera_pose(b.index)
    assert 1e-4 < np.linalg.norm(true_a[:3, 3] - true_b[:3, 3]) < 0.03


def test_table_mapping_inverts_projection(rocks_robot: SimRobot) -> None:
    f = rocks_robot.observe()
    from nudgeseg.geometry import project

    pts = pixel_to_table(
        np.array([[10.0, 200.0], [160.0, 120.0], [300.0, 20.0]]), f.intrinsics, f.pose
    )
    assert np.allclose(pts[:, 2], 0.0)
    uv, _ = project(pts, f.intrinsics, f.pose)
    np.testing.assert_allclose(uv, [[10.0, 200.0], [160.0, 120.0], [300.0, 20.0]], atol=1e-6)


# ----------------------------------------------------------------------------- bad input


def test_bad_configuration_fails_with_the_value_named(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at least 1"):
        make_world("rocks", 0, count=0, config=SMALL)
    with pytest.raises(ValueError, match="unknown object set 'marbles'"):
        make_world("marbles", 0, config=SMALL)
    with pytest.raises(ValueError, match="tilt_deg"):
        make_world("rocks", 0, config=WorldConfig(camera=CameraConfig(tilt_deg=95.0)))
    with pytest.raises(ObjectFolderError, match="does not exist"):
        make_world(str(tmp_path / "missing"), 0, config=SMALL)
    robot = SimRobot(_world("rocks", 3), "arm", seed=0)
    with pytest.raises(ValueError, match="under the table"):
        robot.move_camera(np.array([0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="unknown robot"):
        SimRobot(robot.world, "hexapod")
    with pytest.raises(ValueError, match="distance_m"):
        robot.nudge(np.array([160.0, 120.0]), np.array([1.0, 0.0]), -0.1)


def _write_object(folder: Path, name: str, mesh: str, texture: bytes | None = None) -> None:
    sub = folder / name
    sub.mkdir(parents=True)
    (sub / "m.obj").write_text(mesh)
    meta = {"mesh": "m.obj", "scale": 1.0}
    if texture is not None:
        (sub / "t.png").write_bytes(texture)
        meta["texture"] = "t.png"
    (sub / "object.json").write_text(json.dumps(meta))


CUBE = "\n".join(
    [f"v {x} {y} {z}" for x in (-0.02, 0.02) for y in (-0.02, 0.02) for z in (-0.02, 0.02)]
    + ["f 1 2 4 3", "f 5 7 8 6", "f 1 5 6 2", "f 3 4 8 7", "f 1 3 7 5", "f 2 6 8 4"]
)


def test_broken_object_folders_name_the_file(tmp_path: Path) -> None:
    _write_object(tmp_path / "a", "cube", CUBE, texture=b"not a png at all")
    with pytest.raises(ObjectFolderError, match=r"t\.png: texture will not load"):
        make_world(str(tmp_path / "a"), 0, config=SMALL, count=1)
    _write_object(tmp_path / "b", "flat", "v 0 0 0\nv 1 0 0\nf 1 2 1\n")
    with pytest.raises(ObjectFolderError, match=r"m\.obj: an \.obj mesh needs at least 4"):
        make_world(str(tmp_path / "b"), 0, config=SMALL, count=1)
    (tmp_path / "c" / "empty").mkdir(parents=True)
    with pytest.raises(ObjectFolderError, match="no mesh"):
        scan_object_folder(tmp_path / "c")
    sub = tmp_path / "d" / "msh"
    sub.mkdir(parents=True)
    (sub / "x.msh").write_bytes(b"\x05\x00\x00\x00" * 3)
    with pytest.raises(ObjectFolderError, match=r"x\.msh"):
        make_world(str(tmp_path / "d"), 0, config=SMALL, count=1)


def test_user_object_folder_builds_a_scene(tmp_path: Path) -> None:
    for i in range(3):
        _write_object(tmp_path, f"cube{i}", CUBE)
    world = _world(str(tmp_path), 0, count=3)
    assert len(world.groups) == 3


def test_scene_faults_are_detected_and_reported() -> None:
    quick = dataclasses.replace(SMALL, settle_max_s=0.01, drop_interval_s=0.0)
    with pytest.raises(SceneFault, match="not-settled"):
        make_world("rocks", 1, config=quick, on_fault="raise")
    # With retries the faults are reported and, when every attempt fails, it gives up.
    with pytest.raises(SceneFault, match="gave-up"):
        make_world("rocks", 1, config=quick, max_attempts=2)
    world = _world("rocks", 3)
    world.set_object_pose("obj1", np.array([1.5, 0.0, 0.05]), np.array([1.0, 0.0, 0.0, 0.0]))
    with pytest.raises(SceneFault, match="off-table"):
        world.check_on_table_and_in_view()
    world.set_object_pose("obj1", np.array([0.5, 0.5, 0.03]), np.array([1.0, 0.0, 0.0, 0.0]))
    with pytest.raises(SceneFault, match="out-of-view"):
        world.check_on_table_and_in_view()


def test_interpenetration_at_start_is_a_fault(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(TabletopWorld, "_pile_top", lambda self, xy, r: -0.01)
    monkeypatch.setattr("nudgeseg.sim.world._lowest_point", lambda group, quat: 0.0)
    with pytest.raises(SceneFault, match="interpenetration"):
        make_world("rocks", 1, config=SMALL, on_fault="raise")


def test_the_probe_advances_until_it_touches_an_object_well_beyond_the_start() -> None:
    """A guarded move: started 15 cm short of the leftmost object, the push still reaches
    it (an image point lifted to the table lies behind a tall object by up to ~27 cm)."""
    from nudgeseg.sim.tool import EMBODIMENTS, nudge

    world = _world("rocks", 5)
    centres = world.object_poses()[:, :3, 3]
    k = int(np.argmin(centres[:, 0]))
    start = centres[k, :2] - np.array([0.15, 0.0])
    push = nudge(
        world,
        start,
        np.array([1.0, 0.0]),
        0.005,
        config=EMBODIMENTS["arm"],
        rng=np.random.default_rng(0),
    )
    assert push.contact
    assert push.end[0] - push.start[0] > 0.10  # it travelled the gap before the contact
    assert push.pushed_m == pytest.approx(0.005, abs=1e-3)


def test_object_top_near_is_the_height_of_what_lies_under_the_disc() -> None:
    """Rays down from above: over the pile's highest object a height above a centimetre
    and no higher than the top of its geoms' bounding spheres; 0 over bare table."""
    world = _world("rocks", 5)
    poses = world.object_poses()
    k = int(np.argmax(poses[:, 2, 3]))
    xy = poses[k, :2, 3]
    top = world.object_top_near(xy, 0.01)
    highest = max(
        float(world.data.geom_xpos[g][2] + world.model.geom_rbound[g])
        for g in range(world.model.ngeom)
        if world.model.geom_bodyid[g] == world._body_ids[k]
    )
    assert 0.01 < top <= highest  # a rock is a centimetre or more tall
    assert world.object_top_near(xy + np.array([0.5, 0.0]), 0.01) == 0.0  # bare table


def test_the_lift_ends_clear_of_the_objects_instead_of_at_the_approach_height() -> None:
    """A nudge over bare table lifts 2 cm instead of the 16 cm of the approach height:
    1.75 s less simulated time, and no object moves either way."""
    from nudgeseg.sim.tool import EMBODIMENTS, nudge

    arm = EMBODIMENTS["arm"]
    seconds = []
    for clearance in (arm.lift_clearance_m, arm.approach_height_m):
        world = _world("rocks", 5)
        before = world.object_poses()
        push = nudge(
            world,
            np.array([0.5, 0.5]),
            np.array([1.0, 0.0]),
            0.005,
            config=dataclasses.replace(arm, lift_clearance_m=clearance, max_approach_m=0.02),
            rng=np.random.default_rng(0),
        )
        assert not push.contact
        np.testing.assert_allclose(world.object_poses(), before, atol=1e-6)
        seconds.append(push.sim_seconds)
    short, full = seconds
    assert full - short == pytest.approx((0.16 - 0.02) / (2 * arm.speed_m_s), abs=0.01)


def test_a_fork_continues_exactly_as_its_parent_would_and_leaves_it_alone() -> None:
    from nudgeseg.sim.tool import EMBODIMENTS, nudge

    def push_and_look(world: TabletopWorld) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        centres = world.object_poses()[:, :3, 3]
        start = centres.mean(axis=0)[:2] - np.array([0.08, 0.0])
        cfg, rng = EMBODIMENTS["arm"], np.random.default_rng(0)
        nudge(world, start, np.array([1.0, 0.2]), 0.02, config=cfg, rng=rng)
        world.settle(max_s=2.0)
        seen = world.render(world.config.camera.viewing_pose())
        return world.object_poses(), seen.gray, seen.labels

    parent = _world("rocks", 5)
    before = parent.object_poses()
    first, second = parent.fork(), parent.fork()
    a, b = push_and_look(first), push_and_look(second)
    assert not np.array_equal(a[0], before)  # the push moved something in the fork
    assert np.array_equal(parent.object_poses(), before)  # ... and nothing in the parent
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y)
    first.close()  # a fork leaves the shared renderer open
    assert np.array_equal(push_and_look(parent)[1], a[1])  # the parent itself, last
    fresh = push_and_look(_world("rocks", 5))  # and a world built anew agrees
    for x, y in zip(a, fresh, strict=True):
        assert np.array_equal(x, y)


def test_reused_scenes_are_built_once_per_process(monkeypatch: pytest.MonkeyPatch) -> None:
    from nudgeseg.sim import scene

    builds: list[int] = []
    real = scene.build_world
    monkeypatch.setattr(scene, "_scenes", type(scene._scenes)())
    monkeypatch.setattr(
        scene, "build_world", lambda *a, **k: builds.append(k["seed"]) or real(*a, **k)
    )
    w1, _ = make_world("rocks", 5, config=SMALL, reuse=True)
    w2, _ = make_world("rocks", 5, config=SMALL, reuse=True)
    assert builds == [5] and w1 is not w2 and w1.data is not w2.data
    assert np.array_equal(w1.object_poses(), w2.object_poses())
    for seed in (6, 7):  # more scenes than the cache holds push the first one out
        make_world("rocks", seed, config=SMALL, reuse=True)
    make_world("rocks", 5, config=SMALL, reuse=True)
    make_world("rocks", 5, config=SMALL)  # without reuse: always built
    assert builds == [5, 6, 7, 5, 5] and len(scene._scenes) == scene.SCENE_CACHE_SIZE


class _ArrayServo:
    """The PID law of :class:`nudgeseg.sim.tool.PIDServo` written on numpy 3-vectors, as
    it was before the servo moved onto Python floats (the reference it must equal)."""

    @staticmethod
    def advance(servo, target, tip):  # type: ignore[no-untyped-def]
        """One step from the state read afresh (``tip`` unused); the new tip position."""
        w, cfg = servo.world, servo.config
        dt = w.config.timestep_s
        target = np.asarray(target, dtype=np.float64)
        if cfg.hover_amplitude_m > 0:
            target = target + servo._disturbance(w.time)
        e = target - w.tool_tip()
        integral = np.minimum(np.maximum(np.asarray(servo._integral) + e * dt, -0.01), 0.01)
        servo._integral = integral.tolist()
        f = cfg.kp * e + cfg.ki * integral - cfg.kd * w.tool_velocity()
        limit = cfg.force_limit_n
        w.set_tool_force(np.minimum(np.maximum(f, -limit), limit))
        w.step()
        return w.tool_tip().tolist()


@pytest.mark.parametrize("body", ["arm", "quadrotor"])
def test_the_servo_on_floats_moves_the_world_exactly_as_the_array_law(
    body: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The servo's per-step law is written on Python floats for speed, on live views of
    the tool's state read once a step; the pile it pushes must end where the numpy form
    of the same law, reading the state afresh, leaves it, to the last bit."""
    from nudgeseg.sim import tool

    def pushed(reference: bool) -> np.ndarray:
        world = _world("rocks", 5)
        if reference:
            monkeypatch.setattr(tool.PIDServo, "_advance", _ArrayServo.advance)
        else:
            monkeypatch.undo()
        centres = world.object_poses()[:, :3, 3]
        start = centres.mean(axis=0)[:2] - np.array([0.08, 0.0])
        push = tool.nudge(
            world,
            start,
            np.array([1.0, 0.2]),
            0.01,
            config=tool.EMBODIMENTS[body],
            rng=np.random.default_rng(0),
        )
        assert push.contact
        return world.object_poses()

    floats, array = pushed(False), pushed(True)
    assert np.array_equal(floats, array)


@pytest.mark.parametrize("how", ["close", "collect"])
def test_closing_one_scene_leaves_another_scenes_frames_live(how: str) -> None:
    # Freeing a renderer once deleted the GL objects of whichever context was current:
    # the other scene then returned its previous frame for every new view.
    other = _world("rocks", 3)
    other.render(other.config.camera.viewing_pose())
    world = _world("rocks", 4)
    pose = world.config.camera.viewing_pose()
    before = world.render(pose).rgb
    moved = pose.copy()
    moved[0, 3] += 0.02
    if how == "close":
        other.close()
    else:
        del other
        gc.collect()
    after = world.render(moved).rgb
    assert not np.array_equal(after, before)
    fresh = _world("rocks", 4)
    np.testing.assert_array_equal(after, fresh.render(moved).rgb)
    fresh.close()
    world.close()
