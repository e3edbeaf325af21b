"""Services on other hosts: Linux network namespaces joined by a veth pair stand for two machines.

Host ``a`` (the laptop) runs the router, the sim and the pedestrians; host ``b`` (the robot) runs the
local planner as a client of ``a``'s router over the link; both with ``socnav launch`` on the same
stack file, each picking its nodes (``--skip local-planner`` / ``--only local-planner``). Tested:
the episode across hosts (lockstep: bit for bit the in-process run), cutting the link (the sim's
watchdog stops the robot within 0.5 s plus one tick) and restoring it (the client reconnects by
itself and the robot moves again, no process restarted), and a hot swap of the planner across
hosts. Skipped, with the reason, only where network namespaces cannot be made, and failed
instead under CI (``netns.require``).
"""

from __future__ import annotations

import itertools
import json
import math
import re
import os
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import netns
from helpers import wait_until
from services.local_planner.registry import make
from services.sim.node import WATCHDOG
from services.stack.inprocess import run_episode
from services.stack.launch import REPO, STACKS
from shared import scenarios
from shared.bus import DEFAULT_LEASE_MS
from shared.episode import DEFAULT_DT

EPISODE = str(STACKS / "episode.yaml")
PORT = 7447  # the namespaces are new: nothing else listens there
SCHEDULING_SLACK = 0.25
"""Two loaded cores: a sim tick or a probe's callback may run this late."""
RETRY_MAX = 4.0
"""Zenoh's longest wait between reconnection attempts (connect/retry/period_max_ms: 4000)."""


@pytest.fixture(scope="module")
def namespaces():
    netns.require()


NAMESPACE_TESTS = [
    "tests/test_hosts.py::test_an_episode_with_the_planner_on_another_host_equals_the_in_process_run",
    "tests/test_faults_link.py::test_the_planners_link_lost_at_7_s_the_safe_controller_keeps_clear_and_hands_back",
    "tests/test_robots.py::test_two_robots_over_a_mesh_of_two_routers_each_hear_only_their_own_and_one_recorder_"
    "records_both",
]
"""One test of each file that needs network namespaces (by fixture or inline)."""


def test_no_namespaces_is_a_skip_outside_ci_and_a_failure_in_it(tmp_path):
    """The tests across hosts, run by a child pytest whose PATH is an empty folder (so no ``ip``):
    each skipped with the reason, and under CI failed with it instead."""
    empty = tmp_path / "bin"
    empty.mkdir()
    for ci, fails in (("", False), ("1", True)):
        report = tmp_path / f"ci-{ci or 'unset'}.xml"
        done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "",  # slow ones too
                               f"--junitxml={report}", *NAMESPACE_TESTS], cwd=REPO, capture_output=True, text=True,
                              timeout=300, stdin=subprocess.DEVNULL, env=dict(os.environ, PATH=str(empty), CI=ci))
        assert done.returncode == (1 if fails else 0), done.stdout[-3000:] + done.stderr[-3000:]
        cases = ET.parse(report).getroot().iter("testcase")
        outcomes = {case.get("name"): [(child.tag, child.get("message", "")) for child in case] for case in cases}
        assert sorted(outcomes) == sorted(test.rsplit("::", 1)[1] for test in NAMESPACE_TESTS), outcomes
        for name, results in outcomes.items():
            assert len(results) == 1, (name, results)
            tag, message = results[0]
            assert ("no `ip` command" in message
                    and ("CI is set, so the network-namespace tests may not be skipped" in message) is fails), message
            assert (tag in ("failure", "error")) if fails else tag == "skipped", (ci, name, tag)


def _scenario(tmp_path, goal_y: float = 6.0, time_limit: float = 30.0):
    """A straight drive past a static obstacle, one pedestrian walking the other way beside it."""
    data = {"name": "two-hosts", "seed": 3, "time_limit": time_limit,
            "robot": {"start": [0.0, 0.0], "goal": [0.0, goal_y]},
            "obstacles": [{"center": [-2.5, goal_y / 2], "radius": 0.3}],
            "pedestrians": [{"start": [3.0, goal_y + 1.0], "goal": [3.0, 0.0], "speed": 1.0}]}
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(data))
    return scenarios.load(path)[0], path


def _host_a(hosts, processes, path, out, timing: str, *extra: str):
    """The laptop: router (listening on every address of its namespace), sim, pedestrians."""
    child = processes.start(hosts.socnav("a", "launch", EPISODE, "--param", f"scenario={path}",
                                         "--param", f"timing={timing}", "--param", f"out={out}",
                                         "--param", f"listen=tcp/0.0.0.0:{PORT}", "--insecure",  # the test's own link
                                         "--skip", "local-planner", *extra))
    processes.wait_text(child, "listening on", stream="stdout", timeout=30)
    return child


def _planner_host_b(hosts, processes, path, timing: str):
    """The robot: only the local planner, a client of the laptop's router across the link."""
    router = f"tcp/{hosts.address('a', 'b')}:{PORT}"
    return processes.start(hosts.socnav("b", "launch", EPISODE, "--param", f"scenario={path}",
                                        "--param", f"timing={timing}", "--param", f"connect={router}",
                                        "--only", "local-planner"))


def _probe(hosts, processes, host: str = "a"):
    probe = processes.start(hosts.probe(host, f"tcp/127.0.0.1:{PORT}"))
    processes.wait_text(probe, '"ready"', stream="stdout", timeout=30)
    return probe


def _records(probe) -> list[dict]:
    return netns.read_probe(probe.output_paths[0])


def test_an_episode_with_the_planner_on_another_host_equals_the_in_process_run(namespaces, tmp_path, processes):
    scenario, path = _scenario(tmp_path)
    out = tmp_path / "out"
    with netns.Hosts(["a", "b"], [("a", "b")]) as hosts:
        laptop = _host_a(hosts, processes, path, out, "lockstep")
        robot = _planner_host_b(hosts, processes, path, "lockstep")
        assert processes.exit_code(laptop, 90) == 0, processes.text(laptop, "stdout")[-3000:]
        assert processes.exit_code(robot, 30) == 0, (processes.text(robot, "stdout")[-3000:]
                                                     + processes.text(robot)[-3000:])
    laptop_log, robot_log = processes.text(laptop, "stdout"), processes.text(robot, "stdout")
    assert "here router, sim, pedestrians; elsewhere local-planner" in laptop_log
    assert "here local-planner; elsewhere router, sim, pedestrians" in robot_log
    assert "episode two-hosts: success" in robot_log, "the robot's launcher heard the outcome over the link"
    metrics = json.loads((out / "metrics.json").read_text())
    local = run_episode(scenario, make("sfm"))
    assert metrics["outcome"] == local.outcome.value == "success"
    assert np.array_equal(np.load(out / "trajectory.npz")["robot"], local.robot), "bit for bit across hosts"


@pytest.mark.parametrize("cut_for", [2.5, pytest.param(1.5, marks=pytest.mark.slow)])
def test_cutting_the_link_stops_the_robot_and_restoring_it_resumes_without_restarts(namespaces, tmp_path,
                                                                                    processes, cut_for):
    """2.5 s is longer than the lease (2 s): the sessions drop and the client must reconnect."""
    _, path = _scenario(tmp_path, goal_y=4.5, time_limit=40.0)
    out = tmp_path / "out"
    with netns.Hosts(["a", "b"], [("a", "b")]) as hosts:
        laptop = _host_a(hosts, processes, path, out, "realtime")
        probe = _probe(hosts, processes)
        robot = _planner_host_b(hosts, processes, path, "realtime")
        moving = wait_until(lambda: [r for r in _records(probe) if r.get("speed", 0) > 0.3], 60)
        assert moving, f"the robot never drove:\n{processes.text(laptop, 'stdout')[-3000:]}"
        driving = moving[0]["state"] + round(0.5 / DEFAULT_DT)  # half a second of sim time later
        assert wait_until(lambda: any(r.get("state", -1) >= driving for r in _records(probe)), 30), \
            "the sim stopped stepping"
        before = {host: hosts.pids(host) for host in ("a", "b")}
        cut = hosts.set_link("a", "b", up=False)
        time.sleep(cut_for)  # the link down this long (wall time, as the lease counts) is what is tested
        restored = hosts.set_link("a", "b", up=True)
        resumed = wait_until(lambda: [r for r in _records(probe) if r["t"] > restored and r.get("speed", 0) > 0.05],
                             30, 0.05)
        after = {host: hosts.pids(host) for host in ("a", "b")}
        assert processes.exit_code(laptop, 90) == 0, processes.text(laptop, "stdout")[-3000:]
        assert processes.exit_code(robot, 30) == 0, processes.text(robot, "stdout")[-3000:]
    states = [r for r in _records(probe) if "state" in r]
    stopped = next((r for r in states if r["t"] > cut and r["speed"] < 1e-3), None)
    assert stopped is not None and stopped["t"] < restored, "the robot did not stop while the link was down"
    assert all(r["speed"] < 1e-3 for r in states if stopped["t"] <= r["t"] <= restored), "moved while cut off"
    assert resumed, "the robot never moved again after the link came back"
    # In sim time, from the last state the sim's host saw before the cut (the restore): the realtime sim
    # never steps faster than the wall clock that the watchdog, the lease and the reconnection count, only
    # slower when the machine is loaded, so a load makes these bounds looser, never tighter.
    at_cut = [r for r in states if r["t"] < cut][-1]
    at_restore = [r for r in states if r["t"] < restored][-1]
    stop_latency = (stopped["state"] - at_cut["state"]) * DEFAULT_DT
    resume_time = (resumed[0]["state"] - at_restore["state"]) * DEFAULT_DT
    print(f"\nlink cut for {cut_for:.1f} s while driving at {at_cut['speed']:.2f} m/s: the robot stopped "
          f"{stop_latency:.3f} s of sim time after the cut ({stopped['t'] - cut:.3f} s of wall time) and moved "
          f"again {resume_time:.3f} s of sim time after the restore ({resumed[0]['t'] - restored:.3f} s)")
    stop_bound = WATCHDOG + DEFAULT_DT + SCHEDULING_SLACK
    assert stop_latency <= stop_bound, f"stopped {stop_latency:.3f} s of sim time after the cut (bound {stop_bound:.2f} s)"
    resume_bound = DEFAULT_LEASE_MS / 1000 + RETRY_MAX + DEFAULT_DT + 1.0
    assert resume_time <= resume_bound, f"moved again {resume_time:.3f} s of sim time after the restore (bound {resume_bound})"
    assert after == before, "no process exited or started: the client reconnected by itself"
    assert not re.search(r"restart \d+ of", processes.text(robot, "stdout") + processes.text(laptop, "stdout"))
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["outcome"] == "success" and metrics["stats"]["watchdog_stops"] >= 1


@pytest.mark.slow  # 10 s; tests/test_launch.py's killed node restarted by its policy is the default tier's
def test_a_planner_on_the_other_host_takes_over_when_the_first_is_killed(namespaces, tmp_path, processes):
    """Planner 1 (sfm) next to the sim on the laptop drives; planner 2 (vo) starts on the robot
    host; planner 1 is SIGKILLed; planner 2's commands carry on and the robot never stops."""
    _, path = _scenario(tmp_path, goal_y=6.0, time_limit=40.0)
    out = tmp_path / "out"
    client = ["--timing", "realtime", "--mode", "client", "--no-multicast", "--connect"]
    with netns.Hosts(["a", "b"], [("a", "b")]) as hosts:
        laptop = _host_a(hosts, processes, path, out, "realtime")
        probe = _probe(hosts, processes)
        first = processes.start(hosts.socnav("a", "local-planner", "--planner", "sfm", *client,
                                             f"tcp/127.0.0.1:{PORT}"))
        assert wait_until(lambda: [r for r in _records(probe) if r.get("speed", 0) > 0.3], 60), \
            processes.text(laptop, "stdout")[-3000:]
        second = processes.start(hosts.socnav("b", "local-planner", "--planner", "vo", *client,
                                              f"tcp/{hosts.address('a', 'b')}:{PORT}"))
        assert wait_until(lambda: [r for r in _records(probe) if r.get("source") == "vo"], 30), \
            f"the second planner's commands never reached the sim's host:\n{processes.text(second)[-2000:]}"
        killed = time.monotonic()
        first.send_signal(signal.SIGKILL)
        first.wait(10)
        assert processes.exit_code(laptop, 90) == 0, processes.text(laptop, "stdout")[-3000:]
        assert second.poll() is None
    records = _records(probe)
    after = [r for r in records if "cmd" in r and r["t"] > killed + 0.1]
    assert after and all(r["source"] == "vo" for r in after), "after the kill only the second planner drives"
    times = [killed] + [r["t"] for r in records if "cmd" in r and r["t"] > killed]
    gap = max(b - a for a, b in itertools.pairwise(times))
    end = next(r["t"] for r in records if r.get("event") == "success")
    slowest = min((r["speed"] for r in records if "state" in r and killed < r["t"] < end - 1.0), default=math.nan)
    metrics = json.loads((out / "metrics.json").read_text())
    print(f"\nhot swap: the first planner killed; the longest wait for a command after it {gap:.3f} s "
          f"(watchdog {WATCHDOG} s), watchdog stops {metrics['stats']['watchdog_stops']}; the slowest speed "
          f"until the last second {slowest:.2f} m/s")
    assert metrics["outcome"] == "success"
    assert metrics["planner"] == "vo", "the sim names the planner that drove last"


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-s"]))
