"""Many robots on one Zenoh network: keys namespaced by robot id, and two robots, each with its own
sim, pedestrians and planner on its own host, over a mesh of two routers (one per host), recorded
by one recorder.

The two-robot run is lockstep, so "each robot hears only its own commands" (and its own crowd, clock
and participants) is checked exactly: each robot's trajectory is bit for bit its in-process run,
which any message of the other robot's would break. Skipped, with the reason, only where network
namespaces cannot be made, and failed instead under CI (``netns.require``).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import netns
from services.local_planner.registry import make
from services.recorder.core import read_recording
from services.recorder.episodes import split_episodes
from services.stack.inprocess import run_episode
from services.stack.launch import STACKS, load_stack
from shared import keys, scenarios
from shared.errors import ConfigError

ROBOT_STACK = str(STACKS / "robot.yaml")
PORT = 7447


def test_robot_ids_namespace_every_key_but_the_default_robot_keeps_the_single_robot_layout():
    default, beta = keys.RobotKeys(), keys.RobotKeys("beta")
    assert (default.pedestrians, default.obstacles, default.clock) == (keys.PEDESTRIANS, keys.OBSTACLES, keys.CLOCK)
    assert default.alive("sim") == keys.alive("sim") and default.alive_all == keys.ALIVE_ALL
    assert [beta.state, beta.cmd_vel, beta.pedestrians, beta.obstacles, beta.clock, beta.alive("sim")] == [
        "socnav/beta/state", "socnav/beta/cmd_vel", "socnav/beta/world/pedestrians", "socnav/beta/world/obstacles",
        "socnav/beta/clock", "socnav/beta/alive/sim"]
    assert beta.alive_all == "socnav/beta/alive/*"
    for reserved in ("world", "clock", "alive"):  # so socnav/<robot>/... never meets the default's keys
        with pytest.raises(ConfigError, match=f"robot id: '{reserved}' is reserved"):
            keys.RobotKeys(reserved)


def test_the_robot_stack_namespaces_every_node_and_meshes_its_router():
    stack = load_stack("robot")
    params = {"robot": "beta", "scenario": "s.json", "connect": "tcp/127.0.0.1:1", "listen": "tcp/0.0.0.0:7447",
              "peers": ["tcp/198.18.0.1:7447", "tcp/198.18.1.1:7447"], "recording": "f.mcap",
              "record_also": ["alpha"]}
    assert stack.argv("router", params) == ["router", "--listen", "tcp/0.0.0.0:7447", "--connect=tcp/198.18.0.1:7447",
                                            "--connect=tcp/198.18.1.1:7447", "--no-multicast"]
    for name in ("sim", "pedestrians", "local-planner"):
        argv = stack.argv(name, params)
        assert argv[argv.index("--robot") + 1] == "beta", name
    assert stack.argv("recorder", params, zenoh=False) == ["recorder", "--out", "f.mcap", "--robot", "beta",
                                                           "--robot=alpha"]
    assert stack.participants(params) == ["recorder", "pedestrians", "local-planner"]
    assert stack.argv("router", {"listen": "tcp/127.0.0.1:0"}) == ["router", "--listen", "tcp/127.0.0.1:0",
                                                                   "--no-multicast"]


def _scenario(tmp_path, family: str, seed: int):
    scenario = scenarios.generate(family, 1, seed)[0]
    path = tmp_path / f"{family}-{seed}.json"
    scenarios.save([scenario], path)
    return scenario, path


@pytest.mark.slow  # 9 s; test_the_robot_stack_namespaces_every_node_and_meshes_its_router is the default tier's
def test_two_robots_over_a_mesh_of_two_routers_each_hear_only_their_own_and_one_recorder_records_both(
        tmp_path, processes):
    netns.require()
    robots = {"alpha": ("a", "sfm", *_scenario(tmp_path, "crowd", 3)),
              "beta": ("b", "vo", *_scenario(tmp_path, "paper", 11))}
    recording = tmp_path / "fleet.mcap"
    launches = {}
    with netns.Hosts(["a", "b"], [("a", "b")]) as hosts:
        # The fleet's router and recorder on host a outlive both launches: a launch stops its own router
        # when its episode ends, which would cut the recorder off from a robot still running.
        router = processes.start(hosts.socnav("a", "router", "--listen", f"tcp/0.0.0.0:{PORT}", "--no-multicast",
                                                "--insecure"))  # plain tcp/ on the namespaces the test made
        processes.wait_text(router, '{"router"', stream="stdout", timeout=30)
        recorder = processes.start(hosts.socnav(
            "a", "recorder", "--out", str(recording), "--robot", "alpha", "--robot", "beta",
            "--mode", "client", "--connect", f"tcp/127.0.0.1:{PORT}", "--no-multicast"))
        for robot, (host, planner, _scenario_, path) in robots.items():
            if host == "a":  # on the fleet's router
                here = ["--param", f"connect=tcp/127.0.0.1:{PORT}", "--skip", "router,recorder"]
            else:  # a router of its own, meshed with a's: beta's traffic crosses the mesh to the recorder
                here = ["--param", f"listen=tcp/0.0.0.0:{PORT}", "--param", f"peers=tcp/{hosts.address('a', 'b')}:{PORT}",
                        "--skip", "recorder", "--insecure"]
            launches[robot] = processes.start(hosts.socnav(
                host, "launch", ROBOT_STACK, "--param", f"robot={robot}", "--param", f"planner={planner}",
                "--param", f"scenario={path}", "--param", "timing=lockstep", "--param", f"out={tmp_path / robot}",
                "--param", f"recording={recording}", *here))  # the recorder is skipped: the sim waits for it
        for robot, launch in launches.items():
            assert processes.exit_code(launch, 90) == 0, processes.text(launch, "stdout")[-3000:]
            assert "participant recorder GONE" not in processes.text(launch, "stdout"), robot
        recorder.terminate()
        assert processes.exit_code(recorder, 30) == 0, processes.text(recorder)[-2000:]
    report = json.loads(processes.text(recorder, "stdout").strip().splitlines()[-1])
    assert report["dropped"] == 0
    records = read_recording(recording)
    topics = {record.topic for record in records}
    assert not any(topic.startswith(("socnav/world/", "socnav/clock", "socnav/robotino/")) for topic in topics)
    for robot, (_host, planner, scenario, _path) in robots.items():
        robot_keys = keys.RobotKeys(robot)
        assert {robot_keys.state, robot_keys.cmd_vel, robot_keys.clock, robot_keys.obstacles} <= topics
        local = run_episode(scenario, make(planner))
        trajectory = np.load(tmp_path / robot / "trajectory.npz")
        assert np.array_equal(trajectory["robot"], local.robot), f"{robot}: not its own in-process run"
        assert np.array_equal(trajectory["pedestrians"], local.pedestrians), robot
        metrics = json.loads((tmp_path / robot / "metrics.json").read_text())
        assert metrics["outcome"] == local.outcome.value and metrics["planner"] == planner, robot
        (episode,) = split_episodes(records, robot)
        assert episode.outcome == local.outcome.value and episode.scenario == scenario.name, robot
        assert episode.ticks() == list(range(len(local.times) - 1)), f"{robot}: every tick recorded"
        assert {command.source for command in episode.commands.values()} == {planner}, robot
        print(f"\n{robot} on host {_host}: {planner} in {scenario.name}: {metrics['outcome']} after "
              f"{metrics['ticks']} ticks, {report['keys'][robot_keys.cmd_vel]} commands recorded")
