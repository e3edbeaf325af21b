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

A *navigator* is what ``socnav run``, ``evaluate``, ``demo``, ``launch`` (the stacks' ``planner``
parameter) and ``collect --driver`` take as ``--planner``: a global planner (or none) whose path the
local planner gets, and that local planner. Every local planner name is a navigator without a
global planner; the composite names are listed in :data:`NAVIGATORS` (``cnp``, ``cnp-nofallback``,
``ffnn``, ``astar+dwa``). ``socnav planners`` lists every name with one line on what it is
(:func:`planner_table`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from services.global_planner import registry as global_registry
from services.local_planner import registry as local_registry
from shared.checks import PlannerContractError, check_global_planner, check_local_planner
from shared.errors import ConfigError
from shared.planning import GlobalPlanner, LocalPlanner

__all__ = ["NAVIGATORS", "Navigator", "PlannerContractError", "check_global_planner", "check_local_planner",
           "global_planner_names", "guard_expert", "local_planner_names", "make_global_planner", "make_local_planner",
           "make_planner", "navigator", "navigator_help", "navigator_names", "planner_names", "planner_table"]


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


def guard_expert(name: str) -> str | None:
    """The expert a guarded local planner hands over to, by name (None: not guarded)."""
    return local_registry.guard_expert(name)


def make_planner(kind: str, name: str, **options: Any) -> LocalPlanner | GlobalPlanner:
    """A fresh planner of ``kind`` ``local`` or ``global`` by name."""
    if kind == "local":
        return make_local_planner(name, **options)
    if kind == "global":
        return make_global_planner(name, **options)
    raise ConfigError(f"kind: {kind!r} is not 'local' or 'global'")


@dataclass(frozen=True)
class Navigator:
    """A named pair: the global planner whose path the local planner gets (None: drive at the goal)."""

    name: str
    local_planner: str
    global_planner: str | None = None
    description: str = field(default="", compare=False)
    """One line on what it is, for ``socnav planners``."""

    def parts(self) -> str:
        """What drives, in words: ``global planner 'cnp' + local planner 'cnp-switch-fallback'``."""
        local = f"local planner {self.local_planner!r}"
        return local if self.global_planner is None else f"global planner {self.global_planner!r} + {local}"


NAVIGATORS: dict[str, Navigator] = {navigator.name: navigator for navigator in (
    Navigator("cnp", "cnp-switch-fallback", "cnp",
              "the one to use: the global CNP's path, followed by the local CNPs with vo guarding them"),
    Navigator("cnp-nofallback", "cnp-switch", "cnp", "the same learned planners with no expert guarding them"),
    Navigator("ffnn", "ffnn-local", "ffnn", "the paper's feed-forward baseline, global and local"),
    Navigator("astar+dwa", "dwa", "astar", "the classical pair: grid A* on the inflated map, DWA following it"),
)}
"""The composite navigators, each available once both of its planners are registered."""

def _available(composite: Navigator) -> bool:
    return composite.local_planner in local_registry.REGISTRY and composite.global_planner in global_registry.REGISTRY


def navigator_names() -> list[str]:
    """Every name ``--planner`` takes: the available composites (in :data:`NAVIGATORS` order), then the
    local planners (sorted), so a listing or a usage message shows the navigators first."""
    composites = [name for name, composite in NAVIGATORS.items() if _available(composite)]
    return [*composites, *(name for name in local_planner_names() if name not in NAVIGATORS)]


def navigator_help(default: str | None = None) -> str:
    """``--planner``'s help: the navigators by name, then the local planners, which ``socnav
    planners`` lists with what each is."""
    composites = [name for name in navigator_names() if name in NAVIGATORS]
    shown = f" (default {default})" if default is not None else ""
    return (f"a navigator{shown}: {', '.join(composites)}; or a local planner alone, e.g. sfm "
            "(socnav planners lists every name with what it is)")


def navigator(name: str, global_planner: str | None = None, *, planner_flag: str = "--planner",
              global_flag: str = "--global-planner") -> Navigator:
    """The navigator called ``name``; a local planner name gets ``global_planner`` (if any) added.

    A composite already names its global planner, so giving another one is a ConfigError, as is an
    unknown name; both name the flag (``planner_flag`` / ``global_flag``: a stack names its
    parameters instead).
    """
    composite = NAVIGATORS.get(name)
    if composite is not None and _available(composite):
        if global_planner is not None and global_planner != composite.global_planner:
            raise ConfigError(f"{global_flag}: {name!r} already plans with {composite.global_planner!r}; "
                              f"drop {global_flag} or pick a local planner")
        return composite
    if name not in local_registry.REGISTRY:
        raise ConfigError(f"{planner_flag}: unknown planner {name!r} (known: {', '.join(navigator_names())})")
    if global_planner is not None and global_planner not in global_registry.REGISTRY:
        raise ConfigError(f"{global_flag}: unknown global planner {global_planner!r} "
                          f"(known: {', '.join(global_planner_names())})")
    return Navigator(name, name, global_planner)


def planner_table() -> list[tuple[str, str, str]]:
    """Every planner a user can choose by name as (name, kind, one line on what it is): the
    navigators first (kind ``navigator``, the line naming their parts), then the ``local`` and the
    ``global`` planners."""
    composites = [NAVIGATORS[name] for name in navigator_names() if name in NAVIGATORS]
    rows = [(c.name, "navigator", f"{c.description} (global {c.global_planner}, local {c.local_planner})")
            for c in composites]
    rows += [(name, "local", local_registry.REGISTRY.description(name)) for name in local_planner_names()]
    rows += [(name, "global", global_registry.REGISTRY.description(name)) for name in global_planner_names()]
    return rows


def build_navigator(spec: Navigator, **local_options: Any) -> tuple[LocalPlanner, Any]:
    """Fresh cores of a navigator: its local planner (built with ``local_options``, e.g.
    ``checkpoint=``) and the Replanner of its global planner (or None)."""
    replanner = None if spec.global_planner is None else global_registry.make_replanner(spec.global_planner)
    return make_local_planner(spec.local_planner, **local_options), replanner
