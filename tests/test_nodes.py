"""The service nodes as real OS processes over Zenoh: watchdog, bad input, shutdown, answers."""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time

import pytest

from shared import keys
from shared.bus import CONTROL, RELIABLE, STREAM, Bus, ZenohOptions
from shared.messages import ClockTick, Goal, ObstacleState, Obstacles, RobotState, Room, VelocityCommand
from shared.scenarios import parse, save

from conftest import zenoh_cli_flags

ROBOT = keys.RobotKeys()
QUIET = ("--log-level", "WARNING")


def _scenario_file(tmp_path, time_limit: float = 60.0):
    scenario = parse({"name": "long-corridor", "time_limit": time_limit,
                      "robot": {"start": [0.0, 0.0], "goal": [0.0, 13.0]}})
    path = tmp_path / "scenario.json"
    save(scenario, path)
    return path


class Recorder:
    """Collects decoded messages on one key with their wall-clock receive times."""

    def __init__(self, bus: Bus, key: str, message_type):
        self.items: list[tuple[float, object]] = []
        self.cond = threading.Condition()
        bus.subscribe(key, message_type, self._on)

    def _on(self, _key, message) -> None:
        with self.cond:
            self.items.append((time.monotonic(), message))
            self.cond.notify_all()

    def wait_for(self, predicate, timeout: float):
        """The first (time, message) satisfying predicate, waiting up to timeout s (None if none)."""
        deadline = time.monotonic() + timeout
        seen = 0
        with self.cond:
            while True:
                for item in self.items[seen:]:
                    if predicate(item):
                        return item
                seen = len(self.items)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)


def _wait_alive(bus: Bus, service: str, timeout: float = 20.0) -> None:
    seen = threading.Event()
    bus.watch_liveliness(keys.alive(service), lambda _k, alive: alive and seen.set())
    assert seen.wait(timeout), f"{service} never came alive"


def _speed(state: RobotState) -> float:
    return math.hypot(state.vx, state.vy)


def _exit_code(child, timeout: float = 15.0) -> int:
    try:
        return child.wait(timeout=timeout)
    except Exception:  # noqa: BLE001
        pytest.fail(f"process did not exit: {child.args}")


def test_realtime_watchdog_stops_the_robot_after_the_planner_is_killed(processes, zenoh_endpoint, tmp_path):
    scenario = _scenario_file(tmp_path)
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(scenario), "--timing", "realtime",
                           "--participants", "local-planner", "--max-ticks", "600",
                           *zenoh_cli_flags(zenoh_endpoint, "listen"))
    planner = processes.socnav(*QUIET, "local-planner", "--planner", "sfm",
                               *zenoh_cli_flags(zenoh_endpoint, "connect"))
    with Bus.open(ZenohOptions(connect=[zenoh_endpoint], multicast=False)) as bus:
        states = Recorder(bus, ROBOT.state, RobotState)
        assert states.wait_for(lambda item: _speed(item[1]) > 0.5, 30.0), "the planner never drove the robot"
        time.sleep(0.3)
        killed_at = time.monotonic()
        os.killpg(planner.pid, signal.SIGKILL)
        stopped = states.wait_for(lambda item: item[0] > killed_at and _speed(item[1]) == 0.0, 3.0)
        assert stopped is not None, "the robot never stopped"
        latency = stopped[0] - killed_at
        moving_after = [m for t, m in states.items if killed_at < t < stopped[0]]
        assert all(_speed(m) > 0.0 for m in moving_after)
        assert latency <= 0.55, f"stopped {latency:.3f} s after the kill"
        later = states.wait_for(lambda item: item[0] > stopped[0] + 0.3, 2.0)
        assert later is not None and _speed(later[1]) == 0.0 and later[1].omega == 0.0
        print(f"watchdog stop latency {latency * 1000:.0f} ms")
    assert sim.poll() is None, "the sim must keep running without a planner"


def test_nodes_survive_garbage_and_keep_answering(processes, zenoh_endpoint, tmp_path):
    """Bad bytes on every input key: the sim and the planner keep running and still answer."""
    scenario = _scenario_file(tmp_path)
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(scenario), "--timing", "realtime",
                           "--participants", "", "--max-ticks", "2000",
                           *zenoh_cli_flags(zenoh_endpoint, "listen"))
    planner = processes.socnav(*QUIET, "local-planner", "--timing", "realtime", "--robot", "probe",
                               *zenoh_cli_flags(zenoh_endpoint, "connect"))
    probe = keys.RobotKeys("probe")
    with Bus.open(ZenohOptions(connect=[zenoh_endpoint], multicast=False)) as bus:
        states = Recorder(bus, ROBOT.state, RobotState)
        commands = Recorder(bus, probe.cmd_vel, VelocityCommand)
        _wait_alive(bus, "local-planner")
        assert states.wait_for(lambda item: True, 20.0), "sim publishes no state"
        garbage = [b"", b"\x00\xff\xfe", b"\x93not msgpack", json.dumps({"x": 1}).encode(),
                   VelocityCommand(stamp=0.0, seq=0, vx=1.0, vy=0.0, omega=0.0).to_msgpack()[:-3],
                   Goal(stamp=0.0, seq=0, x=1.0, y=1.0).to_msgpack()]
        for key in (ROBOT.cmd_vel, keys.PEDESTRIANS, probe.state, probe.goal, keys.OBSTACLES, keys.CLOCK):
            for payload in garbage:
                bus.session.put(key, payload)
        time.sleep(0.3)
        assert sim.poll() is None and planner.poll() is None

        cmd = bus.publisher(ROBOT.cmd_vel, VelocityCommand, CONTROL)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not states.wait_for(lambda item: item[1].vx > 0.2, 0.0):
            cmd.put(VelocityCommand(stamp=0.0, seq=cmd.next_seq(), vx=0.5, vy=0.0, omega=0.0))
            time.sleep(0.05)
        assert states.wait_for(lambda item: item[1].vx > 0.2, 0.0), "the sim ignores good commands after garbage"

        goal = bus.publisher(probe.goal, Goal, STREAM)
        state = bus.publisher(probe.state, RobotState, STREAM)
        for seq in range(40):
            goal.put(Goal(stamp=0.0, seq=seq, x=2.0, y=3.0))
            state.put(RobotState(stamp=seq * 0.05, seq=seq, x=0.0, y=0.0, theta=0.0, vx=0.0, vy=0.0, omega=0.0))
            if commands.wait_for(lambda item: True, 0.1):
                break
        assert commands.wait_for(lambda item: True, 2.0), "the planner ignores good input after garbage"
        assert sim.poll() is None and planner.poll() is None


def test_sigterm_gives_exit_code_0_and_the_sims_output(processes, zenoh_endpoint, tmp_path):
    scenario = _scenario_file(tmp_path)
    out = tmp_path / "out"
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(scenario), "--timing", "realtime",
                           "--participants", "local-planner", "--out", str(out),
                           *zenoh_cli_flags(zenoh_endpoint, "listen"))
    planner = processes.socnav(*QUIET, "local-planner", *zenoh_cli_flags(zenoh_endpoint, "connect"))
    with Bus.open(ZenohOptions(connect=[zenoh_endpoint], multicast=False)) as bus:
        states = Recorder(bus, ROBOT.state, RobotState)
        assert states.wait_for(lambda item: _speed(item[1]) > 0.1, 30.0)
        os.kill(sim.pid, signal.SIGTERM)
        assert _exit_code(sim) == 0, sim.stderr.read()
        os.kill(planner.pid, signal.SIGTERM)
        assert _exit_code(planner) == 0, planner.stderr.read()
    for name in ("trajectory.npz", "metrics.json", "trajectory.png"):
        assert (out / name).stat().st_size > 0, name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["outcome"] == "stopped" and metrics["planner"] == "sfm" and metrics["ticks"] > 0
    assert metrics["path_length"] > 0.0


def _world(seq: int, stamp: float):
    state = RobotState(stamp=stamp, seq=seq, x=0.0, y=0.0, theta=0.3, vx=0.1, vy=0.2, omega=0.0)
    goal = Goal(stamp=stamp, seq=seq, x=0.5, y=8.0)
    obstacles = Obstacles(stamp=stamp, seq=seq, room=Room(x_min=-4.0, x_max=4.0, y_min=-1.0, y_max=14.0),
                          obstacles=(ObstacleState(id=0, x=0.2, y=1.0, radius=0.4),))
    return state, goal, obstacles


def test_local_planner_answers_a_hand_built_world(processes, zenoh_endpoint):
    """Realtime: one command per state, finite and limited; lockstep: tick k -> seq k, a repeated
    tick gets the same cached answer (the core is not stepped twice)."""
    planner = processes.socnav(*QUIET, "local-planner", "--planner", "sfm", "--no-pedestrians",
                               *zenoh_cli_flags(zenoh_endpoint, "listen"))
    with Bus.open(ZenohOptions(connect=[zenoh_endpoint], multicast=False)) as bus:
        commands = Recorder(bus, ROBOT.cmd_vel, VelocityCommand)
        pubs = {name: bus.publisher(key, t, RELIABLE) for name, key, t in (
            ("state", ROBOT.state, RobotState), ("goal", ROBOT.goal, Goal),
            ("obstacles", keys.OBSTACLES, Obstacles), ("clock", keys.CLOCK, ClockTick))}
        _wait_alive(bus, "local-planner")
        time.sleep(0.2)

        pubs["clock"].put(ClockTick(stamp=0.0, seq=0, tick=0, dt=0.05, mode="realtime"))
        state, goal, obstacles = _world(7, 0.35)
        pubs["goal"].put(goal)
        pubs["obstacles"].put(obstacles)
        time.sleep(0.1)
        pubs["state"].put(state)
        got = commands.wait_for(lambda item: item[1].seq == 7, 5.0)
        assert got is not None, "no answer to a realtime state"
        command = got[1]
        assert command.source == "sfm" and command.stamp == 0.35
        values = (command.vx, command.vy, command.omega)
        assert all(math.isfinite(v) for v in values)
        assert math.hypot(command.vx, command.vy) <= 1.2 and abs(command.omega) <= 4.0

        for k in (0, 1):
            state, goal, obstacles = _world(k, k * 0.05)
            pubs["clock"].put(ClockTick(stamp=k * 0.05, seq=k, tick=k, dt=0.05, mode="lockstep"))
            time.sleep(0.1)
            pubs["state"].put(state)
            pubs["goal"].put(goal)
            time.sleep(0.2)
            assert not any(m.seq == k for _, m in commands.items), "answered before holding every input"
            pubs["obstacles"].put(obstacles)
            assert commands.wait_for(lambda item, k=k: item[1].seq == k and item[1].stamp == k * 0.05, 5.0)
        first = [m for _, m in commands.items if m.seq == 1][-1]
        pubs["clock"].put(ClockTick(stamp=0.05, seq=1, tick=1, dt=0.05, mode="lockstep"))
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and sum(m.seq == 1 for _, m in commands.items) < 2:
            time.sleep(0.02)
        repeats = [m for _, m in commands.items if m.seq == 1]
        assert len(repeats) == 2 and repeats[1] == first
    assert planner.poll() is None


def test_lockstep_sim_republishes_an_unanswered_tick(processes, zenoh_endpoint, tmp_path):
    """A participant that misses tick 2 once gets it again after --resend-timeout; no deadlock."""
    scenario = _scenario_file(tmp_path)
    out = tmp_path / "out"
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(scenario), "--timing", "lockstep",
                           "--participants", "local-planner", "--resend-timeout", "0.3",
                           "--max-ticks", "5", "--out", str(out), *zenoh_cli_flags(zenoh_endpoint, "listen"))
    ticks: list[int] = []
    with Bus.open(ZenohOptions(connect=[zenoh_endpoint], multicast=False)) as bus:
        cmd = bus.publisher(ROBOT.cmd_vel, VelocityCommand, RELIABLE)

        def on_tick(_key, tick: ClockTick) -> None:
            ticks.append(tick.tick)
            if tick.tick == 2 and ticks.count(2) == 1:
                return
            cmd.put(VelocityCommand(stamp=tick.stamp, seq=tick.tick, vx=0.2, vy=0.0, omega=0.0, source="fake"))

        bus.subscribe(keys.CLOCK, ClockTick, on_tick)
        bus.liveliness_token(keys.alive("local-planner"))
        assert _exit_code(sim, 20.0) == 0, sim.stderr.read()
    assert ticks == [0, 1, 2, 2, 3, 4]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["ticks"] == 5 and metrics["stats"]["resends"] == 1 and metrics["planner"] == "fake"


def test_the_local_planner_is_hot_swapped_while_the_sim_runs(processes, zenoh_endpoint, tmp_path):
    """Realtime: kill the SFM planner, the robot stops; start the guarded CNP, the robot drives again."""
    scenario = _scenario_file(tmp_path)
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(scenario), "--timing", "realtime",
                           "--participants", "local-planner", "--max-ticks", "1200",
                           *zenoh_cli_flags(zenoh_endpoint, "listen"))
    first = processes.socnav(*QUIET, "local-planner", "--planner", "sfm", *zenoh_cli_flags(zenoh_endpoint, "connect"))
    with Bus.open(ZenohOptions(connect=[zenoh_endpoint], multicast=False)) as bus:
        states = Recorder(bus, ROBOT.state, RobotState)
        commands = Recorder(bus, ROBOT.cmd_vel, VelocityCommand)
        assert states.wait_for(lambda item: _speed(item[1]) > 0.5, 30.0), "the first planner never drove"
        os.killpg(first.pid, signal.SIGKILL)
        killed_at = time.monotonic()
        assert states.wait_for(lambda item: item[0] > killed_at and _speed(item[1]) == 0.0, 3.0), "no stop"
        swapped_at = time.monotonic()
        processes.socnav(*QUIET, "local-planner", "--planner", "cnp-local-fallback",
                         *zenoh_cli_flags(zenoh_endpoint, "connect"))
        resumed = states.wait_for(lambda item: item[0] > swapped_at and _speed(item[1]) > 0.3, 30.0)
        assert resumed is not None, "the swapped-in planner never drove"
        sources = {m.source for t, m in commands.items if t > swapped_at}
        assert sources and sources <= {"cnp-local", "sfm"} and "cnp-local" in sources
        assert {m.source for t, m in commands.items if t < killed_at} == {"sfm"}
    assert sim.poll() is None, "the sim runs through the swap"
