"""Key expressions and the socnav command."""

from __future__ import annotations

import re

import pytest

from helpers import socnav
from services.cli import COMMANDS, main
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
    """The listing under ``commands:`` names exactly the registered commands, each with its
    summary, and every command's own ``--help`` is its usage."""
    result = socnav("--help", timeout=120)
    assert result.returncode == 0, result.stderr
    listing = result.stdout.split("\ncommands:\n", 1)[1].split("\n\n", 1)[0]
    rows = [re.fullmatch(r"  (\S+) +(.+)", line) for line in listing.splitlines()]
    assert all(rows), listing
    assert [(m[1], m[2]) for m in rows] == [(name, summary) for name, (_, summary) in COMMANDS.items()]


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_its_own_help(name, capsys):
    with pytest.raises(SystemExit) as stopped:
        main([name, "--help"])
    assert stopped.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: socnav {name} ")


ENDS_PROCESS = """
import atexit, sys, threading, time
import services.cli


class Finalised:
    def __del__(self):
        print("finalised", flush=True)


held = Finalised()
threading.Thread(target=lambda: (time.sleep(0.3), print("thread finished", flush=True))).start()
atexit.register(lambda: print("exit handlers ran", flush=True))
if sys.argv[1] == "zenoh":
    import zenoh  # noqa: F401 - a command that had a Zenoh session
services.cli.entry(sys.argv[2:])
"""


@pytest.mark.parametrize("zenoh", ["zenoh", "none"])
def test_the_program_ends_without_finalisation_once_zenoh_was_loaded(zenoh, tmp_path):
    """A Zenoh thread still handing Python a last sample while the interpreter finalises aborts the
    process (SIGABRT after a run that succeeded): ``socnav`` ends a process that loaded Zenoh
    after its other threads ended and its exit handlers ran, with its status kept, but without
    finalisation; other commands end as Python does."""
    import subprocess
    import sys

    from helpers import REPO

    for argv, status in ((["scenarios", "--help"], 0), (["report", str(tmp_path / "none.json")], 2),
                         (["no-such-command"], 2)):  # none of them loads Zenoh itself
        done = subprocess.run([sys.executable, "-c", ENDS_PROCESS, zenoh, *argv], cwd=REPO, capture_output=True,
                              text=True, timeout=60, stdin=subprocess.DEVNULL)
        assert done.returncode == status, (argv, done.stderr[-2000:])
        assert "thread finished" in done.stdout and "exit handlers ran" in done.stdout, done.stdout[-2000:]
        assert ("finalised" in done.stdout) is (zenoh == "none"), (argv, done.stdout[-2000:])
