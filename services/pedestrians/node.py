"""``socnav pedestrians``: the crowd (services.pedestrians.make_crowd: SFM or ORCA by the scenario's
``pedestrian_model``) as a Zenoh service.

Reads the robot ``state`` and ``obstacles``, writes ``socnav/world/pedestrians``. Lockstep: answers
tick k with Pedestrians seq k+1 = ``crowd.step(dt, robot_k, obstacles_k)`` (tick 0 also with seq 0,
its initial states); asked for tick k again (the sim re-published it), it sends seq k too, the
states its answer to tick k-1 carried, in case that was what went missing; see shared.node for the
protocol. Realtime: each new state_k gives Pedestrians seq k+1 from the newest obstacles. Publishes its initial states
(seq 0) at startup, every 0.1 s until the first ClockTick.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

import numpy as np

from shared import keys
from shared.bus import Bus, add_zenoh_arguments, resolve_timing_alias
from shared.cli import add_scenario_arguments, command_parser
from shared.episode import stamp_of
from shared.messages import Obstacles, Pedestrians, RobotState
from shared.node import (
    ANNOUNCE_PERIOD,
    TIMINGS,
    Participant,
    add_timing_arguments,
    load_scenario,
    node_bus,
    stop_event,
)
from shared.wire import obstacles_array, pedestrians_message, robot_array

log = logging.getLogger("socnav.pedestrians")


class PedestriansNode(Participant):
    """Steps the crowd once per tick (lockstep) or per new robot state (realtime)."""

    service = "pedestrians"
    reads = ("state", "world/obstacles", "clock")
    writes = ("world/pedestrians",)

    def __init__(self, bus: Bus, scenario, robot: str, timing: str, dt: float, stop):
        super().__init__(bus, timing, dt, stop, robot)
        self.keys = keys.RobotKeys(robot)
        self.scenario = scenario
        self._announced = float("-inf")
        self.reset()

    def reset(self) -> None:
        from services.pedestrians import make_crowd
        self.crowd = make_crowd(self.scenario)
        self._states = self.crowd.states()
        self._seq = 0
        self._before: tuple[np.ndarray, int, float] | None = None
        """(states, tick, dt) of the last tick answered, before the crowd stepped."""

    def _publisher(self):
        return self.publisher(self.keys.pedestrians, Pedestrians)

    def on_ready(self) -> None:
        self._announce()

    def idle(self) -> None:
        """Re-announce the initial states until the sim's clock starts (peer links come up late)."""
        if self.store.newest("clock")[0] is None and time.monotonic() - self._announced >= ANNOUNCE_PERIOD:
            self._announce()

    def _announce(self) -> None:
        self._announced = time.monotonic()
        self._publisher().put(pedestrians_message(self.crowd.states(), stamp_of(0, self.default_dt), 0))

    def needs(self, k: int) -> list[tuple[str, int]]:
        return [("clock", k), ("state", k), ("world/obstacles", k)]

    def answer_tick(self, k: int, inputs) -> list:
        dt = inputs["clock"].dt
        if self._seq != k:
            log.warning("crowd is at seq %d but tick %d came", self._seq, k)
        self._before = (self._states, k, dt)
        self._advance(dt, inputs["state"], inputs["world/obstacles"])
        following = (self._publisher(), pedestrians_message(self._states, stamp_of(k + 1, dt), k + 1))
        return [self._current(), following] if k == 0 else [following]

    def _current(self) -> tuple:
        """Seq k of the last tick answered: the states the tick started from (built only when sent)."""
        states, k, dt = self._before
        return self._publisher(), pedestrians_message(states, stamp_of(k, dt), k)

    def resend(self, answer: list) -> list:
        """Tick k again: seq k (the states the answer to tick k-1 carried) before the answer itself
        (tick 0's answer holds it already)."""
        if self._before is None or self._before[1] == 0:
            return answer
        return [self._current(), *answer]

    def answer_state(self, state: RobotState) -> list:
        obstacles, _ = self.store.newest("world/obstacles")
        clock, _ = self.store.newest("clock")
        dt = self.dt_of(clock)
        self._advance(dt, state, obstacles)
        return [(self._publisher(), pedestrians_message(self._states, state.stamp + dt, state.seq + 1))]

    def _advance(self, dt: float, state: RobotState, obstacles: Obstacles | None) -> None:
        obstacle_rows = obstacles_array(obstacles) if obstacles is not None else np.zeros((0, 5))
        self._states = self.crowd.step(dt, robot_array(state), obstacle_rows)
        self._seq = state.seq + 1


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    add_scenario_arguments(parser)
    add_timing_arguments(parser, participant=True)
    add_zenoh_arguments(parser, timing_aliases=TIMINGS)
    return parser


def run(args: argparse.Namespace, bus: Bus | None = None, stop: threading.Event | None = None) -> int:
    """The service; ``bus`` and ``stop`` are given when it shares a process (``socnav compose``)."""
    resolve_timing_alias(args)
    scenario = load_scenario(args.scenario, args.scenario_name)
    stop = stop or stop_event()
    with node_bus(args, bus) as session:
        return PedestriansNode(session, scenario, args.robot, args.timing, args.dt, stop).run()
