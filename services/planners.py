"""socnav's planners by name, for embedding them elsewhere (another simulator, a ROS node).

A local planner turns a ``shared.planning.WorldView`` into a world-frame ``Twist``; a global
planner turns start, goal, obstacles and room into a path with per-point sigma::

    from services.planners import make_local_planner
    planner = make_local_planner("cnp-local-fallback")
    twist = planner.step(view)
"""

from __future__ import annotations

from typing import Any

from services.global_planner import registry as global_registry
from services.local_planner import registry as local_registry


def local_planner_names() -> list[str]:
    return local_registry.names()


def global_planner_names() -> list[str]:
    return global_registry.names()


def make_local_planner(name: str, **options: Any):
    """A fresh local planner core by name (ConfigError for an unknown one)."""
    return local_registry.make(name, **options)


def make_global_planner(name: str, **options: Any):
    """A fresh global planner core by name (ConfigError for an unknown one)."""
    return global_registry.make(name, **options)
