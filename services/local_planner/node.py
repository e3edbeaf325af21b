"""``socnav local-planner``: a local planner core (by name, services.local_planner.registry) as a
Zenoh service.

Reads ``state``, ``goal``, ``obstacles``, ``pedestrians`` (and ``path`` when a global planner
publishes one), writes ``cmd_vel`` (CONTROL QoS; RELIABLE in lockstep). Lockstep: answers tick k
with VelocityCommand seq k computed from ``view_from_messages(state_k, goal_k, obstacles_k,
pedestrians_k[, path_k])``, exactly the in-process runner's view_k (see shared.node);
``path_k`` only with ``--path`` (a lockstep global planner runs), else the newest path if any. Realtime: each
new state gives a command from the newest goal, obstacles and pedestrians; no goal, no command.
Pedestrians older than ``PEDESTRIANS_STALE`` (0.5 s, by receive time) are not trusted to be where
they were: the command is then held to ``BLIND_SPEED`` until fresh ones arrive (counted in
``blind_answers``, logged when it starts and ends). A global planner that goes away (its
liveliness token vanishes) leaves its last path in use; that is logged, counted in ``paths_kept``
and said on ``socnav/<robot>/events/local-planner`` (Notice ``path_kept``), and the first new path
after it is said there too (``path_restored``).

Every command is finite and within ``--max-speed`` / ``--max-omega`` (a non-finite twist becomes
zero, an over-limit one is scaled down keeping its direction); the simulator's kinematics limits
apply on top.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

from services.local_planner import registry
from shared import keys
from shared.bus import CONTROL, RELIABLE, Bus, add_zenoh_arguments, resolve_timing_alias
from shared.cli import command_parser
from shared.errors import ConfigError
from shared.messages import Goal, Notice, PlannedPath, RobotState, VelocityCommand
from shared.node import TIMINGS, Participant, add_timing_arguments, node_bus, stop_event
from shared.planning import DEFAULT_MAX_OMEGA, DEFAULT_MAX_SPEED, safe_twist, twist_to_command, view_from_messages

log = logging.getLogger("socnav.local_planner")

PEDESTRIANS_STALE = 0.5
"""s: pedestrian states older than this (by receive time) are not trusted to be current."""
BLIND_SPEED = 0.3
"""m/s: the speed limit while the pedestrians are stale."""


def fallback_reason(planner) -> str:
    """Why a guarded planner's expert drove its last tick: the check that failed, ``hold`` while the
    expert keeps the wheel after a doubt, empty when the learned planner drove (or no guard)."""
    expert = getattr(planner, "expert", None)
    if expert is None or getattr(planner, "last_source", None) != expert.name:
        return ""
    reason = getattr(planner, "last_reason", None)
    return str(reason.value) if reason is not None else "hold"


class LocalPlannerNode(Participant):
    """Runs one planner core; the world view is rebuilt from bus messages at every answer."""

    service = "local-planner"
    reads = ("state", "goal", "world/obstacles", "world/pedestrians", "path", "clock")
    writes = ("cmd_vel", "notices")

    def __init__(self, bus: Bus, planner, robot: str, timing: str, dt: float, stop, *,
                 wait_for_pedestrians: bool = True, max_speed: float = DEFAULT_MAX_SPEED,
                 max_omega: float = DEFAULT_MAX_OMEGA, wait_for_path: bool = False):
        robot_keys = self.keys = keys.RobotKeys(robot)
        super().__init__(bus, timing, dt, stop, robot)
        self.planner = planner
        self.wait_for_pedestrians = wait_for_pedestrians
        self.wait_for_path = wait_for_path
        self.max_speed, self.max_omega = max_speed, max_omega
        self._warned_no_goal = False
        self._blind = False
        self._kept: PlannedPath | None = None
        self._notices = bus.publisher(robot_keys.notice(self.service), Notice, RELIABLE)
        self._notice_lock = threading.Lock()
        self.stats.update(blind_answers=0, paths_kept=0)
        planner.reset()

    def on_ready(self) -> None:
        self.bus.watch_liveliness(self.keys.alive("global-planner"), self._on_global_planner)

    def _notice(self, kind: str, detail: str) -> None:
        """Say a degraded mode entered or left on this service's notice key, stamped with the
        newest state's sim time (from the liveliness callback or an answer: hence the lock)."""
        state, _ = self.store.newest("state")
        with self._notice_lock:
            self._notices.put(Notice(stamp=state.stamp if state is not None else 0.0, seq=self._notices.next_seq(),
                                     service=self.service, kind=kind, detail=detail))

    def _on_global_planner(self, _key: str, alive: bool) -> None:
        path, _ = self.store.newest("path")
        if not alive and path is not None:
            self.stats["paths_kept"] += 1
            self._kept = path
            detail = f"global planner gone: keeping its last path ({len(path.points)} points, seq {path.seq})"
            log.warning("%s", detail)
            self._notice("path_kept", detail)

    def _check_restored(self, path: PlannedPath | None) -> None:
        """The first path other than the one kept ends the degraded mode."""
        kept = self._kept
        if kept is not None and path is not None and path is not kept:
            self._kept = None
            detail = f"new path from {path.planner or 'the global planner'} ({len(path.points)} points, seq {path.seq})"
            log.warning("%s", detail)
            self._notice("path_restored", detail)

    def reset(self) -> None:
        self.planner.reset()

    def ready(self) -> bool:
        """Lockstep with pedestrians: only once the pedestrians -> planner data path has worked."""
        if self.timing != "lockstep" or not self.wait_for_pedestrians:
            return True
        return self.store.newest("world/pedestrians")[0] is not None

    def needs(self, k: int) -> list[tuple[str, int]]:
        wanted = [("clock", k), ("state", k), ("goal", k), ("world/obstacles", k)]
        if self.wait_for_pedestrians:
            wanted.append(("world/pedestrians", k))
        if self.wait_for_path:
            wanted.append(("path", k))
        return wanted

    def _command(self, state: RobotState, goal: Goal, obstacles, pedestrians, seq: int,
                 path: PlannedPath | None = None, max_speed: float | None = None) -> VelocityCommand:
        if path is None:
            path, _ = self.store.newest("path")
        self._check_restored(path)
        view = view_from_messages(state, goal, obstacles, pedestrians, path)
        twist = safe_twist(self.planner.step(view), self.max_speed if max_speed is None else max_speed,
                           self.max_omega)
        source = getattr(self.planner, "last_source", self.planner.name)  # a guarded planner says who drove
        return twist_to_command(twist, state.theta, state.stamp, seq, source, fallback_reason(self.planner))

    def _publisher(self):
        return self.publisher(self.keys.cmd_vel, VelocityCommand, CONTROL)

    def answer_tick(self, k: int, inputs) -> list:
        command = self._command(inputs["state"], inputs["goal"], inputs["world/obstacles"],
                                inputs.get("world/pedestrians"), k, inputs.get("path"))
        return [(self._publisher(), command)]

    def answer_state(self, state: RobotState) -> list:
        goal, _ = self.store.newest("goal")
        if goal is None:
            if not self._warned_no_goal:
                log.warning("no goal yet: not driving")
                self._warned_no_goal = True
            return []
        obstacles, _ = self.store.newest("world/obstacles")
        pedestrians, received = self.store.newest("world/pedestrians")
        age = time.monotonic() - received
        blind = pedestrians is not None and bool(pedestrians.pedestrians) and age > PEDESTRIANS_STALE
        if blind != self._blind:
            self._blind = blind
            if blind:
                log.warning("pedestrians %.2f s old: driving at most %.1f m/s until fresh ones arrive", age, BLIND_SPEED)
            else:
                log.warning("pedestrians fresh again: full speed")
        self.stats["blind_answers"] += blind
        command = self._command(state, goal, obstacles, pedestrians, state.seq,
                                max_speed=min(self.max_speed, BLIND_SPEED) if blind else self.max_speed)
        return [(self._publisher(), command)]


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--planner", default="sfm", help=f"planner core (known: {', '.join(registry.names())})")
    parser.add_argument("--no-pedestrians", action="store_true",
                        help="lockstep: do not wait for pedestrians (no pedestrians service runs)")
    parser.add_argument("--path", action="store_true",
                        help="lockstep: wait for the global planner's path of each tick (a global planner runs)")
    parser.add_argument("--max-speed", type=float, default=DEFAULT_MAX_SPEED,
                        help=f"command speed limit, m/s (default {DEFAULT_MAX_SPEED})")
    parser.add_argument("--max-omega", type=float, default=DEFAULT_MAX_OMEGA,
                        help=f"command turn-rate limit, rad/s (default {DEFAULT_MAX_OMEGA})")
    add_timing_arguments(parser, participant=True)
    add_zenoh_arguments(parser, timing_aliases=TIMINGS)
    return parser


def run(args: argparse.Namespace, bus: Bus | None = None, stop: threading.Event | None = None) -> int:
    """The service; ``bus`` and ``stop`` are given when it shares a process (``socnav compose``)."""
    resolve_timing_alias(args)
    planner = registry.make(args.planner)
    if getattr(planner, "privileged", False):
        raise ConfigError(f"--planner {args.planner}: is told the episode's future, so it runs only in process "
                          "(socnav evaluate, socnav collect), not as a service")
    if "torch" in sys.modules:  # a learned planner: small batches, where a thread pool only adds wake-ups
        sys.modules["torch"].set_num_threads(1)
    stop = stop or stop_event()
    with node_bus(args, bus) as session:
        node = LocalPlannerNode(session, planner, args.robot, args.timing, args.dt, stop,
                                wait_for_pedestrians=not args.no_pedestrians,
                                max_speed=args.max_speed, max_omega=args.max_omega, wait_for_path=args.path)
        return node.run()
