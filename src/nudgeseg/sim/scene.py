"""Make a settled scene from an object-set name (or folder) and a seed."""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from pathlib import Path
from typing import Any

from nudgeseg.sim.objects import resolve_object_set
from nudgeseg.sim.world import TabletopWorld, WorldConfig, build_world

# Settled scenes kept per process for ``make_world(..., reuse=True)``, most recent last.
# One covers an evaluation: its jobs come scene by scene (all methods and flow noises of
# one trial's scene in a row), so a worker that takes a job of the next scene never
# comes back to the last one. (Two cost ~150 MiB more a worker for no further hits.)
SCENE_CACHE_SIZE = 1
_scenes: OrderedDict[Any, tuple[TabletopWorld, list[str]]] = OrderedDict()


def make_world(
    objects: str,
    seed: int,
    *,
    count: int | None = None,
    ycb_dir: str | Path | None = None,
    config: WorldConfig | None = None,
    on_fault: str = "retry",
    max_attempts: int = 5,
    reuse: bool = False,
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
    reuse : keep the settled scene in this process (the last ``SCENE_CACHE_SIZE``) and
        hand out a :meth:`~nudgeseg.sim.world.TabletopWorld.fork` of it: a later call
        with the same arguments gets the same scene without building it again, in the
        same state to the last bit. For running several methods on one scene; the
        files of ``objects`` are read once.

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
    key = (objects, str(folder), seed, count, cfg, on_fault, max_attempts)
    if reuse and key in _scenes:
        _scenes.move_to_end(key)
        world, faults = _scenes[key]
        return world.fork(), list(faults)
    world, faults = build_world(
        lambda rng: oset.sample(rng, count=count, folder=folder, max_texture_size=mts),
        seed=seed,
        config=cfg,
        max_attempts=max_attempts,
        on_fault=on_fault,
    )
    if not reuse:
        return world, faults
    _scenes[key] = (world, list(faults))
    while len(_scenes) > SCENE_CACHE_SIZE:
        # Dropped, not closed: a fork still in use keeps the shared renderer alive.
        _scenes.popitem(last=False)
    return world.fork(), faults
