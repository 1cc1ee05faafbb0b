"""Command-line arguments to configs: the one place the CLI builds them.

:func:`add_world_args` and :func:`add_method_args` add the options,
:func:`configs_from_args` (or :func:`world_config_from_args` alone) turns the parsed
arguments into a :class:`~nudgeseg.sim.world.WorldConfig` and a
:class:`~nudgeseg.perception.loop.NudgeSegConfig`. Every sub-command that simulates
(``scene``, ``run``, ``demo``, ``eval``) goes through them, so one option means one thing
everywhere.

A sub-command need not offer every option: an attribute missing from the namespace
keeps the config's default (``eval`` has no sensor options, its ``--noise`` is the flow
noise of Table III; hence the sensor noise's ``dest`` is ``sensor_noise``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from nudgeseg.perception.loop import NudgeSegConfig
    from nudgeseg.sim.world import WorldConfig

__all__ = [
    "MAX_NUDGES",
    "MAX_SEED",
    "add_method_args",
    "bounded_float",
    "bounded_int",
    "add_world_args",
    "configs_from_args",
    "method_config_from_args",
    "world_config_from_args",
]

MAX_SEED = 2**32 - 1  # seeds are NumPy SeedSequence entropy; keep them to 32 bits
MAX_NUDGES = 200  # a budget beyond this is a typo (the paper's runs end within 15)


def bounded_int(name: str, lo: int, hi: int) -> Callable[[str], int]:
    """An argparse ``type=``: an integer in ``[lo, hi]``. argparse puts the option's
    name before the message (``argument --seed: must be ...``); ``name`` names the
    converter in argparse's other messages.

    ``1e3`` and ``2.5`` are refused: a count or seed is written as an integer.
    """

    def parse(text: str) -> int:
        try:
            value = int(text.strip(), 10)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be an integer in [{lo}, {hi}], got {text!r}"
            ) from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {hi}], got {value}")
        return value

    parse.__name__ = f"integer {name}"
    return parse


def bounded_float(
    name: str, lo: float, hi: float, *, lo_open: bool = False
) -> Callable[[str], float]:
    """An argparse ``type=``: a finite number in ``[lo, hi]`` (``(lo, hi]`` with
    ``lo_open``); NaN and infinities are refused (argparse names the option)."""
    span = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number in {span}, got {text!r}") from None
        low_ok = value > lo if lo_open else value >= lo
        if not math.isfinite(value) or not low_ok or value > hi:
            raise argparse.ArgumentTypeError(f"must be a finite number in {span}, got {text!r}")
        return value

    parse.__name__ = f"number {name}"
    return parse


def add_world_args(parser: Any, *, sensor: bool = True) -> None:
    """Add the camera options: ``--width``, ``--height`` and, with ``sensor``, the
    camera distance, sensor noise and motion blur.

    ``parser`` is an :class:`argparse.ArgumentParser` or an argument group of one.
    """
    from nudgeseg.sim.world import MAX_IMAGE_SIDE

    parser.add_argument(
        "--width",
        type=bounded_int("--width", 16, MAX_IMAGE_SIDE),
        default=800,
        help="image width, pixels",
    )
    parser.add_argument(
        "--height",
        type=bounded_int("--height", 16, MAX_IMAGE_SIDE),
        default=600,
        help="image height, pixels",
    )
    if not sensor:
        return
    parser.add_argument(
        "--camera-distance",
        type=bounded_float("--camera-distance", 0.05, 5.0, lo_open=True),
        default=None,
        help="camera distance from the pile, m (default: per object set)",
    )
    parser.add_argument(
        "--noise",
        dest="sensor_noise",
        metavar="STD",
        type=bounded_float("--noise", 0.0, 255.0),
        default=1.0,
        help="sensor noise std, grey levels",
    )
    parser.add_argument(
        "--blur",
        type=bounded_float("--blur", 0.0, 100.0),
        default=0.0,
        help="motion blur length, pixels",
    )


def add_method_args(
    parser: Any, *, budget_help: str = "nudge budget", variants: bool = False
) -> None:
    """Add NudgeSeg's options: ``--max-nudges`` (default: the config's) and, with
    ``variants``, the method's variants: ``--paper`` (the method as printed),
    ``--without ADDITION`` (repeatable) and ``--policy``, their choices the registries'
    keys. ``eval`` has no variants: its methods are the variants."""
    parser.add_argument(
        "--max-nudges",
        type=bounded_int("--max-nudges", 1, MAX_NUDGES),
        default=None,
        help=budget_help,
    )
    if not variants:
        return
    from nudgeseg.perception.loop import ADDITIONS
    from nudgeseg.perception.policy import POLICIES

    parser.add_argument(
        "--paper",
        action="store_true",
        help="the method as printed: every addition beyond the paper off",
    )
    parser.add_argument(
        "--without",
        action="append",
        default=None,
        choices=tuple(ADDITIONS),
        metavar="ADDITION",
        help=f"switch off one addition beyond the paper (repeatable): {', '.join(ADDITIONS)}",
    )
    parser.add_argument(
        "--policy",
        default=None,
        choices=tuple(POLICIES),
        help="nudging policy (default: the config's, eigen, the paper's)",
    )


def world_config_from_args(args: argparse.Namespace) -> WorldConfig:
    """The validated world config of the options :func:`add_world_args` added.

    Raises
    ------
    ValueError
        On a bad value (too small an image, negative noise, ...); the message names it.
    """
    from nudgeseg.sim.world import CameraConfig, WorldConfig

    given = vars(args)
    default = CameraConfig()
    camera = CameraConfig(
        width=given.get("width", default.width),
        height=given.get("height", default.height),
        distance_m=given.get("camera_distance", default.distance_m),
        noise_std=given.get("sensor_noise", default.noise_std),
        blur_px=given.get("blur", default.blur_px),
    )
    world = WorldConfig(camera=camera)
    world.validate()
    return world


def method_config_from_args(args: argparse.Namespace) -> NudgeSegConfig:
    """NudgeSeg's config with the options :func:`add_method_args` added: the default
    (or, with ``--paper``, the method as printed), less the ``--without`` additions,
    with ``--policy`` and ``--max-nudges``.

    Raises
    ------
    ValueError
        On a budget below 1.
    """
    from nudgeseg.perception.loop import NudgeSegConfig

    given = vars(args)
    method = NudgeSegConfig.paper() if given.get("paper") else NudgeSegConfig()
    method = method.without(*(given.get("without") or ()))
    if given.get("policy") is not None:
        method = dataclasses.replace(
            method, policy=dataclasses.replace(method.policy, kind=given["policy"])
        )
    if given.get("max_nudges") is not None:
        method = dataclasses.replace(method, max_nudges=given["max_nudges"])
    return method


def configs_from_args(args: argparse.Namespace) -> tuple[WorldConfig, NudgeSegConfig]:
    """The world and NudgeSeg configs of parsed command-line arguments.

    Parameters
    ----------
    args : the namespace of a parser that :func:`add_world_args` and
        :func:`add_method_args` added options to; missing attributes keep the defaults.

    Returns
    -------
    ``(world, method)``, both validated.

    Raises
    ------
    ValueError
        On a bad value; the message names it.
    """
    return world_config_from_args(args), method_config_from_args(args)
