"""Zenoh key expressions, defined once.

Every variable part is a whole segment, so ``socnav/*/state`` and ``socnav/**`` work.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from shared.errors import ConfigError

ROOT = "socnav"
DEFAULT_ROBOT = "robotino"
ALL = f"{ROOT}/**"
PEDESTRIANS = f"{ROOT}/world/pedestrians"
OBSTACLES = f"{ROOT}/world/obstacles"
CLOCK = f"{ROOT}/clock"
ALIVE_ALL = f"{ROOT}/alive/*"
DIAG_PING = f"{ROOT}-diag/ping"
DIAG_PONG = f"{ROOT}-diag/pong"
"""Round-trip probes (``socnav bus ping|pong``): raw bytes, outside ``socnav/**`` so recordings
and decoders never see them."""

_SEGMENT = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
RESERVED_SEGMENTS = {"world", "clock", "alive"}


def check_segment(value: str, what: str) -> str:
    """A key segment: 1-64 chars of [A-Za-z0-9_.-] (no '/', wildcards or Zenoh specials)."""
    if not isinstance(value, str) or not _SEGMENT.match(value):
        raise ConfigError(f"{what}: {value!r} is not a valid key segment (1-64 of A-Z a-z 0-9 _ . -)")
    return value


def alive(service: str) -> str:
    """Liveliness token key of one service instance, e.g. ``socnav/alive/sim``."""
    return f"{ROOT}/alive/{check_segment(service, 'service')}"


@dataclass(frozen=True)
class RobotKeys:
    """The keys of one robot."""

    robot: str = DEFAULT_ROBOT

    def __post_init__(self) -> None:
        check_segment(self.robot, "robot id")
        if self.robot in RESERVED_SEGMENTS:
            raise ConfigError(f"robot id: {self.robot!r} is reserved")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.robot}"

    @property
    def state(self) -> str:
        return f"{self.prefix}/state"

    @property
    def cmd_vel(self) -> str:
        return f"{self.prefix}/cmd_vel"

    @property
    def goal(self) -> str:
        return f"{self.prefix}/goal"

    @property
    def path(self) -> str:
        return f"{self.prefix}/path"

    @property
    def events(self) -> str:
        return f"{self.prefix}/events"
