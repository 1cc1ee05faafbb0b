"""Command-line arguments to configs, and CLI choices that are the registries' keys."""

from __future__ import annotations

import argparse
import dataclasses
import re

import pytest

from nudgeseg.cli import build_parser
from nudgeseg.cli_config import configs_from_args, world_config_from_args
from nudgeseg.eval.cli_eval import build_settings
from nudgeseg.perception.flow import FLOW_BACKENDS
from nudgeseg.perception.loop import NudgeSegConfig
from nudgeseg.robot.sim_robot import ROBOTS
from nudgeseg.sim.world import CameraConfig, WorldConfig


def _parse(*argv: str):  # noqa: ANN202
    return build_parser().parse_args(list(argv))


def test_defaults_give_the_default_configs() -> None:
    for args in (
        _parse("run", "--out", "x"),
        _parse("demo"),
        _parse("eval", "--sequence", "rocks", "--out", "x"),
    ):
        assert configs_from_args(args) == (WorldConfig(), NudgeSegConfig())
    assert world_config_from_args(_parse("scene", "--out", "x")) == WorldConfig()


def test_every_option_reaches_its_field() -> None:
    args = _parse(
        "run", "--out", "x", "--width", "320", "--height", "240", "--camera-distance", "0.4",
        "--noise", "0", "--blur", "2.5", "--max-nudges", "5",
    )  # fmt: skip
    world, method = configs_from_args(args)
    assert world == WorldConfig(
        camera=CameraConfig(width=320, height=240, distance_m=0.4, noise_std=0.0, blur_px=2.5)
    )
    assert method == dataclasses.replace(NudgeSegConfig(), max_nudges=5)


def test_eval_shares_the_function_and_its_noise_is_the_flow_noise() -> None:
    args = _parse(
        "eval", "--sequence", "rocks", "--out", "x", "--noise", "M5", "--width", "160",
        "--height", "120", "--max-nudges", "3",
    )  # fmt: skip
    world, method = configs_from_args(args)
    # eval's --noise is Table III's flow noise: the sensor keeps its default.
    assert world == WorldConfig(camera=CameraConfig(width=160, height=120))
    assert world.camera.noise_std == CameraConfig().noise_std
    assert method.max_nudges == 3
    settings = build_settings(args)
    assert (settings.world, settings.method) == (world, method)


@pytest.mark.parametrize(
    ("argv", "pattern"),
    [
        (("--width", "8"), "argument --width: must be an integer in \\[16, 4096\\], got 8"),
        (("--noise", "-1"), "argument --noise: must be a finite number in \\[0, 255\\]"),
        (("--noise", "nan"), "argument --noise: .*got 'nan'"),
        (("--blur", "inf"), "argument --blur: .*got 'inf'"),
        (("--camera-distance", "0.01"), "argument --camera-distance: .*\\(0.05, 5\\]"),
        (("--max-nudges", "0"), "argument --max-nudges: must be an integer in \\[1, 200\\]"),
        (("--seed", "-1"), "argument --seed: must be an integer"),
        (("--count", "1000"), "argument --count: must be an integer in \\[1, 30\\]"),
    ],
)
def test_bad_values_are_refused_by_the_parser_naming_the_option(
    argv: tuple[str, ...], pattern: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        _parse("run", "--out", "x", *argv)
    assert exc.value.code == 2
    assert re.search(pattern, capsys.readouterr().err.strip().splitlines()[-1])


@pytest.mark.parametrize(
    ("given", "pattern"),
    [
        ({"width": 8}, "16x16"),
        ({"width": 5000}, "too large"),
        ({"sensor_noise": -1.0}, "noise_std"),
        ({"sensor_noise": float("nan")}, "noise_std must be a finite number"),
        ({"blur": float("inf")}, "blur_px must be a finite number"),
        ({"camera_distance": 0.01}, "distance_m"),
        ({"max_nudges": 0}, "max_nudges"),
    ],
)
def test_the_configs_validate_what_bypasses_the_parser(given: dict, pattern: str) -> None:
    args = argparse.Namespace(**given)
    with pytest.raises(ValueError, match=pattern):
        configs_from_args(args)


def test_choices_are_the_registries_keys(capsys: pytest.CaptureFixture[str]) -> None:
    for robot in ROBOTS:
        assert _parse("run", "--out", "x", "--robot", robot).robot == robot
        assert _parse("eval", "--out", "x", "--robot", robot).robot == robot
    for flow in FLOW_BACKENDS:
        assert _parse("run", "--out", "x", "--flow", flow).flow == flow
    for argv, bad in (
        (("run", "--out", "x", "--robot", "heli"), "heli"),
        (("eval", "--out", "x", "--robot", "heli"), "heli"),
        (("run", "--out", "x", "--flow", "raft"), "raft"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            _parse(*argv)
        assert exit_info.value.code == 2
        assert f"invalid choice: '{bad}'" in capsys.readouterr().err


def test_run_takes_the_paper_its_additions_and_the_policy() -> None:
    from nudgeseg.perception.loop import ADDITIONS
    from nudgeseg.perception.policy import POLICIES

    method = configs_from_args(_parse("run", "--out", "x", "--paper", "--max-nudges", "7"))[1]
    assert method == dataclasses.replace(NudgeSegConfig.paper(), max_nudges=7)
    two = list(ADDITIONS)[:2]
    argv = ["run", "--out", "x", "--without", two[0], "--without", two[1]]
    assert configs_from_args(_parse(*argv))[1] == NudgeSegConfig().without(*two)
    for kind in POLICIES:
        method = configs_from_args(_parse("demo", "--policy", kind))[1]
        assert method.policy.kind == kind
    with pytest.raises(SystemExit):
        _parse("run", "--out", "x", "--without", "no-such-step")
    with pytest.raises(SystemExit):
        _parse("eval", "--sequence", "rocks", "--out", "x", "--paper")
