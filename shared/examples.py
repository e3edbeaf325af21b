"""One realistic message of every type on its real key: for docs, tests, benchmarks and demos."""

from __future__ import annotations

from shared import keys
from shared.messages import (
    ClockTick,
    EpisodeEvent,
    Goal,
    InputStatus,
    Message,
    Notice,
    Obstacles,
    ObstacleState,
    Pedestrians,
    PedestrianState,
    PlannedPath,
    Rejections,
    RobotState,
    Room,
    ServiceStatus,
    VelocityCommand,
)
from shared.outcomes import Outcome
from shared.scenarios import RoomSpec


def example_messages(robot: str = keys.DEFAULT_ROBOT) -> list[tuple[str, Message]]:
    """(key, message) pairs covering every message type once."""
    robot_keys = keys.RobotKeys(robot)
    room = Room(**RoomSpec().model_dump())
    return [
        (robot_keys.state, RobotState(stamp=0.05, seq=1, x=0.5, y=0.1, theta=0.01, vx=0.3, vy=0.7,
                                      omega=0.0, wheel_speeds=(1.0, -2.0, 1.0))),
        (robot_keys.cmd_vel, VelocityCommand(stamp=0.05, seq=1, vx=0.6, vy=-0.1, omega=0.2,
                                             source="sfm")),
        (robot_keys.goal, Goal(stamp=0.0, seq=0, x=-1.2, y=13.0)),
        (robot_keys.path, PlannedPath(stamp=0.0, seq=0, points=((0.5, 0.0), (0.1, 6.5), (-1.2, 13.0)),
                                      sigmas=((0.01, 0.01), (0.2, 0.3), (0.01, 0.02)), planner="cnp")),
        (keys.PEDESTRIANS, Pedestrians(stamp=0.05, seq=1, pedestrians=(
            PedestrianState(id=0, x=-3.0, y=9.0, vx=1.2, vy=0.0, radius=0.3),
            PedestrianState(id=1, x=3.0, y=5.0, vx=-1.0, vy=0.1, radius=0.25)))),
        (keys.OBSTACLES, Obstacles(stamp=0.05, seq=1, room=room, obstacles=(
            ObstacleState(id=0, x=0.0, y=6.0, radius=0.4),
            ObstacleState(id=1, x=2.0, y=4.0, radius=0.3, vx=-0.4)))),
        (keys.CLOCK, ClockTick(stamp=0.05, seq=1, tick=1, dt=0.05, mode="lockstep")),
        (robot_keys.events, EpisodeEvent(stamp=18.2, seq=1, kind=Outcome.SUCCESS.value, scenario="paper-1")),
        (robot_keys.notice("local-planner"), Notice(stamp=6.4, seq=0, service="local-planner", kind="path_kept",
                                                    detail="global planner gone: keeping its last path (3 points, seq 0)")),
        (robot_keys.status("sim"), ServiceStatus(stamp=3.0, seq=2, service="sim", inputs=(
            InputStatus(key=robot_keys.cmd_vel, received=61, decoded=60, rejected=1,
                        rejections=(Rejections(kind="non_finite", count=1),)),))),
    ]
