"""Global planner registry: planner name -> factory of a pure core (shared.planning.GlobalPlanner:
``plan(start, goal, obstacles, room) -> (points, sigmas)``), and the
:class:`~services.global_planner.core.Replanner` around one.

``cnp`` (mode selection), ``cnp-plain``, ``ffnn`` (shipped weights unless ``weights=`` names
another checkpoint), ``straight`` and ``astar`` (grid A* on the inflated static map,
services.global_planner.astar). A factory takes ``points=`` (path length) and may take
``weights=``. A new planner is one module with its core plus one ``register(name, factory,
description)`` line at the end of this file (the description: one line for ``socnav planners``).
Factories import torch lazily, so listing names is cheap.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from shared.errors import ConfigError
from shared.planning import GlobalPlanner
from shared.registry import Registry

if TYPE_CHECKING:
    from services.global_planner.core import Replanner

WEIGHTS = Path(__file__).resolve().parent / "weights"

PlannerFactory = Callable[..., GlobalPlanner]


def _straight(points: int = 101, **_: Any) -> GlobalPlanner:
    from services.global_planner.core import StraightPlanner
    return StraightPlanner(points)


def _astar(points: int = 101, **options: Any) -> GlobalPlanner:
    from services.global_planner.astar import AStarPlanner
    return AStarPlanner(points, **options)


def _cnp(mode_selection: bool) -> PlannerFactory:
    def factory(points: int = 101, weights: str | Path | None = None) -> GlobalPlanner:
        from services.global_planner.core import CNPPlanner
        return CNPPlanner(weights or WEIGHTS / "cnp.pt", mode_selection=mode_selection, points=points)
    return factory


def _ffnn(points: int = 101, weights: str | Path | None = None) -> GlobalPlanner:
    from services.global_planner.core import FFNNPlanner
    return FFNNPlanner(weights or WEIGHTS / "ffnn.pt", points=points)


REGISTRY: Registry[GlobalPlanner] = Registry("global planner")
PLANNERS = REGISTRY.factories
"""name -> factory (the registry's table)."""
register = REGISTRY.register
names = REGISTRY.names


def make(name: str, weights: str | Path | None = None, points: int = 101, **options: Any) -> GlobalPlanner:
    """A fresh planner core by name; an unknown name is a ConfigError listing the known ones."""
    if weights is not None:
        options["weights"] = weights
    return REGISTRY.make(name, points=points, **options)


def make_replanner(name: str, weights: str | None = None, points: int = 101, replan: float = 0.0) -> Replanner:
    """The Replanner of a named global planner (one torch thread: plans are small and reproducible)."""
    import torch

    from services.global_planner.core import Replanner, StraightPlanner

    if not 2 <= points <= 2048 or replan < 0:
        raise ConfigError("--points must be in [2, 2048] and --replan >= 0")
    torch.set_num_threads(1)
    return Replanner(make(name, weights, points), replan, StraightPlanner(points))


register("cnp", _cnp(True), "the global CNP with mode selection: the collision-free way round of lowest cost")
register("cnp-plain", _cnp(False), "the global CNP conditioned on start and goal alone (averages the ways round)")
register("ffnn", _ffnn, "the paper's feed-forward baseline: one path per start, goal and obstacles")
register("straight", _straight, "the straight start-goal line (the no-learning reference)")
register("astar", _astar, "grid A* on the static map inflated by the robot radius")
