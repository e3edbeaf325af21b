"""socnav's planners by name, for embedding them elsewhere (another simulator, a ROS node).

A local planner (``shared.planning.LocalPlanner``) turns one tick's ``WorldView`` into a
world-frame ``Twist``; a global planner (``shared.planning.GlobalPlanner``) turns start, goal,
obstacles and room into a path with per-point sigma. Both kinds are plugged in by name in their
registry (``services.local_planner.registry``, ``services.global_planner.registry``) and checked
by ``check_local_planner`` / ``check_global_planner`` (``shared.checks``). Stepping a planner on a
view built from plain arrays, as a host simulator would each control tick::

    import numpy as np
    from services.planners import make_global_planner, make_local_planner
    from shared.planning import WorldView

    planner = make_local_planner("cnp-local-fallback")
    planner.reset()                                    # once per episode
    view = WorldView(time=0.0,                         # s; the period is taken from its deltas
                     robot=np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),  # x, y, theta, vx, vy, omega
                     goal=np.array([0.0, 13.0]),
                     obstacles=np.array([[0.2, 5.0, 0.4, 0.0, 0.0]]),  # x, y, radius, vx, vy
                     pedestrians=np.zeros((0, 5)),
                     room=np.array([-4.0, 4.0, -1.0, 14.0]))           # x_min, x_max, y_min, y_max
    twist = planner.step(view)                         # world-frame vx, vy (m/s), omega (rad/s)

    points, sigmas = make_global_planner("cnp").plan(view.robot[:2], view.goal, view.obstacles, view.room)

A local planner also follows a global path given as ``WorldView(path=points, path_sigma=sigmas)``.
"""

from __future__ import annotations

from typing import Any

from services.global_planner import registry as global_registry
from services.local_planner import registry as local_registry
from shared.checks import PlannerContractError, check_global_planner, check_local_planner
from shared.errors import ConfigError
from shared.planning import GlobalPlanner, LocalPlanner

__all__ = ["PlannerContractError", "check_global_planner", "check_local_planner", "global_planner_names",
           "local_planner_names", "make_global_planner", "make_local_planner", "make_planner", "planner_names"]


def local_planner_names() -> list[str]:
    return local_registry.names()


def global_planner_names() -> list[str]:
    return global_registry.names()


def planner_names() -> dict[str, list[str]]:
    """Every registered planner name, by kind (``local``, ``global``)."""
    return {"local": local_planner_names(), "global": global_planner_names()}


def make_local_planner(name: str, **options: Any) -> LocalPlanner:
    """A fresh local planner core by name (ConfigError for an unknown one)."""
    return local_registry.make(name, **options)


def make_global_planner(name: str, **options: Any) -> GlobalPlanner:
    """A fresh global planner core by name (ConfigError for an unknown one); ``points=``, ``weights=``."""
    return global_registry.make(name, **options)


def make_planner(kind: str, name: str, **options: Any) -> LocalPlanner | GlobalPlanner:
    """A fresh planner of ``kind`` ``local`` or ``global`` by name."""
    if kind == "local":
        return make_local_planner(name, **options)
    if kind == "global":
        return make_global_planner(name, **options)
    raise ConfigError(f"kind: {kind!r} is not 'local' or 'global'")
