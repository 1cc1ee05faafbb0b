"""Command-line arguments to configs, and CLI choices that are the registries' keys."""

from __future__ import annotations

import dataclasses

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
        (("--width", "8"), "16x16"),
        (("--noise", "-1"), "noise_std"),
        (("--camera-distance", "0.01"), "distance_m"),
        (("--max-nudges", "0"), "max_nudges"),
    ],
)
def test_bad_values_raise_value_error_naming_them(argv: tuple[str, ...], pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        configs_from_args(_parse("run", "--out", "x", *argv))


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
