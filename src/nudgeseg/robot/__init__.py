"""NudgeSeg robot package: the interface, the simulated robot, recordings and replay."""

from nudgeseg.robot.check import check_robot

__all__ = ["check_robot"]
