"""Faults with real processes: what the stack does when a part or the hub fails.

Every service runs as its own process, a Zenoh client of a ``socnav router`` process on
``tcp/127.0.0.1`` (multicast off), so the router itself can be killed and restarted; the test
watches through a client session of its own. Realtime bounds are in sim time (state stamps).
Elsewhere: the lost link across network namespaces (test_faults_link.py), the recorder killed
(test_recorder_e2e.py), the slow but alive planner between its commands (test_nodes.py).
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import QUIET, Collector, Processes, speed
from services.local_planner.node import BLIND_SPEED, PEDESTRIANS_STALE
from services.local_planner.registry import make
from services.sim.node import WATCHDOG
from services.stack.inprocess import run_episode
from services.stack.launch import REPO
from services.stack.processes import kill_group
from shared import keys, scenarios
from shared.bus import DEFAULT_LEASE_MS, Bus, ZenohOptions
from shared.episode import DEFAULT_DT
from shared.messages import EpisodeEvent, Notice, Pedestrians, PlannedPath, RobotState, VelocityCommand

RETRY_MAX = 4.0
"""Zenoh's longest wait between reconnection attempts of a client (connect/retry/period_max_ms)."""
ROBOT = keys.RobotKeys()


def client(endpoint: str) -> list[str]:
    return ["--mode", "client", "--connect", endpoint, "--no-multicast"]


def start_router(processes: Processes, listen: str = "tcp/127.0.0.1:0"):
    """A ``socnav router`` process; (child, its tcp endpoint) once it listens."""
    router = processes.socnav(*QUIET, "router", "--listen", listen, "--no-multicast")
    line = processes.lines(router, 1, timeout=30)[0]
    endpoint = next(e for e in json.loads(line)["router"] if e.startswith("tcp/"))
    return router, endpoint


def watcher(endpoint: str) -> Bus:
    return Bus.open(ZenohOptions(mode="client", connect=[endpoint], multicast=False))


@pytest.mark.slow  # 11 s; tests/test_hosts.py's cut link, restored without restarts, is the default tier's
def test_a_router_restart_is_survived_by_every_service_without_restarting_them(processes, tmp_path):
    """The router SIGKILLed while the robot drives and started again on its port 1 s later:
    every client reconnects by itself, the robot drives again, the episode succeeds."""
    path, _ = corridor(tmp_path, goal_y=4.0)
    router, endpoint = start_router(processes)
    out = tmp_path / "out"
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(path), "--timing", "realtime", "--out", str(out),
                           *client(endpoint))
    peds = processes.socnav(*QUIET, "pedestrians", "--scenario", str(path), *client(endpoint))
    planner = processes.socnav(*QUIET, "local-planner", "--planner", "sfm", *client(endpoint))
    with watcher(endpoint) as bus:
        states = Collector(bus, ROBOT.state, RobotState)
        assert states.wait_for(lambda s: s.stamp > 1.5 and speed(s) > 0.3, 60), processes.text(sim)[-3000:]
        killed = time.monotonic()
        kill_group(router, signal.SIGKILL)
        router.wait(10)
        last = states.messages(until=killed)[-1]
        assert not states.wait_for(lambda s: True, 1.0, since=killed + 0.2), "states flowed without a router"
        restarted = time.monotonic()
        router, again = start_router(processes, endpoint)
        assert again == endpoint
        moving = states.wait_for(lambda s: speed(s) > 0.3, 30, since=restarted)
        assert moving, f"the robot never drove again:\n{processes.text(sim)[-3000:]}"
        assert processes.exit_code(sim, 90) == 0, processes.text(sim)[-3000:]
    assert peds.poll() is None and planner.poll() is None, "the services kept running"
    metrics = json.loads((out / "metrics.json").read_text())
    down = restarted - killed
    outage = moving[1].stamp - last.stamp
    print(f"\nrouter killed while driving, restarted {down:.2f} s later: the robot drove again after "
          f"{outage:.2f} s of sim time ({moving[0] - restarted:.2f} s of wall time after the restart); outcome "
          f"{metrics['outcome']} after {metrics['time']:.1f} s, watchdog stops {metrics['stats']['watchdog_stops']}")
    assert metrics["outcome"] == "success" and metrics["stats"]["watchdog_stops"] >= 1
    # In sim time: the realtime sim never steps faster than the wall clock, only slower when loaded, so
    # the time the test held the router down plus the clients' reconnection bounds the outage from above.
    assert outage <= down + DEFAULT_LEASE_MS / 1000 + RETRY_MAX + 2.0


SLOW = 3 * DEFAULT_DT
"""The slow peer's extra time per planner step: three ticks."""


def corridor(tmp_path, goal_y: float, pedestrian: bool = True) -> tuple[Path, object]:
    """A short drive, a pedestrian crossing ahead; (file, scenario)."""
    data = {"name": "fault-corridor", "seed": 5, "time_limit": 40.0,
            "robot": {"start": [0.0, 0.0], "goal": [0.0, goal_y]},
            "obstacles": [{"center": [-1.0, goal_y / 2], "radius": 0.3}],
            "pedestrians": [{"start": [2.5, goal_y / 2 + 1.0], "goal": [-2.5, goal_y / 2 + 1.0], "speed": 0.8}]
            if pedestrian else []}
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(data))
    return path, scenarios.load(path)[0]


def slow_planner(processes: Processes, endpoint: str, *extra: str):
    return processes.start([sys.executable, str(REPO / "tests" / "slow_planner.py"), "--delay", str(SLOW),
                            "--planner", "sfm", *extra, *client(endpoint)])


@pytest.mark.slow  # 9 s; tests/test_nodes.py's lockstep sim republishing an unanswered tick is the default tier's
def test_lockstep_waits_for_a_planner_three_ticks_slow_and_stays_bit_identical(processes, tmp_path):
    path, scenario = corridor(tmp_path, goal_y=1.5)
    router, endpoint = start_router(processes)
    out = tmp_path / "out"
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(path), "--timing", "lockstep", "--out", str(out),
                           *client(endpoint))
    processes.socnav(*QUIET, "pedestrians", "--scenario", str(path), *client(endpoint))
    slow_planner(processes, endpoint)
    assert processes.exit_code(sim, 120) == 0, processes.text(sim)[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    local = run_episode(scenario, make("sfm"))
    print(f"\nlockstep with a planner {SLOW:.2f} s slow per step: {metrics['stats']['ticks']} ticks at "
          f"{metrics['ticks_per_s']:.1f} ticks/s, {metrics['stats']['resends']} re-sends, outcome {metrics['outcome']}")
    assert metrics["outcome"] == local.outcome.value == "success"
    assert np.array_equal(np.load(out / "trajectory.npz")["robot"], local.robot), "bit for bit the in-process run"
    assert metrics["ticks_per_s"] < 1.0 / SLOW, "the sim waited for every answer"
    assert metrics["stats"]["resends"] == 0


@pytest.mark.slow
def test_realtime_keeps_its_watchdog_promise_with_a_planner_three_ticks_slow(processes, tmp_path):
    """Each command of a planner 0.15 s slow is younger than the watchdog's 0.5 s when applied: the
    robot drives on every one and is never braked, and reaches the goal."""
    path, _ = corridor(tmp_path, goal_y=4.0)
    router, endpoint = start_router(processes)
    out = tmp_path / "out"
    with watcher(endpoint) as bus:
        commands = Collector(bus, ROBOT.cmd_vel, VelocityCommand)
        sim = processes.socnav(*QUIET, "sim", "--scenario", str(path), "--timing", "realtime", "--out", str(out),
                               *client(endpoint))
        processes.socnav(*QUIET, "pedestrians", "--scenario", str(path), *client(endpoint))
        slow_planner(processes, endpoint)
        assert processes.exit_code(sim, 120) == 0, processes.text(sim)[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    times = [t for t, _, _ in commands.items]
    gaps = np.diff(times)
    print(f"\nrealtime with a planner {SLOW:.2f} s slow per step: commands every {np.median(gaps):.3f} s "
          f"(longest gap {gaps.max():.3f} s), watchdog stops {metrics['stats']['watchdog_stops']}, "
          f"outcome {metrics['outcome']} after {metrics['time']:.1f} s")
    assert metrics["outcome"] == "success"
    assert np.median(gaps) >= SLOW, "the planner really was slow"
    assert gaps.max() + DEFAULT_DT < WATCHDOG and metrics["stats"]["watchdog_stops"] == 0


@pytest.mark.slow  # 10 s; tests/test_bus.py's liveliness DELETE within the lease of a SIGKILL is the default tier's
def test_a_restarted_sim_is_noticed_through_liveliness_and_the_services_reset(processes, tmp_path):
    """The sim SIGKILLed 2 s into a realtime run: the pedestrians and the planner see its token
    vanish and reset; a new sim's episode starts from the scenario's start and succeeds."""
    path, scenario = corridor(tmp_path, goal_y=3.0)
    router, endpoint = start_router(processes)
    with watcher(endpoint) as bus:
        states = Collector(bus, ROBOT.state, RobotState)
        crowd = Collector(bus, keys.PEDESTRIANS, Pedestrians)
        peds = processes.socnav(*QUIET, "pedestrians", "--scenario", str(path), *client(endpoint))
        planner = processes.socnav(*QUIET, "local-planner", "--planner", "sfm", *client(endpoint))
        first = processes.socnav(*QUIET, "sim", "--scenario", str(path), "--timing", "realtime", *client(endpoint))
        assert states.wait_for(lambda s: s.stamp > 2.0, 60), processes.text(first)[-3000:]
        killed = time.monotonic()
        processes.kill(first)
        for service in (peds, planner):
            processes.wait_text(service, "the sim is gone", timeout=10)
        noticed = time.monotonic() - killed
        out = tmp_path / "out"
        second = processes.socnav(*QUIET, "sim", "--scenario", str(path), "--timing", "realtime", "--out", str(out),
                                  *client(endpoint))
        assert processes.exit_code(second, 60) == 0, processes.text(second)[-3000:]
    start = np.array(scenario.pedestrians[0].start)
    last = [m for m in crowd.messages(until=killed)][-1]
    before = last.pedestrians[0]
    # The first message of a new timeline: the crowd's answers to the dead sim's last states can
    # still arrive after the services logged the reset (seen once, in the full suite).
    after = next(m for m in crowd.messages(since=killed) if m.stamp < last.stamp).pedestrians[0]
    metrics = json.loads((out / "metrics.json").read_text())
    print(f"\nsim SIGKILLed: both services noticed within {noticed:.2f} s and reset; the crowd was "
          f"{np.hypot(before.x - start[0], before.y - start[1]):.2f} m from its start, with the new sim "
          f"{np.hypot(after.x - start[0], after.y - start[1]):.2f} m; outcome {metrics['outcome']}")
    assert np.hypot(before.x - start[0], before.y - start[1]) > 1.0, "the first run had moved the crowd"
    assert np.hypot(after.x - start[0], after.y - start[1]) < 0.2, "the crowd started afresh"
    assert metrics["outcome"] == "success"
    assert peds.poll() is None and planner.poll() is None


def test_pedestrians_older_than_half_a_second_slow_the_planner_to_a_safe_speed(processes, tmp_path):
    """The pedestrians service SIGSTOPped while the robot drives: once their states are 0.5 s old the
    planner holds the robot to BLIND_SPEED; SIGCONT, fresh states: full speed again."""
    data = {"name": "stale-crowd", "seed": 2, "time_limit": 40.0,
            "robot": {"start": [0.0, 0.0], "goal": [0.0, 12.0]},
            "pedestrians": [{"start": [3.5, 12.0], "goal": [3.5, 0.0], "speed": 0.5}]}
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(data))
    router, endpoint = start_router(processes)
    with watcher(endpoint) as bus:
        states = Collector(bus, ROBOT.state, RobotState)
        sim = processes.socnav(*QUIET, "sim", "--scenario", str(path), "--timing", "realtime", *client(endpoint))
        peds = processes.socnav(*QUIET, "pedestrians", "--scenario", str(path), *client(endpoint))
        planner = processes.socnav(*QUIET, "local-planner", "--planner", "sfm", *client(endpoint))
        assert states.wait_for(lambda s: speed(s) > 2 * BLIND_SPEED, 60), processes.text(sim)[-3000:]
        stopped = time.monotonic()
        kill_group(peds, signal.SIGSTOP)
        slowed = states.wait_for(lambda s: speed(s) <= BLIND_SPEED + 1e-6, 10, since=stopped)
        assert slowed, "the planner never slowed down without pedestrian data"
        # held for 1.5 s of sim time: 30 ticks without pedestrian data, however loaded the machine
        assert states.wait_for(lambda s: s.stamp >= slowed[1].stamp + 1.5, 30), "the sim stopped stepping"
        resumed = time.monotonic()
        kill_group(peds, signal.SIGCONT)
        fast = states.wait_for(lambda s: speed(s) > BLIND_SPEED + 0.1, 10, since=resumed)
        processes.wait_text(planner, "pedestrians fresh again", timeout=10)
    held = [speed(s) for s in states.messages(since=slowed[0], until=resumed)]
    latency = slowed[1].stamp - states.messages(until=stopped)[-1].stamp  # sim time
    print(f"\npedestrians stopped at {speed(states.messages(until=stopped)[-1]):.2f} m/s: at most "
          f"{BLIND_SPEED} m/s {latency:.2f} s of sim time later (stale after {PEDESTRIANS_STALE} s, then the wheels' ramp), "
          f"fastest meanwhile {max(held):.3f} m/s; full speed again "
          f"{fast[0] - resumed if fast else float('nan'):.2f} s after they came back")
    # sim time: the planner goes blind after PEDESTRIANS_STALE s of wall time, in which the realtime sim
    # steps at most as far (slower when loaded)
    assert latency <= PEDESTRIANS_STALE + 0.5 + 0.5, "slowed within the staleness, the ramp and some scheduling"
    assert max(held) <= BLIND_SPEED + 1e-6
    assert fast, "never sped up again once the pedestrians came back"
    assert "driving at most" in processes.text(planner)


def test_the_global_planner_killed_the_local_planner_keeps_its_last_path_and_says_so(processes, tmp_path):
    """The global planner SIGKILLed while the robot drives: the local planner drives on its last path
    and says so on its notice key (``path_kept``, not an outcome: the episode goes on); a global planner
    started again sends a new path, and the local planner says that too (``path_restored``)."""
    path, _ = corridor(tmp_path, goal_y=8.0, pedestrian=False)
    router, endpoint = start_router(processes)
    out = tmp_path / "out"
    global_planner_args = ("global-planner", "--planner", "straight", "--timing", "realtime", *client(endpoint))
    with watcher(endpoint) as bus:
        states = Collector(bus, ROBOT.state, RobotState)
        paths = Collector(bus, ROBOT.path, PlannedPath)
        notices = Collector(bus, ROBOT.notices, Notice)
        events = Collector(bus, ROBOT.events, EpisodeEvent)
        sim = processes.socnav(*QUIET, "sim", "--scenario", str(path), "--timing", "realtime", "--out", str(out),
                               "--participants", "local-planner", *client(endpoint))
        planner = processes.socnav(*QUIET, "local-planner", "--planner", "sfm", "--no-pedestrians", *client(endpoint))
        global_planner = processes.socnav(*QUIET, *global_planner_args)
        assert paths.wait_for(lambda p: True, 60), processes.text(global_planner)[-3000:]
        assert states.wait_for(lambda s: speed(s) > 0.3, 60), processes.text(sim)[-3000:]
        killed = time.monotonic()
        processes.kill(global_planner)
        kept = notices.wait_for(lambda n: n.kind == "path_kept", 10, since=killed)
        assert kept, processes.text(planner)[-3000:] + processes.text(sim)[-3000:]
        # gone for 1 s of sim time: 20 ticks on the kept path, however loaded the machine
        assert states.wait_for(lambda s: s.stamp >= kept[1].stamp + 1.0, 30), "the sim stopped stepping"
        paths_while_gone = [p for p in paths.messages(since=killed) if p.stamp > kept[1].stamp]
        restarted = time.monotonic()
        processes.socnav(*QUIET, *global_planner_args)
        restored = notices.wait_for(lambda n: n.kind == "path_restored", 30, since=restarted)
        assert restored, processes.text(planner)[-3000:]
        new_path = paths.wait_for(lambda p: True, 5, since=restarted)
        assert processes.exit_code(sim, 60) == 0, processes.text(sim)[-3000:]
    driving = [speed(s) for s in states.messages(since=killed + 0.2, until=restarted)]
    metrics = json.loads((out / "metrics.json").read_text())
    notice = kept[1]
    print(f"\nglobal planner SIGKILLed: the local planner said so on {ROBOT.notice('local-planner')} "
          f"{kept[0] - killed:.2f} s later ({notice.detail!r}) and drove on its last path (slowest "
          f"{min(driving):.2f} m/s until the restart); a new global planner's path said restored "
          f"{restored[0] - restarted:.2f} s after it was started; outcome {metrics['outcome']}, "
          f"watchdog stops {metrics['stats']['watchdog_stops']}")
    assert (notice.service, notice.seq) == ("local-planner", 0) and "keeping its last path" in notice.detail
    assert restored[1].seq == 1 and restored[1].stamp >= notice.stamp
    assert [n.kind for n in notices.messages()] == ["path_kept", "path_restored"]
    assert not paths_while_gone, "no path while the global planner was gone"
    assert new_path and new_path[1].stamp <= restored[1].stamp <= new_path[1].stamp + 0.5, \
        "restored once the new path came (sim time)"
    assert min(driving) > 0.3, "the robot drove on while the global planner was gone"
    assert [e.kind for e in events.messages() if e.kind != "started"] == ["success"], "a notice is no outcome"
    assert metrics["outcome"] == "success" and metrics["stats"]["watchdog_stops"] == 0
