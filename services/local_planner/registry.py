"""Local planner registry: planner name -> factory of a pure core (shared.planning.LocalPlanner).

``sfm`` (the SFM expert), ``cnp-local`` and ``ffnn-local`` (the learned local models, shipped
weights unless ``checkpoint=`` names another file), and ``cnp-local-fallback`` /
``ffnn-local-fallback`` (the same guarded by the SFM expert, services.local_planner.fallback;
``fallback=FallbackConfig(...)`` sets its thresholds), ``cnp-path`` / ``cnp-path-fallback`` (the
local CNP conditioned on the global path it is given), ``cnp-crowd`` / ``cnp-crowd-fallback`` (the
same that also sees every agent near it with its velocity, learned from and guarded by ``vo``), ``cnp-switch`` / ``cnp-switch-fallback`` (``cnp-path`` where only obstacles
are in view, ``cnp-crowd`` where people are, services.local_planner.switch; guarded by ``vo``),
``dwa`` (the Dynamic Window Approach, services.local_planner.dwa), ``vo`` (sampling velocity obstacles with predicted motion, the
crowd expert, services.local_planner.vo), ``vo-privileged`` (``vo`` told the crowd's future, a teacher
that runs only in process, services.local_planner.vo_privileged) and ``orca`` (the robot as an ORCA agent, CrowdNav's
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


def _vo_privileged(**options: Any) -> LocalPlanner:
    from services.local_planner.vo_privileged import PrivilegedVO
    return PrivilegedVO(**options)


def _orca(**options: Any) -> LocalPlanner:
    from services.local_planner.orca import ORCAPlanner
    return ORCAPlanner(**options)


def _cnp_crowd(**options: Any) -> LocalPlanner:
    """The crowd CNP of the checkpoint's head: a candidate scorer (``crowd-candidates``) or a
    Gaussian one (``crowd-local``)."""
    from services.local_planner.candidates import HEAD, CandidateCrowdPlanner
    from services.local_planner.learned import WEIGHTS, CrowdCNPLocalPlanner
    from shared.checkpoint_file import read_checkpoint

    checkpoint = options.get("checkpoint") or WEIGHTS / "cnp_crowd.pt"
    if read_checkpoint(checkpoint).meta.get("head") == HEAD:
        return CandidateCrowdPlanner(**options)
    return CrowdCNPLocalPlanner(**options)


def _cnp_human(**options: Any) -> LocalPlanner:
    """The crowd CNP learned from real people (``cnp_human.pt``; services.learning.from_people)."""
    from services.local_planner.learned import WEIGHTS

    return _cnp_crowd(**{**options, "checkpoint": options.get("checkpoint") or WEIGHTS / "cnp_human.pt"})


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
"""``cnp-path-fallback``'s thresholds, chosen on validation suites (docs/learning.md). A 0.5 s horizon is
the time to brake from 0.8 m/s at 1.5 m/s^2, so no extra margin: a contact predicted within it is the
hand-over. Tighter defaults handed passages a few cm wider than the robot to an expert that stalls in them."""


CROWD_FALLBACK = {**PATH_FALLBACK, "horizon": 1.0 / 1.5, "pedestrian_horizon": 1.0, "stall_window": 2.0,
                  "periods_in_horizon": 1.0, "max_crowd_period": 0.15}
"""``cnp-crowd-fallback``'s thresholds (``vo`` takes over), chosen on validation suites (docs/crowds.md):
``cnp-path-fallback``'s, with the horizon the time to brake from 1.0 m/s at 1.5 m/s^2 (``cnp-crowd``'s
and ``vo``'s top speed), a 1.0 s look ahead for people (``vo`` needs the time to get out of the way of
people who do not see the robot; obstacles keep the shorter horizon, so rooms without people drive as
before), the stall check (less than 0.2 m closer to the goal in 2 s: the learner had stopped in front
of people who had stopped, where ``vo`` goes round), one control period added to the horizon (a
command is held that long), and ``vo`` driving among people at control periods beyond 0.15 s, which
the learned planner was not shown."""


REGISTRY: Registry[LocalPlanner] = Registry("local planner")
PLANNERS = REGISTRY.factories
"""name -> factory (the registry's table)."""
register = REGISTRY.register
names = REGISTRY.names
make = REGISTRY.make

register("sfm", _sfm,
         "the Social Force Model expert: the demonstrator the learned planners copy")
register("dwa", _dwa,
         "the Dynamic Window Approach (classical baseline)")
register("vo", _vo,
         "sampling velocity obstacles with every agent's predicted motion: the crowd expert")
register("vo-privileged", _vo_privileged,
         "vo told the crowd's future tracks: a teacher for slow control rates (in process only)")
register("orca", _orca,
         "the robot as an ORCA agent through RVO2 (CrowdNav's baseline)")
register("cnp-local", _cnp_local,
         "the paper's local CNP learned from sfm demonstrations, driving at the goal")
register("ffnn-local", _ffnn_local,
         "the paper's feed-forward local baseline, learned from the same demonstrations")
register("cnp-local-fallback", _guarded(_cnp_local),
         "cnp-local guarded by sfm, which drives where the network is unsure or would collide")
register("ffnn-local-fallback", _guarded(_ffnn_local),
         "ffnn-local guarded by sfm")
register("cnp-path", _cnp_path,
         "the local CNP conditioned on the global path it is given (learned from sfm)")
register("cnp-path-fallback", _guarded(_cnp_path, **PATH_FALLBACK),
         "cnp-path guarded by sfm")
register("cnp-crowd", _cnp_crowd,
         "cnp-path that also sees every agent near it with its velocity, learned from vo")
register("cnp-crowd-fallback", _guarded(_cnp_crowd, _vo, **CROWD_FALLBACK),
         "cnp-crowd guarded by vo")
register("cnp-human", _cnp_human,
         "cnp-crowd learned from real people's walks (ETH/UCY without ZARA02), not from an expert")
register("cnp-human-fallback", _guarded(_cnp_human, _vo, **CROWD_FALLBACK),
         "cnp-human guarded by vo")
register("cnp-switch", _cnp_switch,
         "cnp-path where only obstacles are in view, cnp-crowd where people are")
register("cnp-switch-fallback", _guarded(_cnp_switch, _vo, **CROWD_FALLBACK),
         "cnp-switch guarded by vo (the cnp navigator's local planner)")
