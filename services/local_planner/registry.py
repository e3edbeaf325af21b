"""Local planner registry: planner name -> factory of a pure core (shared.planning.LocalPlanner).

``sfm`` (the SFM expert), ``cnp-local`` and ``ffnn-local`` (the learned local models, shipped
weights unless ``checkpoint=`` names another file), and ``cnp-local-fallback`` /
``ffnn-local-fallback`` (the same guarded by the SFM expert, services.local_planner.fallback;
``fallback=FallbackConfig(...)`` sets its thresholds); ``dwa`` registers here when its core lands.
Factories import lazily, so listing names costs nothing.
"""

from __future__ import annotations

from typing import Any, Callable

from shared.errors import ConfigError
from shared.planning import LocalPlanner

PlannerFactory = Callable[..., LocalPlanner]


def _sfm(**options: Any) -> LocalPlanner:
    from services.local_planner.expert.scalar import SFMExpert
    return SFMExpert(**options)


def _cnp_local(**options: Any) -> LocalPlanner:
    from services.local_planner.learned import CNPLocalPlanner
    return CNPLocalPlanner(**options)


def _ffnn_local(**options: Any) -> LocalPlanner:
    from services.local_planner.learned import FFNNLocalPlanner
    return FFNNLocalPlanner(**options)


def _guarded(learned_factory: PlannerFactory) -> PlannerFactory:
    def factory(**options: Any) -> LocalPlanner:
        from services.local_planner.fallback import FallbackConfig, FallbackPlanner
        config = options.pop("fallback", None) or FallbackConfig()
        return FallbackPlanner(learned_factory(**options), _sfm(), config)
    return factory


PLANNERS: dict[str, PlannerFactory] = {
    "sfm": _sfm, "cnp-local": _cnp_local, "ffnn-local": _ffnn_local,
    "cnp-local-fallback": _guarded(_cnp_local), "ffnn-local-fallback": _guarded(_ffnn_local),
}


def register(name: str, factory: PlannerFactory) -> None:
    """Add (or replace) a planner factory under ``name``."""
    PLANNERS[name] = factory


def names() -> list[str]:
    return sorted(PLANNERS)


def make(name: str, **options: Any) -> LocalPlanner:
    """A fresh planner core by name; an unknown name is a ConfigError listing the known ones."""
    factory = PLANNERS.get(name)
    if factory is None:
        raise ConfigError(f"--planner: unknown local planner {name!r} (known: {', '.join(names())})")
    return factory(**options)
