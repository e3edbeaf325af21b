"""The local planner lost on ``deploy/scenarios/one-obstacle.json``, where standing still is hit: the
sim's robot-side safe controller (services/sim/safety.py) takes over within the watchdog's 0.5 s
plus one tick, keeps clear of the moving obstacle, and hands back when a planner returns.

Two ways to lose it, both with real processes: the link cut (two network namespaces, the planner
alone on host ``b``, as in test_hosts.py) and the planner SIGKILLed and started again. The run
is realtime, so where the robot is when the planner goes varies a little from run to run; each
test therefore also shows, from the sim's own record, that standing still where the controller
took over would have been hit.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

import netns
from helpers import QUIET, Collector, speed, wait_until
from services.sim.node import WATCHDOG
from services.stack.launch import REPO, STACKS
from shared import keys
from shared.episode import DEFAULT_DT
from shared.messages import RobotState
from shared.planning import ROBOT_RADIUS

SCENARIO = REPO / "deploy" / "scenarios" / "one-obstacle.json"
EPISODE = str(STACKS / "episode.yaml")
PORT = 7447  # the namespaces are new: nothing else listens there
LOST_AT = 6.5
"""Sim time the planner is lost: with the watchdog the controller drives from about 7 s, when the
robot stands in the lane of the obstacle moving at 0.4 m/s."""
LOST_FOR = 3.0
"""Longer than the 2 s lease: the sessions drop and the planner's client must reconnect."""
SCHEDULING_SLACK = 0.25
"""Two loaded cores: a sim tick or a probe's callback may run this late."""
MOVING = 1
"""The moving obstacle's index in the scenario."""


def standing_still_is_hit(robot_xy, obstacle, room, seconds: float = 10.0, h: float = 0.01) -> bool:
    """Whether a robot standing at ``robot_xy`` is touched within ``seconds`` by ``obstacle``
    (x, y, radius, vx, vy) moving straight and reflecting off the room's walls (the sim's rule)."""
    x, y, r, vx, vy = (float(v) for v in obstacle)
    x0, x1, y0, y1 = (float(v) for v in room)
    for _ in range(int(seconds / h)):
        if np.hypot(x - robot_xy[0], y - robot_xy[1]) <= r + ROBOT_RADIUS:
            return True
        x, y = x + vx * h, y + vy * h
        if (x - r <= x0 and vx < 0) or (x + r >= x1 and vx > 0):
            vx = -vx
        if (y - r <= y0 and vy < 0) or (y + r >= y1 and vy > 0):
            vy = -vy
    return False


def check_takeover(out, lost_stamp: float, label: str) -> dict:
    """The sim's record of a lost planner: the controller took over in time, kept clear where
    standing still was hit, handed back, and the episode succeeded. Returns the figures."""
    metrics = json.loads((out / "metrics.json").read_text())
    record = np.load(out / "trajectory.npz")
    spans = [span for span in metrics["safety"]["spans"] if span[0] >= lost_stamp - DEFAULT_DT]
    assert spans, f"the safe controller never took over: {metrics['safety']}"
    start, end = spans[0]
    assert end is not None, "the planner never took back over"
    takeover = start - lost_stamp
    first = int(np.argmin(np.abs(record["times"] - start)))
    last = int(np.argmin(np.abs(record["times"] - end)))
    robot, obstacles = record["robot"], record["obstacles"]
    gaps = (np.hypot(*(obstacles[first:last + 1, MOVING, :2] - robot[first:last + 1, :2]).T)
            - obstacles[first:last + 1, MOVING, 2] - ROBOT_RADIUS)
    room = json.loads(SCENARIO.read_text())["room"]
    room = [room["x_min"], room["x_max"], room["y_min"], room["y_max"]]
    hit = standing_still_is_hit(robot[first, :2], obstacles[first, MOVING], room)
    print(f"\n{label} at {lost_stamp:.2f} s of sim time: the safe controller drove from {start:.2f} s "
          f"({takeover:.3f} s later; watchdog {WATCHDOG} s + one tick) to {end:.2f} s, "
          f"{metrics['safety']['evasions']} of {metrics['safety']['ticks']} ticks stepping aside; standing still "
          f"at ({robot[first, 0]:.2f}, {robot[first, 1]:.2f}) would {'be' if hit else 'NOT be'} hit; closest to "
          f"the moving obstacle meanwhile {gaps.min():.3f} m; oldest command applied "
          f"{metrics['stats']['max_command_age']:.3f} s; outcome {metrics['outcome']} after {metrics['time']:.1f} s")
    assert takeover <= WATCHDOG + DEFAULT_DT + SCHEDULING_SLACK
    assert metrics["stats"]["max_command_age"] <= WATCHDOG, "no stale command is ever applied"
    assert hit, "standing still there would have been safe: the run did not show the case"
    assert metrics["safety"]["evasions"] > 0 and gaps.min() > 0.0
    assert metrics["outcome"] == "success"
    return {"takeover": takeover, "gap": float(gaps.min())}


@pytest.fixture(scope="module")
def namespaces():
    netns.require()


@pytest.mark.slow  # 25 s of realtime episode; tests/test_hosts.py cuts a link in the default tier
def test_the_planners_link_lost_at_7_s_the_safe_controller_keeps_clear_and_hands_back(namespaces, tmp_path,
                                                                                      processes):
    out = tmp_path / "out"
    with netns.Hosts(["a", "b"], [("a", "b")]) as hosts:
        laptop = processes.start(hosts.socnav("a", "launch", EPISODE, "--param", f"scenario={SCENARIO}",
                                              "--param", "timing=realtime", "--param", f"out={out}",
                                              "--param", f"listen=tcp/0.0.0.0:{PORT}", "--skip", "local-planner"))
        processes.wait_text(laptop, "listening on", stream="stdout", timeout=30)
        probe = processes.start(hosts.probe("a", f"tcp/127.0.0.1:{PORT}"))
        processes.wait_text(probe, '"ready"', stream="stdout", timeout=30)
        router = f"tcp/{hosts.address('a', 'b')}:{PORT}"
        robot = processes.start(hosts.socnav("b", "launch", EPISODE, "--param", f"scenario={SCENARIO}",
                                             "--param", "timing=realtime", "--param", f"connect={router}",
                                             "--only", "local-planner"))

        def stamp_now():
            states = [r for r in netns.read_probe(probe.output_paths[0]) if "state" in r]
            return states[-1]["state"] * DEFAULT_DT if states else -1.0

        assert wait_until(lambda: stamp_now() >= LOST_AT, 90, 0.005), processes.text(laptop, "stdout")[-3000:]
        hosts.set_link("a", "b", up=False)
        lost_stamp = stamp_now()
        time.sleep(LOST_FOR)  # the link down this long (wall time, as the lease counts) is what is tested
        hosts.set_link("a", "b", up=True)
        assert processes.exit_code(laptop, 90) == 0, processes.text(laptop, "stdout")[-3000:]
        assert processes.exit_code(robot, 30) == 0, processes.text(robot, "stdout")[-3000:]
    check_takeover(out, lost_stamp, "link lost")


@pytest.mark.slow
def test_the_planner_sigkilled_at_7_s_the_safe_controller_keeps_clear_until_a_new_one_drives(processes, tmp_path,
                                                                                           zenoh_hub):
    bus, endpoint = zenoh_hub
    out = tmp_path / "out"
    flags = ["--mode", "client", "--connect", endpoint, "--no-multicast"]
    states = Collector(bus, keys.RobotKeys().state, RobotState)
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(SCENARIO), "--timing", "realtime", "--out", str(out),
                           *flags)
    processes.socnav(*QUIET, "pedestrians", "--scenario", str(SCENARIO), *flags)
    planner = processes.socnav(*QUIET, "local-planner", "--planner", "sfm", *flags)
    reached = states.wait_for(lambda s: s.stamp >= LOST_AT, 90)
    assert reached, processes.text(sim)[-3000:]
    processes.kill(planner)
    lost_stamp = states.items[-1][2].stamp
    time.sleep(LOST_FOR)  # the planner gone this long is what is tested
    processes.socnav(*QUIET, "local-planner", "--planner", "sfm", *flags)
    assert states.wait_for(lambda s: speed(s) > 0.3, 30, since=time.monotonic()), "the new planner never drove"
    assert processes.exit_code(sim, 90) == 0, processes.text(sim)[-3000:]
    check_takeover(out, lost_stamp, "planner SIGKILLed")
