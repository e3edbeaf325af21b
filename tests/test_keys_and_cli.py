"""Key expressions and the socnav command."""

from __future__ import annotations

import subprocess
import sys

import pytest

from services.cli import COMMANDS
from shared import keys
from shared.errors import ConfigError


def test_robot_keys_follow_the_design():
    robot = keys.RobotKeys()
    assert robot.state == "socnav/robotino/state"
    assert robot.cmd_vel == "socnav/robotino/cmd_vel"
    assert robot.goal == "socnav/robotino/goal"
    assert robot.path == "socnav/robotino/path"
    assert robot.events == "socnav/robotino/events"
    assert keys.RobotKeys("rb2").state == "socnav/rb2/state"
    assert (keys.PEDESTRIANS, keys.OBSTACLES, keys.CLOCK) == (
        "socnav/world/pedestrians", "socnav/world/obstacles", "socnav/clock")
    assert keys.alive("sim") == "socnav/alive/sim"


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "a b", "$x", "world", "x" * 65])
def test_bad_segments_are_refused(bad):
    with pytest.raises(ConfigError):
        keys.RobotKeys(bad)


def test_help_lists_every_command():
    result = subprocess.run([sys.executable, "-m", "services.cli", "--help"], capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0
    for name in COMMANDS:
        assert name in result.stdout
    for name in COMMANDS:
        sub = subprocess.run([sys.executable, "-m", "services.cli", name, "--help"],
                             capture_output=True, text=True, timeout=60)
        assert sub.returncode == 0 and "usage: socnav" in sub.stdout, sub.stderr
