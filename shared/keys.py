"""Zenoh key expressions, defined once.

Every variable part is a whole segment, so ``socnav/*/state`` and ``socnav/**`` work.

Robots are namespaced by id: ``socnav/<robot>/{state,cmd_vel,goal,path,events}``. The world a
robot's sim runs (``world/pedestrians``, ``world/obstacles``, ``clock``) and the liveliness tokens
its sim waits for (``alive/<service>``) sit at ``socnav/`` for the default robot (the single-robot
layout every stack, recording and golden uses) and under ``socnav/<robot>/`` for any other robot
(:attr:`RobotKeys.world_prefix`), so robots with sims of their own share one Zenoh network without
hearing each other's commands, crowds, clocks or participants. Each service's input counters
(``shared.status``) go beside its liveliness token, on ``status/<service>``. A service's notices
(:class:`shared.messages.Notice`: a degraded mode entered or left) go under the robot's events, on
``socnav/<robot>/events/<service>``: beside the episode's outcome, never mistaken for it (a
subscriber of ``events`` does not match them).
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
STATUS_ALL = f"{ROOT}/status/*"
DIAG_PING = f"{ROOT}-diag/ping"
DIAG_PONG = f"{ROOT}-diag/pong"
"""Round-trip probes (``socnav bus ping|pong``): raw bytes, outside ``socnav/**`` so recordings
and decoders never see them."""
DIAG_TICK = f"{ROOT}-diag/tick"
"""``socnav bus answer``: input i of a transport-only lockstep tick on ``DIAG_TICK/<i>``."""
DIAG_ANSWER = f"{ROOT}-diag/answer"
"""``socnav bus answer --name N`` answers each tick on ``DIAG_ANSWER/<N>``."""

_SEGMENT = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
RESERVED_SEGMENTS = {"world", "clock", "alive", "status"}


def check_segment(value: str, what: str) -> str:
    """A key segment: 1-64 chars of [A-Za-z0-9_.-] (no '/', wildcards or Zenoh specials)."""
    if not isinstance(value, str) or not _SEGMENT.match(value):
        raise ConfigError(f"{what}: {value!r} is not a valid key segment (1-64 of A-Z a-z 0-9 _ . -)")
    return value


def alive(service: str) -> str:
    """Liveliness token key of one service instance, e.g. ``socnav/alive/sim``."""
    return f"{ROOT}/alive/{check_segment(service, 'service')}"


def check_robot(value: str, what: str = "robot id") -> str:
    """A robot id: a key segment that is not one of the reserved ones (``what`` names it in the error,
    e.g. ``--robot``)."""
    check_segment(value, what)
    if value in RESERVED_SEGMENTS:
        raise ConfigError(f"{what}: {value!r} is reserved")
    return value


@dataclass(frozen=True)
class RobotKeys:
    """The keys of one robot."""

    robot: str = DEFAULT_ROBOT

    def __post_init__(self) -> None:
        check_robot(self.robot)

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

    def notice(self, service: str) -> str:
        """Where one of this robot's services says it entered or left a degraded mode, e.g.
        ``socnav/robotino/events/local-planner``."""
        return f"{self.events}/{check_segment(service, 'service')}"

    @property
    def notices(self) -> str:
        """Every notice of this robot's services."""
        return f"{self.events}/*"

    @property
    def world_prefix(self) -> str:
        """Where this robot's world and liveliness live: ``socnav`` for the default robot,
        ``socnav/<robot>`` for any other."""
        return ROOT if self.robot == DEFAULT_ROBOT else self.prefix

    @property
    def pedestrians(self) -> str:
        return f"{self.world_prefix}/world/pedestrians"

    @property
    def obstacles(self) -> str:
        return f"{self.world_prefix}/world/obstacles"

    @property
    def clock(self) -> str:
        return f"{self.world_prefix}/clock"

    def alive(self, service: str) -> str:
        """Liveliness token of one of this robot's services (``socnav/alive/sim`` for the default robot)."""
        return f"{self.world_prefix}/alive/{check_segment(service, 'service')}"

    @property
    def alive_all(self) -> str:
        """Every liveliness token of this robot's services."""
        return f"{self.world_prefix}/alive/*"

    def status(self, service: str) -> str:
        """Where one of this robot's services publishes its input counters (``socnav/status/sim``
        for the default robot)."""
        return f"{self.world_prefix}/status/{check_segment(service, 'service')}"

    @property
    def status_all(self) -> str:
        """Every status key of this robot's services."""
        return f"{self.world_prefix}/status/*"
