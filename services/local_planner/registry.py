"""Local planner registry: planner name -> factory of a pure core (shared.planning.LocalPlanner).

``sfm`` (the SFM expert), ``cnp-local`` and ``ffnn-local`` (the learned local models, shipped
weights unless ``checkpoint=`` names another file), and ``cnp-local-fallback`` /
``ffnn-local-fallback`` (the same guarded by the SFM expert, services.local_planner.fallback;
``fallback=FallbackConfig(...)`` sets its thresholds), ``cnp-path`` / ``cnp-path-fallback`` (the
local CNP conditioned on the global path it is given), ``cnp-crowd`` / ``cnp-crowd-fallback`` (the
same that also sees every agent near it with its velocity, learned from and guarded by ``vo``), ``cnp-switch`` / ``cnp-switch-fallback`` (``cnp-path`` where only obstacles
are in view, ``cnp-crowd`` where people are, services.local_planner.switch; guarded by ``vo``),
``dwa`` (the Dynamic Window Approach, services.local_planner.dwa), ``vo`` (sampling velocity obstacles with predicted motion, the
crowd expert, services.local_planner.vo) and ``orca`` (the robot as an ORCA agent, CrowdNav's
baseline, services.local_planner.orca). A new planner is one module with its core
plus one ``register(name, factory)`` line at the end of this file; ``shared.checks`` tells whether
it keeps the contract. Factories import lazily, so listing names costs nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from shared.planning import LocalPlanner
from shared.registry import Registry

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


def _cnp_path(**options: Any) -> LocalPlanner:
    from services.local_planner.learned import PathCNPLocalPlanner
    return PathCNPLocalPlanner(**options)


def _dwa(**options: Any) -> LocalPlanner:
    from services.local_planner.dwa import DWAPlanner
    return DWAPlanner(**options)


def _vo(**options: Any) -> LocalPlanner:
    from services.local_planner.vo import VOPlanner
    return VOPlanner(**options)


def _orca(**options: Any) -> LocalPlanner:
    from services.local_planner.orca import ORCAPlanner
    return ORCAPlanner(**options)


def _cnp_crowd(**options: Any) -> LocalPlanner:
    from services.local_planner.learned import CrowdCNPLocalPlanner
    return CrowdCNPLocalPlanner(**options)


def _cnp_switch(path_checkpoint: str | None = None, crowd_checkpoint: str | None = None,
                **options: Any) -> LocalPlanner:
    from services.local_planner.switch import SceneSwitch
    return SceneSwitch(_cnp_path(checkpoint=path_checkpoint, **options), _cnp_crowd(checkpoint=crowd_checkpoint, **options))


_cnp_switch.weights_option = "crowd_checkpoint"


def _guarded(learned_factory: PlannerFactory, expert_factory: PlannerFactory = _sfm,
             **thresholds: float) -> PlannerFactory:
    """``learned_factory``'s planner behind the fallback ``expert_factory`` (the SFM expert unless
    given); ``thresholds`` replace FallbackConfig defaults."""
    def factory(**options: Any) -> LocalPlanner:
        from services.local_planner.fallback import FallbackConfig, FallbackPlanner
        config = options.pop("fallback", None) or FallbackConfig(**thresholds)
        return FallbackPlanner(learned_factory(**options), expert_factory(), config)
    factory.expert_factory = expert_factory
    factory.weights_option = weights_option_of(learned_factory)
    return factory


def weights_option_of(factory: PlannerFactory) -> str:
    """The option that names a factory's learned checkpoint (``checkpoint`` unless it says otherwise)."""
    return getattr(factory, "weights_option", "checkpoint")


def weights_option(name: str) -> str:
    """The option of local planner ``name`` that names its learned model's checkpoint: ``checkpoint``,
    or ``crowd_checkpoint`` for the scene switches (the crowd model is the one DAgger retrains)."""
    return weights_option_of(REGISTRY.factory(name))


def guard_expert(name: str) -> str | None:
    """The name of the expert a guarded planner hands over to (None: not guarded), without
    building (or loading the model of) the planner itself."""
    expert_factory = getattr(REGISTRY.factory(name), "expert_factory", None)
    return None if expert_factory is None else str(expert_factory().name)


PATH_FALLBACK = {"horizon": 0.5, "max_sigma": 0.45, "margin": 0.0}
"""``cnp-path-fallback``'s thresholds, chosen on validation suites (seeds 3030 and 4040, disjoint
from training and from the reported suites). A 0.5 s horizon is the time to brake from 0.8 m/s at
1.5 m/s^2, so no extra margin: predicted contact within it is the hand-over. The defaults flagged
the model's proposals in gaps a few cm wider than the robot (and its wider sigma there) and handed
those passages to an expert that stalls in them: 0.983 vs 0.997 success on 300 seed-4040
``multi-static`` scenes, with no collision either way."""


CROWD_FALLBACK = {**PATH_FALLBACK, "horizon": 1.0 / 1.5, "pedestrian_horizon": 1.0, "stall_window": 2.0,
                  "periods_in_horizon": 1.0, "max_crowd_period": 0.15}
"""``cnp-crowd-fallback``'s thresholds (``vo`` takes over): ``cnp-path-fallback``'s, with the horizon
the time to brake from ``cnp-crowd``'s and ``vo``'s 1.0 m/s at 1.5 m/s^2 (with 0.5 s, the time
from 0.8 m/s, ``vo`` took over 0.55 s before a contact it could no longer avoid), plus the stall
check (less than 0.2 m closer to the goal in 2 s: ``cnp-crowd`` stopped in front of people who had
stopped, where ``vo`` goes round) and one control period added to the collision check's horizon.
On the validation suites (seed 3030) the stall check took ``circle-crossing`` from 0.960 to 0.985
success with the robot invisible and from 0.975 to 1.000 with it visible (every timeout gone),
and changed nothing on 20 humans, ``crowd`` and ``multi``; the period took the invisible suite at
4 Hz from 0.950 to 0.960 and left it at 20 Hz unchanged (0.985); the longer horizon changed no
outcome there (``multi``, ``multi-static``, 5 humans invisible and visible, 20 humans). People get
a 1.0 s look ahead (``pedestrian_horizon``): among 20 humans who do not see the robot, ``vo`` needs
the extra time to get out of a person's way (chosen on 600 validation scenes of seeds 3030, 4040
and 5050; figures in the README's crowd section). Obstacles keep the shorter horizon, so rooms
without people drive as before. At control periods beyond 0.15 s ``vo`` drives while people are in view
(``max_crowd_period``): the learned planners saw 20 Hz demonstrations only; at 10 Hz the guarded
learner matched 20 Hz, at 4 Hz it fell behind ``vo`` alone on every crowd suite (README) but not
in rooms of obstacles (``multi`` 1.000 either way)."""


REGISTRY: Registry[LocalPlanner] = Registry("local planner")
PLANNERS = REGISTRY.factories
"""name -> factory (the registry's table)."""
register = REGISTRY.register
names = REGISTRY.names
make = REGISTRY.make

register("sfm", _sfm)
register("dwa", _dwa)
register("vo", _vo)
register("orca", _orca)
register("cnp-local", _cnp_local)
register("ffnn-local", _ffnn_local)
register("cnp-local-fallback", _guarded(_cnp_local))
register("ffnn-local-fallback", _guarded(_ffnn_local))
register("cnp-path", _cnp_path)
register("cnp-path-fallback", _guarded(_cnp_path, **PATH_FALLBACK))
register("cnp-crowd", _cnp_crowd)
register("cnp-crowd-fallback", _guarded(_cnp_crowd, _vo, **CROWD_FALLBACK))
register("cnp-switch", _cnp_switch)
register("cnp-switch-fallback", _guarded(_cnp_switch, _vo, **CROWD_FALLBACK))
