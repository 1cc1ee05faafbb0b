"""Make a settled scene from an object-set name (or folder) and a seed."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from nudgeseg.sim.objects import resolve_object_set
from nudgeseg.sim.world import TabletopWorld, WorldConfig, build_world


def make_world(
    objects: str,
    seed: int,
    *,
    count: int | None = None,
    ycb_dir: str | Path | None = None,
    config: WorldConfig | None = None,
    on_fault: str = "retry",
    max_attempts: int = 5,
) -> tuple[TabletopWorld, list[str]]:
    """Build and settle a pile of ``objects`` for ``seed``.

    Parameters
    ----------
    objects : a registered object set (``rocks``, ``grassmoss``, ``ycb``, ``ycb-attached``)
        or a path to an object folder.
    seed : fixes the object choice, count, pile and (with the attempt number) retries.
    count : number of objects; drawn from the set's range if None.
    ycb_dir : the folder the YCB sets read (else ``$NUDGESEG_YCB_DIR``).
    config : world settings; a camera distance of None takes the object set's.
    on_fault, max_attempts : see :func:`~nudgeseg.sim.world.build_world`.

    Returns
    -------
    The world and the messages of the faulty attempts that were retried.
    """
    if count is not None and count < 1:
        raise ValueError(f"count must be at least 1 object, got {count}")
    oset, folder = resolve_object_set(objects, ycb_dir=ycb_dir)
    cfg = config or WorldConfig()
    if cfg.camera.distance_m is None:
        cam = dataclasses.replace(cfg.camera, distance_m=oset.camera_distance_m)
        cfg = dataclasses.replace(cfg, camera=cam)
    cfg.validate()
    mts = cfg.max_texture_size
    return build_world(
        lambda rng: oset.sample(rng, count=count, folder=folder, max_texture_size=mts),
        seed=seed,
        config=cfg,
        max_attempts=max_attempts,
        on_fault=on_fault,
    )
