"""The bus's data keys by name: the one vocabulary of a stack file's ``reads`` and ``writes``
(``deploy/stacks/*.yaml``) and of each node's own ``reads`` and ``writes``.

A :class:`Topic` is a name (``state``, ``world/pedestrians``, ...), its key for one robot
(``shared.keys``; ``notices`` is the writing node's own notice key) and its message type. A
participant subscribes to its inputs by these names (``shared.node.Participant.reads``), the
stack loader accepts only these names, and from the names each node of a stack writes come the
sim's per-tick answers and the secure profile's ACL (``socnav stack acl``).

A topic that ``follows_writer``: its readers watch its writer's liveliness token and act when it
goes. A participant resets when the clock's writer (the sim) goes (``shared.node``, step 7); the
local planner keeps the last path when the path's writer (the global planner) goes. The ACL lets
those readers see that token and no other.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from shared import keys
from shared.messages import (
    ClockTick,
    EpisodeEvent,
    Goal,
    Message,
    Notice,
    Obstacles,
    Pedestrians,
    PlannedPath,
    RobotState,
    VelocityCommand,
)

KeyOf = Callable[[keys.RobotKeys, str | None], str]
"""A topic's key for one robot and the node writing it (None: every node's, for ``notices``)."""


@dataclass(frozen=True)
class Topic:
    name: str
    key_of: KeyOf
    message: type[Message] | None
    """None: raw bytes (the diagnostic probes) or every message (``**``)."""
    follows_writer: bool = False

    def key(self, robot: keys.RobotKeys | None = None, node: str | None = None) -> str:
        """The key for ``robot`` (default: the default robot) as ``node`` writes it."""
        return self.key_of(robot or keys.RobotKeys(), node)


def _robot(attribute: str) -> KeyOf:
    return lambda robot, _node: getattr(robot, attribute)


def _fixed(key: str) -> KeyOf:
    return lambda _robot, _node: key


TOPICS: dict[str, Topic] = {topic.name: topic for topic in (
    Topic("state", _robot("state"), RobotState),
    Topic("cmd_vel", _robot("cmd_vel"), VelocityCommand),
    Topic("goal", _robot("goal"), Goal),
    Topic("path", _robot("path"), PlannedPath, follows_writer=True),
    Topic("events", _robot("events"), EpisodeEvent),
    Topic("notices", lambda robot, node: robot.notices if node is None else robot.notice(node), Notice),
    Topic("world/pedestrians", _robot("pedestrians"), Pedestrians),
    Topic("world/obstacles", _robot("obstacles"), Obstacles),
    Topic("clock", _robot("clock"), ClockTick, follows_writer=True),
    Topic("diag/ping", _fixed(keys.DIAG_PING), None),
    Topic("diag/pong", _fixed(keys.DIAG_PONG), None),
    Topic("**", _fixed(keys.ALL), None),
)}
"""Every name a stack file or a node may read or write (``**``: every ``socnav/`` key)."""
