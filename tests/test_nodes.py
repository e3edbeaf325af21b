"""The service nodes as real OS processes over Zenoh: watchdog, bad input, shutdown, answers.

The test's session is the router every child connects to (see tests/helpers.py), and each test
waits for the conditions it needs rather than for time to pass.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading

from helpers import QUIET, Collector, connect_flags, speed, wait_alive, wait_until
from shared import keys
from shared.bus import CONTROL, RELIABLE, STREAM
from shared.messages import (
    ClockTick,
    Goal,
    Obstacles,
    ObstacleState,
    Pedestrians,
    RobotState,
    Room,
    VelocityCommand,
)
from shared.scenarios import parse, save

ROBOT = keys.RobotKeys()
# Sim time the robot may keep moving after its planner dies: the 0.5 s watchdog plus a few
# ticks for the kill and the state's delivery (sim time, so a loaded machine does not count).
WATCHDOG_SLACK = 1.0


def _scenario_file(tmp_path, time_limit: float = 120.0):
    scenario = parse({"name": "long-corridor", "time_limit": time_limit,
                      "robot": {"start": [0.0, 0.0], "goal": [0.0, 13.0]}})
    path = tmp_path / "scenario.json"
    save(scenario, path)
    return path


def _metrics(out) -> dict:
    return json.loads((out / "metrics.json").read_text())


def test_realtime_watchdog_stops_the_robot_after_the_planner_is_killed(processes, zenoh_hub, tmp_path):
    bus, endpoint = zenoh_hub
    out = tmp_path / "out"
    states = Collector(bus, ROBOT.state, RobotState)
    commands = Collector(bus, ROBOT.cmd_vel, VelocityCommand)
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(_scenario_file(tmp_path)), "--timing", "realtime",
                           "--participants", "local-planner", "--out", str(out), *connect_flags(endpoint))
    planner = processes.socnav(*QUIET, "local-planner", "--planner", "sfm", *connect_flags(endpoint))
    assert states.wait_for(lambda s: speed(s) > 0.5, 60.0), "the planner never drove the robot"
    assert commands.wait_for(lambda c: c.source == "sfm", 10.0)
    processes.kill(planner)
    last_seen = states.items[-1][2].stamp
    stopped = states.wait_for(lambda s: s.stamp > last_seen and speed(s) == 0.0, 30.0)
    assert stopped is not None, "the robot never stopped"
    assert stopped[1].stamp - last_seen <= 0.5 + WATCHDOG_SLACK, "moved on well past the watchdog"
    later = states.wait_for(lambda s: s.stamp >= stopped[1].stamp + 0.5, 30.0)
    assert later is not None and speed(later[1]) == 0.0 and later[1].omega == 0.0
    assert all(speed(s) == 0.0 for s in states.messages(since=stopped[0]))
    assert sim.poll() is None, "the sim must keep running without a planner"
    os.kill(sim.pid, signal.SIGTERM)
    assert processes.exit_code(sim) == 0
    assert _metrics(out)["stats"]["watchdog_stops"] == 1


def test_a_slow_but_alive_planner_brakes_the_robot_between_its_commands(processes, zenoh_hub, tmp_path):
    """Commands further apart than the watchdog: the robot moves on each, brakes in between."""
    bus, endpoint = zenoh_hub
    out = tmp_path / "out"
    states = Collector(bus, ROBOT.state, RobotState)
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(_scenario_file(tmp_path)), "--timing", "realtime",
                           "--participants", "local-planner", "--out", str(out), *connect_flags(endpoint))
    bus.liveliness_token(keys.alive("local-planner"))
    cmd = bus.publisher(ROBOT.cmd_vel, VelocityCommand, CONTROL)
    assert cmd.wait_for_subscribers(60.0) and states.wait_for(lambda s: True, 60.0)
    since = -math.inf
    for _ in range(3):
        newest = states.items[-1][2]
        cmd.put(VelocityCommand(stamp=newest.stamp, seq=cmd.next_seq(), vx=0.5, vy=0.0, omega=0.0, source="slow"))
        moving = states.wait_for(lambda s: speed(s) > 0.1, 30.0, since=since)
        assert moving is not None, "a fresh command did not move the robot"
        braked = states.wait_for(lambda s: speed(s) == 0.0, 30.0, since=moving[0])
        assert braked is not None, "the robot kept moving on a stale command"
        assert braked[1].stamp - moving[1].stamp <= 0.5 + WATCHDOG_SLACK
        since = braked[0]
    os.kill(sim.pid, signal.SIGTERM)
    assert processes.exit_code(sim) == 0
    assert _metrics(out)["stats"]["watchdog_stops"] == 3


def test_nodes_survive_garbage_and_keep_answering(processes, zenoh_hub, tmp_path):
    """Bad bytes on every input key: the sim and the planner keep running and still answer."""
    bus, endpoint = zenoh_hub
    probe = keys.RobotKeys("probe")
    states = Collector(bus, ROBOT.state, RobotState)
    commands = Collector(bus, probe.cmd_vel, VelocityCommand)
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(_scenario_file(tmp_path)), "--timing", "realtime",
                           "--participants", "", "--max-ticks", "20000", *connect_flags(endpoint))
    planner = processes.socnav(*QUIET, "local-planner", "--timing", "realtime", "--robot", "probe",
                               *connect_flags(endpoint))
    alive = threading.Event()  # robot "probe" has its own namespace: socnav/probe/alive/local-planner
    bus.watch_liveliness(probe.alive("local-planner"), lambda _k, up: up and alive.set())
    assert alive.wait(30.0), "local-planner never came alive"
    assert states.wait_for(lambda s: True, 60.0), "sim publishes no state"
    garbage = [b"", b"\x00\xff\xfe", b"\x93not msgpack", json.dumps({"x": 1}).encode(),
               VelocityCommand(stamp=0.0, seq=0, vx=1.0, vy=0.0, omega=0.0).to_msgpack()[:-3],
               Goal(stamp=0.0, seq=0, x=1.0, y=1.0).to_msgpack()]
    for key in (ROBOT.cmd_vel, keys.PEDESTRIANS, probe.state, probe.goal, probe.obstacles, probe.pedestrians,
                probe.clock):
        for payload in garbage:
            bus.session.put(key, payload)

    cmd = bus.publisher(ROBOT.cmd_vel, VelocityCommand, CONTROL)
    for _ in range(600):
        cmd.put(VelocityCommand(stamp=0.0, seq=cmd.next_seq(), vx=0.5, vy=0.0, omega=0.0))
        if states.wait_for(lambda s: s.vx > 0.2, 0.05):
            break
    assert states.wait_for(lambda s: s.vx > 0.2, 0.0), "the sim ignores good commands after garbage"

    goal = bus.publisher(probe.goal, Goal, STREAM)
    state = bus.publisher(probe.state, RobotState, STREAM)
    for seq in range(300):
        goal.put(Goal(stamp=0.0, seq=seq, x=2.0, y=3.0))
        state.put(RobotState(stamp=seq * 0.05, seq=seq, x=0.0, y=0.0, theta=0.0, vx=0.0, vy=0.0, omega=0.0))
        if commands.wait_for(lambda c: True, 0.1):
            break
    assert commands.wait_for(lambda c: True, 0.0), "the planner ignores good input after garbage"
    assert sim.poll() is None and planner.poll() is None


def test_sigterm_gives_exit_code_0_and_the_sims_output(processes, zenoh_hub, tmp_path):
    bus, endpoint = zenoh_hub
    out = tmp_path / "out"
    states = Collector(bus, ROBOT.state, RobotState)
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(_scenario_file(tmp_path)), "--timing", "realtime",
                           "--participants", "local-planner", "--out", str(out), *connect_flags(endpoint))
    planner = processes.socnav(*QUIET, "local-planner", *connect_flags(endpoint))
    assert states.wait_for(lambda s: speed(s) > 0.1, 60.0)
    os.kill(sim.pid, signal.SIGTERM)
    assert processes.exit_code(sim) == 0, sim.stderr.read()
    os.kill(planner.pid, signal.SIGTERM)
    assert processes.exit_code(planner) == 0, planner.stderr.read()
    for name in ("trajectory.npz", "metrics.json", "trajectory.png"):
        assert (out / name).stat().st_size > 0, name
    metrics = _metrics(out)
    assert metrics["outcome"] == "stopped" and metrics["planner"] == "sfm" and metrics["ticks"] > 0
    assert metrics["path_length"] > 0.0


def _world(seq: int, stamp: float):
    state = RobotState(stamp=stamp, seq=seq, x=0.0, y=0.0, theta=0.3, vx=0.1, vy=0.2, omega=0.0)
    goal = Goal(stamp=stamp, seq=seq, x=0.5, y=8.0)
    obstacles = Obstacles(stamp=stamp, seq=seq, room=Room(x_min=-4.0, x_max=4.0, y_min=-1.0, y_max=14.0),
                          obstacles=(ObstacleState(id=0, x=0.2, y=1.0, radius=0.4),))
    return state, goal, obstacles


def test_local_planner_answers_a_hand_built_world(processes, zenoh_hub):
    """Realtime: one command per state, finite and limited; lockstep: tick k -> seq k only once
    every tick-k input is held, and a repeated tick gets the same cached answer."""
    bus, endpoint = zenoh_hub
    commands = Collector(bus, ROBOT.cmd_vel, VelocityCommand)
    pubs = {name: bus.publisher(key, t, RELIABLE) for name, key, t in (
        ("state", ROBOT.state, RobotState), ("goal", ROBOT.goal, Goal),
        ("obstacles", keys.OBSTACLES, Obstacles), ("clock", keys.CLOCK, ClockTick))}
    planner = processes.socnav(*QUIET, "local-planner", "--planner", "sfm", "--no-pedestrians",
                               *connect_flags(endpoint))
    wait_alive(bus, "local-planner")
    assert all(pub.wait_for_subscribers(30.0) for pub in pubs.values())

    # Messages on different keys are not ordered, so publish the realtime world as a sim does,
    # again and again, until the planner has it all and answers.
    state, goal, obstacles = _world(7, 0.35)

    def answered():
        for name, message in (("clock", ClockTick(stamp=0.0, seq=0, tick=0, dt=0.05, mode="realtime")),
                              ("goal", goal), ("obstacles", obstacles), ("state", state)):
            pubs[name].put(message)
        return commands.wait_for(lambda c: c.seq == 7, 0.1)
    got = wait_until(answered, 30.0)
    assert got is not None, "no answer to a realtime state"
    command = got[1]
    assert command.source == "sfm" and command.stamp == 0.35
    assert all(math.isfinite(v) for v in (command.vx, command.vy, command.omega))
    assert math.hypot(command.vx, command.vy) <= 1.2 and abs(command.omega) <= 4.0

    # The first lockstep tick alone, until the planner reports waiting for it: from then on it
    # is in lockstep and a state no longer gets a realtime answer.
    pubs["clock"].put(ClockTick(stamp=0.0, seq=0, tick=0, dt=0.05, mode="lockstep"))
    processes.wait_text(planner, "tick 0 still waits for ['state[0]'")
    for k in (0, 1):
        state, goal, obstacles = _world(k, k * 0.05)
        if k > 0:
            pubs["clock"].put(ClockTick(stamp=k * 0.05, seq=k, tick=k, dt=0.05, mode="lockstep"))
        pubs["state"].put(state)
        pubs["goal"].put(goal)
        assert commands.wait_for(lambda c, k=k: c.seq == k, 0.5) is None, "answered before holding every input"
        pubs["obstacles"].put(obstacles)
        assert commands.wait_for(lambda c, k=k: c.seq == k and c.stamp == k * 0.05, 30.0)
    first = [m for m in commands.messages() if m.seq == 1][-1]
    pubs["clock"].put(ClockTick(stamp=0.05, seq=1, tick=1, dt=0.05, mode="lockstep"))

    def repeats() -> list[VelocityCommand]:
        return [m for m in commands.messages() if m.seq == 1]
    assert commands.wait_for(lambda _c: len(repeats()) >= 2, 30.0), "a repeated tick was not answered"
    assert len(repeats()) == 2 and repeats()[1] == first
    assert planner.poll() is None


def test_lockstep_sim_republishes_an_unanswered_tick(processes, zenoh_hub, tmp_path):
    """A participant that misses tick 2 once gets it again after --resend-timeout; no deadlock."""
    bus, endpoint = zenoh_hub
    out = tmp_path / "out"
    ticks: list[int] = []
    cmd = bus.publisher(ROBOT.cmd_vel, VelocityCommand, RELIABLE)

    def on_tick(_key, tick: ClockTick) -> None:
        ticks.append(tick.tick)
        if tick.tick == 2 and ticks.count(2) == 1:
            return
        cmd.put(VelocityCommand(stamp=tick.stamp, seq=tick.tick, vx=0.2, vy=0.0, omega=0.0, source="fake"))

    bus.subscribe(keys.CLOCK, ClockTick, on_tick)
    bus.liveliness_token(keys.alive("local-planner"))
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(_scenario_file(tmp_path)), "--timing", "lockstep",
                           "--participants", "local-planner", "--answers", "cmd_vel", "--resend-timeout", "1.0",
                           "--max-ticks", "5", "--out", str(out), *connect_flags(endpoint))
    assert processes.exit_code(sim, 60.0) == 0, sim.stderr.read()
    metrics = _metrics(out)
    # A loaded machine may delay an answer past the resend timeout: every extra tick is a resend.
    assert sorted(set(ticks)) == [0, 1, 2, 3, 4] and ticks == sorted(ticks) and ticks.count(2) >= 2
    assert metrics["stats"]["resends"] == len(ticks) - 5 >= 1
    assert metrics["ticks"] == 5 and metrics["planner"] == "fake"


def test_lockstep_sim_aborts_when_a_live_participant_never_answers(processes, zenoh_hub, tmp_path):
    bus, endpoint = zenoh_hub
    out = tmp_path / "out"
    bus.liveliness_token(keys.alive("local-planner"))
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(_scenario_file(tmp_path)), "--timing", "lockstep",
                           "--participants", "local-planner", "--answers", "cmd_vel", "--resend-timeout", "0.5",
                           "--answer-timeout", "2", "--out", str(out), *connect_flags(endpoint))
    assert processes.exit_code(sim, 60.0) == 1
    assert "tick 0: no answer within 2 s" in sim.stderr.read()
    metrics = _metrics(out)
    assert metrics["outcome"] == "stopped" and metrics["stats"]["resends"] >= 1


def test_sim_exits_non_zero_when_a_participant_never_appears(processes, zenoh_hub, tmp_path):
    _bus, endpoint = zenoh_hub
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(_scenario_file(tmp_path)), "--timing", "lockstep",
                           "--participants", "local-planner,pedestrians", "--start-timeout", "1",
                           *connect_flags(endpoint))
    assert processes.exit_code(sim, 60.0) == 1
    assert "participants not alive after 1.0 s: ['local-planner', 'pedestrians']" in sim.stderr.read()


def test_the_local_planner_is_hot_swapped_while_the_sim_runs(processes, zenoh_hub, tmp_path):
    """Realtime: kill the SFM planner, the robot stops; start the guarded CNP, the robot drives again."""
    bus, endpoint = zenoh_hub
    states = Collector(bus, ROBOT.state, RobotState)
    commands = Collector(bus, ROBOT.cmd_vel, VelocityCommand)
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(_scenario_file(tmp_path)), "--timing", "realtime",
                           "--participants", "local-planner", *connect_flags(endpoint))
    first = processes.socnav(*QUIET, "local-planner", "--planner", "sfm", *connect_flags(endpoint))
    assert commands.wait_for(lambda c: c.source == "sfm", 60.0), "no command from the first planner"
    assert states.wait_for(lambda s: speed(s) > 0.5, 60.0), "the first planner never drove"
    processes.kill(first)
    killed_at = states.items[-1][0]
    assert states.wait_for(lambda s: speed(s) == 0.0, 30.0, since=killed_at), "no stop"
    swapped_at = states.items[-1][0]
    processes.socnav(*QUIET, "local-planner", "--planner", "cnp-local-fallback", *connect_flags(endpoint))
    assert states.wait_for(lambda s: speed(s) > 0.3, 60.0, since=swapped_at), "the swapped-in planner never drove"
    sources = {m.source for m in commands.messages(since=swapped_at)}
    assert sources <= {"cnp-local", "sfm"} and "cnp-local" in sources
    assert {m.source for m in commands.messages(until=killed_at)} == {"sfm"}
    assert sim.poll() is None, "the sim runs through the swap"


def test_pedestrians_answer_each_tick_with_the_next_states_and_a_repeated_tick_with_both(processes, zenoh_hub,
                                                                                        tmp_path):
    """Lockstep: tick 0 -> seq 0 and 1, tick k -> seq k+1 only (seq k went with the answer to k-1),
    and tick k asked again (the sim re-publishes it) -> seq k and k+1, the states of the first time."""
    bus, endpoint = zenoh_hub
    scenario = parse({"name": "two-walkers", "robot": {"start": [0.0, 0.0], "goal": [0.0, 13.0]},
                      "pedestrians": [{"start": [-3.0, 5.0], "goal": [3.0, 5.0]},
                                      {"start": [3.0, 8.0], "goal": [-3.0, 8.0]}]})
    save(scenario, tmp_path / "walkers.json")
    answers = Collector(bus, keys.PEDESTRIANS, Pedestrians)
    pubs = {name: bus.publisher(key, t, RELIABLE) for name, key, t in (
        ("state", ROBOT.state, RobotState), ("obstacles", keys.OBSTACLES, Obstacles), ("clock", keys.CLOCK, ClockTick))}
    walkers = processes.socnav(*QUIET, "pedestrians", "--scenario", str(tmp_path / "walkers.json"),
                               "--timing", "lockstep", *connect_flags(endpoint))
    wait_alive(bus, "pedestrians")
    assert all(pub.wait_for_subscribers(30.0) for pub in pubs.values())

    def tick(k: int) -> None:
        state, _goal, obstacles = _world(k, k * 0.05)
        pubs["state"].put(state)
        pubs["obstacles"].put(obstacles)
        pubs["clock"].put(ClockTick(stamp=k * 0.05, seq=k, tick=k, dt=0.05, mode="lockstep"))

    def seqs() -> list[int]:
        return [m.seq for m in answers.messages()]

    tick(0)
    assert answers.wait_for(lambda m: m.seq == 1, 30.0)
    tick(1)
    assert answers.wait_for(lambda m: m.seq == 2, 30.0)
    first = {m.seq: m for m in answers.messages()}
    before = len(seqs())
    tick(1)
    assert wait_until(lambda: len(seqs()) >= before + 2, 30.0), "a repeated tick was not answered"
    again = answers.messages()[before:]
    assert [m.seq for m in again] == [1, 2] and again == [first[1], first[2]]
    assert seqs().count(2) == 2 and seqs().count(1) == 2 and 0 in seqs()
    assert walkers.poll() is None
