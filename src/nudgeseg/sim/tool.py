"""The nudging probe: a PID controller that servos the tool tip along a push.

The probe is a capsule on three actuated slide joints with gravity compensation. Each
physics step a PID law (derivative on the measured velocity, so a moving set-point does
not kick) turns the tip's position error into motor forces, clipped to the force limit.
A nudge is: transit in free space to above the start point (the tool is placed there:
no collision is possible up there), descend to the push height, push along the
direction at the set speed, lift until clear of what lies near, and leave the view.

Two embodiments share the controller: ``arm`` (stiff and precise) and ``quadrotor``
(soft, weaker, with a hovering disturbance on the set-point). The quadrotor's camera
drift is applied by the robot, not here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from nudgeseg.sim.world import TOOL_RADIUS_M, TabletopWorld


@dataclass(frozen=True)
class ToolConfig:
    """PID gains, speed and limits of the nudging probe."""

    kp: float = 2000.0  # proportional gain, N/m
    ki: float = 2000.0  # integral gain, N/(m s)
    kd: float = 80.0  # derivative gain on tip velocity, N s/m
    force_limit_n: float = 25.0  # per-axis motor force limit, N
    speed_m_s: float = 0.04  # set-point speed along the push and when descending, m/s
    push_height_m: float = 0.012  # tip height above the table during the push, m
    approach_height_m: float = 0.16  # height of free-space transit above the table, m
    settle_s: float = 0.2  # time to hold at the end of each segment, s
    # The lift after the push ends this far above the highest object surface near the
    # probe (or above the push height), m; from there it leaves the view. Lifting all
    # the way to the approach height took a third of a YCB trial's physics steps
    # (docs/benchmarks.md, "A lift that ends clear of the objects").
    lift_clearance_m: float = 0.02
    hover_amplitude_m: float = 0.0  # set-point disturbance amplitude (hovering), m
    hover_frequency_hz: float = 1.3  # its dominant frequency, Hz
    max_descents: int = 6  # tries to find free table space before the push start
    backoff_m: float = 0.01  # how far to retreat against the push when blocked, m
    # A nudge's distance counts from the first contact: the probe advances up to this far
    # to find the object (a guarded move). An image point lifted to the table lies behind
    # what it sees, by the object's height times the tangent of the viewing angle: 10-27
    # cm for the taller YCB boxes at the YCB camera's 30 degree tilt, measured by ray
    # casts along the pushes that touched nothing with the earlier 6 cm limit. 30 cm still
    # missed pushes whose start, lifted from the top rim of a tall box near the view's
    # far edge, lay 45-50 cm short of the first object on the line (ray casts, YCB
    # tuning seed 2); at 50 cm, YCB tuning seeds 0-59: pushes touching nothing 3.9 ->
    # 2.3 %, YCB-attached 4.4 -> 3.8 %, scores unchanged (IoU -0.003 +- 0.006, +0.000 +-
    # 0.010; 51 and 55 of 60 trials the same).
    max_approach_m: float = 0.5

    def validate(self) -> None:
        """Raise ValueError naming the first bad value."""
        for name in ("kp", "kd", "force_limit_n", "speed_m_s", "push_height_m", "lift_clearance_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"tool {name} must be positive, got {getattr(self, name)}")
        if self.ki < 0:
            raise ValueError(f"tool ki must be >= 0, got {self.ki}")


EMBODIMENTS: dict[str, ToolConfig] = {
    "arm": ToolConfig(),
    "quadrotor": ToolConfig(
        kp=500.0,
        ki=300.0,
        kd=25.0,
        force_limit_n=4.0,
        speed_m_s=0.08,
        hover_amplitude_m=0.004,
    ),
}


@dataclass(frozen=True)
class PushResult:
    """What happened during one push."""

    start: NDArray[np.float64]  # (3,) tip position where the push began, m
    end: NDArray[np.float64]  # (3,) tip position where the push ended, m
    contact: bool  # the probe touched an object during the push
    tracking_rms_m: float  # RMS distance between set-point and tip during the push, m
    sim_seconds: float  # simulated time the nudge took, s
    pushed_m: float = 0.0  # set-point travel after the first contact, m (0 without contact)


class PIDServo:
    """Per-axis PID servo of the tool tip towards a moving set-point."""

    def __init__(self, world: TabletopWorld, config: ToolConfig, rng: np.random.Generator):
        config.validate()
        self.world, self.config = world, config
        self._integral = [0.0, 0.0, 0.0]
        self._phase = rng.uniform(0, 2 * np.pi, size=(3, 3))
        self._freq = config.hover_frequency_hz * rng.uniform(0.6, 1.6, size=(3, 3))
        self._tip, self._vel, self._ctrl = world.tool_views()

    def reset(self) -> None:
        """Forget the integral term (after a transit)."""
        self._integral = [0.0, 0.0, 0.0]

    def _disturbance(self, t: float) -> NDArray[np.float64]:
        a = self.config.hover_amplitude_m
        if a <= 0:
            return np.zeros(3)
        return a / 3.0 * np.sin(2 * np.pi * self._freq * t + self._phase).sum(axis=1)

    def _advance(self, target: list[float], tip: list[float]) -> list[float]:
        """One physics step of the PID law towards ``target`` from the tip position
        ``tip`` (the tool's position now); returns the tip position after the step.

        This runs once per physics step (~4000 per nudge), so the law is written on
        Python floats, axis by axis, on live views of the tool's state: the same IEEE
        operations in the same order as the array form (e = target - tip;
        I = clip(I + e dt, +-0.01); f = kp e + ki I - kd v; clip(f, +-limit)), at a
        tenth of the time of numpy on 3-vectors. ``tip`` is what the previous step
        returned, so the position is read once per step.
        """
        w, cfg = self.world, self.config
        if cfg.hover_amplitude_m > 0:
            target = (np.asarray(target) + self._disturbance(w.time)).tolist()
        dt, kp, ki, kd, limit = w.config.timestep_s, cfg.kp, cfg.ki, cfg.kd, cfg.force_limit_n
        vel, integral = self._vel.tolist(), self._integral
        force = [0.0, 0.0, 0.0]
        for k in range(3):
            e = target[k] - tip[k]
            i = integral[k] + e * dt
            # min(max(x, lo), hi), spelled out: the builtins cost more than the law
            i = -0.01 if i < -0.01 else (0.01 if i > 0.01 else i)
            integral[k] = i
            f = kp * e + ki * i - kd * vel[k]
            force[k] = -limit if f < -limit else (limit if f > limit else f)
        self._ctrl[:] = force
        w.step()
        return self._tip.tolist()

    def track(self, path: NDArray[np.float64]) -> float:
        """Follow set-points ``path`` (N, 3), one per physics step, then hold the last one
        for ``settle_s``. Returns the RMS tracking error along the path."""
        w, cfg = self.world, self.config
        hold = int(round(cfg.settle_s / w.config.timestep_s))
        targets = path.tolist()
        tip = self._tip.tolist()
        tips = []
        for target in targets:
            tip = self._advance(target, tip)
            tips.append(tip)
        for _ in range(hold):
            tip = self._advance(targets[-1], tip)
        w.set_tool_force(np.zeros(3))
        return _rms_distance(path, tips)

    def push(
        self, start: NDArray[np.float64], d: NDArray[np.float64], distance_m: float
    ) -> tuple[float, bool, float]:
        """Advance the set-point from ``start`` along unit ``d``; once the probe touches an
        object, push ``distance_m`` further and stop. Without contact the set-point stops
        after ``max_approach_m + distance_m``. Returns RMS tracking error, contact and the
        set-point travel after the first contact (m)."""
        w, cfg = self.world, self.config
        step = cfg.speed_m_s * w.config.timestep_s
        travel_end = cfg.max_approach_m + distance_m
        s, touched, s_contact = 0.0, False, 0.0
        (x0, y0, z0), (dx, dy, dz) = start.tolist(), d.tolist()
        targets, tips = [], []
        tip = self._tip.tolist()
        while s < travel_end:
            s = min(s + step, travel_end)
            target = [x0 + s * dx, y0 + s * dy, z0 + s * dz]
            tip = self._advance(target, tip)
            targets.append(target)
            tips.append(tip)
            if not touched and w.tool_in_contact():
                touched, s_contact = True, s
                travel_end = min(travel_end, s + distance_m)
        self.track((start + s * d)[None])
        pushed = s - s_contact if touched else 0.0
        return _rms_distance(np.asarray(targets), tips), touched, pushed


def _rms_distance(targets: NDArray[np.float64], tips: list[list[float]]) -> float:
    """RMS of the distances between set-points ``targets`` (N, 3) and tips; 0 if none."""
    if not tips:
        return 0.0
    err = targets.reshape(-1, 3) - np.asarray(tips)
    return float(np.sqrt(np.mean(np.sum(err * err, axis=1))))


def _line(
    a: NDArray[np.float64], b: NDArray[np.float64], speed: float, dt: float
) -> NDArray[np.float64]:
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / (speed * dt))))
    s = np.linspace(0.0, 1.0, n)[:, None]
    return a + s * (b - a)


def nudge(
    world: TabletopWorld,
    start_xy: NDArray[np.float64],
    direction_xy: NDArray[np.float64],
    distance_m: float,
    *,
    config: ToolConfig,
    rng: np.random.Generator,
    push_height_m: float | None = None,
) -> PushResult:
    """Push from table point ``start_xy`` along unit ``direction_xy``: advance until the
    probe touches an object (at most ``max_approach_m``), then ``distance_m`` further.

    The tip pushes ``push_height_m`` above the table (``config.push_height_m`` if None;
    higher to push what stands on top of a box from the box's top). If the probe cannot
    reach the push height at the start (it lands on an object, because an image point
    lifted to the table lies behind what it sees), it lifts and retreats against the
    push direction by ``backoff_m``, up to ``max_descents`` times.
    """
    if not (np.isfinite(distance_m) and 0 < distance_m <= 0.3):
        raise ValueError(f"nudge distance_m must be in (0, 0.3] metres, got {distance_m}")
    d = np.asarray(direction_xy, dtype=np.float64)[:2]
    if not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
        raise ValueError(f"nudge direction must be a finite non-zero vector, got {d.tolist()}")
    d = np.append(d / np.linalg.norm(d), 0.0)
    cfg, dt = config, world.config.timestep_s
    height = cfg.push_height_m if push_height_m is None else float(push_height_m)
    if not (np.isfinite(height) and 0 < height < cfg.approach_height_m):
        raise ValueError(
            f"nudge push_height_m must be in (0, {cfg.approach_height_m}) metres, got {height}"
        )
    servo = PIDServo(world, cfg, rng)
    t0 = world.time
    start = np.array([start_xy[0], start_xy[1], height])
    for _ in range(cfg.max_descents):
        above = start + np.array([0.0, 0.0, cfg.approach_height_m - height])
        world.place_tool(above)
        servo.reset()
        servo.track(_line(above, start, cfg.speed_m_s, dt))
        if abs(world.tool_tip()[2] - height) < 0.004:
            break
        start = start - cfg.backoff_m * d
    rms, touched, pushed = servo.push(start, d, distance_m)
    end = world.tool_tip()
    # Straight up as before, but only until clear of what lies near: above that nothing
    # can be touched, and the tool leaves the view at once.
    top = world.object_top_near(end[:2], TOOL_RADIUS_M + cfg.backoff_m)
    lift_z = min(
        max(float(end[2]), top) + cfg.lift_clearance_m, float(end[2]) + cfg.approach_height_m
    )
    servo.track(_line(end, np.array([end[0], end[1], lift_z]), 2 * cfg.speed_m_s, dt))
    world.park_tool()
    return PushResult(start, end, touched, rms, float(world.time - t0), pushed)
