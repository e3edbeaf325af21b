"""``socnav global-planner``: a global planner core (cnp, cnp-plain, ffnn, straight) as a Zenoh service.

Reads the robot's ``goal``, ``state`` and ``obstacles``; writes ``path`` (points with per-point
sigma). :class:`Replanner` is the pure part, shared with the in-process runner: it plans from
the robot's position when a goal arrives that differs from the one planned for (by more than
``GOAL_MOVED`` m), every ``--replan`` s of sim time if that is set, and when the plan stops
being useful (progress stalls, the robot leaves the path's corridor, an unknown static obstacle
blocks it, a moving one is about to cross it; ``core.ReplanConfig``), each reason logged and
counted in ``reasons``. Moving obstacles are planned round where they will be (``Replanner.predicted``).

A learned planner asked about a start or goal far from its training data can return a path
that leaves the room or misses its ends (the shipped CNP does for a start mid-room). A plan is
used only if it is finite, stays in the room, starts and ends within ``END_TOLERANCE`` of the
robot and the goal and keeps ``CLEARANCE_MARGIN`` beyond the robot radius from static obstacles
and walls; otherwise the straight line is used instead (``PlannedPath.planner`` says which), and
``rejected`` counts it.

Timing (shared.node): plans run on the node's worker thread, never in a Zenoh callback (a
callback that plans for a second holds the link it came on, and the router holds the senders
behind it). In realtime each newest state may trigger a plan; a new plan is
published at once (RELIABLE) and the current one again every ``REPUBLISH`` s of sim time with the
same seq, so a local planner that joins late (a hot swap) or missed it gets it. In lockstep the service is a
participant: it answers tick k with ``PlannedPath`` seq k (a new plan or the current one again) from
exactly ``goal_k``, ``state_k`` and ``obstacles_k``, and a local planner started with ``--path``
waits for it, so a distributed run with a global planner is as reproducible as the in-process
one (``socnav run --global-planner NAME``).
"""

from __future__ import annotations

import argparse
import logging
import threading
from dataclasses import replace

import numpy as np

from services.global_planner import core, registry
from shared import keys
from shared.bus import RELIABLE, Bus, add_zenoh_arguments, resolve_timing_alias
from shared.cli import command_parser
from shared.messages import Goal, Obstacles, PlannedPath, RobotState
from shared.node import TIMINGS, Participant, add_timing_arguments, node_bus, stop_event
from shared.planning import WorldView, view_from_messages

log = logging.getLogger("socnav.global_planner")

SERVICE = "global-planner"
REPUBLISH = 1.0


def _view(state: RobotState, goal: Goal, obstacles: Obstacles | None) -> WorldView:
    """The planner's view of the newest messages; the default room until obstacles (and a room) arrive."""
    view = view_from_messages(state, goal, obstacles, None)
    return view if obstacles is not None else replace(view, room=core.DEFAULT_ROOM)


class GlobalPlannerNode(Participant):
    """Runs a :class:`Replanner` against the simulator's ticks (lockstep) or states (realtime)."""

    service = SERVICE
    reads = ("state", "goal", "world/obstacles", "clock")
    writes = ("path",)
    answers_in_callback = False
    """A plan takes up to seconds (mode selection over many obstacles, far from the training data),
    so the worker plans; the callbacks only store the newest inputs and keep the link flowing."""

    def __init__(self, bus: Bus, replanner: core.Replanner, robot: str, timing: str, dt: float, stop):
        self.keys = keys.RobotKeys(robot)
        super().__init__(bus, timing, dt, stop, robot)
        self.replanner = replanner
        self.published = 0
        self._sent_at = -np.inf

    def reset(self) -> None:
        self.replanner.reset()

    def needs(self, k: int) -> list[tuple[str, int]]:
        return [("clock", k), ("state", k), ("goal", k), ("world/obstacles", k)]

    def _plan(self, state: RobotState, goal: Goal, obstacles: Obstacles | None) -> bool:
        rejected = self.replanner.rejected
        planned = self.replanner.update(_view(state, goal, obstacles))
        if self.replanner.rejected > rejected:
            log.warning("rejected plan (unusable or too close) for goal (%.2f, %.2f) from (%.2f, %.2f): %s "
                        "(%d so far)", goal.x, goal.y, state.x, state.y,
                        f"used {self.replanner.source}'s" if planned else "no path", self.replanner.rejected)
        if planned and self.replanner.last_reason is not core.ReplanReason.NEW_GOAL:
            log.info("replanned at %.2f s (%s) from (%.2f, %.2f); reasons so far %s", state.stamp,
                     self.replanner.last_reason, state.x, state.y,
                     {str(k): v for k, v in self.replanner.reasons.items()})
        return planned

    def answer_tick(self, k: int, inputs) -> list:
        self._plan(inputs["state"], inputs["goal"], inputs["world/obstacles"])
        path = self.replanner.message(inputs["state"].stamp, k)
        return [] if path is None else [(self.publisher(self.keys.path, PlannedPath, RELIABLE), path)]

    def answer_state(self, state: RobotState) -> list:
        goal, _ = self.store.newest("goal")
        if goal is None:
            return []
        if self._plan(state, goal, self.store.newest("world/obstacles")[0]):
            self.published += 1
            log.info("path %d to (%.2f, %.2f) by %s", self.published - 1, goal.x, goal.y, self.replanner.source)
        elif self.replanner.points is None or state.stamp - self._sent_at < REPUBLISH:
            return []
        self._sent_at = state.stamp
        return [(self.publisher(self.keys.path, PlannedPath, RELIABLE), self.replanner.message(state.stamp,
                                                                                        self.published - 1))]


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--planner", default="cnp", choices=registry.names(), help="global planner (default cnp)")
    parser.add_argument("--weights", default=None, help="checkpoint for cnp/cnp-plain/ffnn (default: shipped)")
    parser.add_argument("--points", type=int, default=101, help="path points (default 101)")
    parser.add_argument("--replan", type=float, default=0.0, metavar="S",
                        help="also re-plan every S seconds of sim time (default 0: only for a new goal)")
    add_timing_arguments(parser, participant=True)
    add_zenoh_arguments(parser, timing_aliases=TIMINGS)
    return parser


def run(args: argparse.Namespace, bus: Bus | None = None, stop: threading.Event | None = None) -> int:
    """The service; ``bus`` and ``stop`` are given when it shares a process (``socnav compose``)."""
    resolve_timing_alias(args)
    replanner = registry.make_replanner(args.planner, args.weights, args.points, args.replan)
    stop = stop or stop_event()
    with node_bus(args, bus) as session:
        return GlobalPlannerNode(session, replanner, args.robot, args.timing, args.dt, stop).run()
