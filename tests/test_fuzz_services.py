"""Every service as a process under a seeded storm of bad bytes and extreme-but-valid messages on
every key it reads: none crashes, the sim keeps stepping, and every command stays finite and
within the planner's limits."""

from __future__ import annotations

import json
import math
import os
import signal
import time

import numpy as np

from helpers import Collector, connect_flags, wait_until
from shared import keys
from shared.messages import (
    MAX_AGENTS,
    MAX_COORD,
    ClockTick,
    Goal,
    Obstacles,
    ObstacleState,
    Pedestrians,
    PedestrianState,
    PlannedPath,
    RobotState,
    Room,
    VelocityCommand,
)
from shared.scenarios import parse, save

ROBOT = keys.RobotKeys()
QUIET = ("--log-level", "ERROR")
MAX_SPEED, MAX_OMEGA = 1.2, 4.0  # the local planner node's defaults


def _extreme_messages(rng: np.random.Generator) -> list[tuple[str, bytes]]:
    """Valid messages at the edges of their schemas (the decoders accept them; the cores must cope)."""
    far = MAX_COORD * 0.999
    huge_room = Room(x_min=-far, x_max=far, y_min=-far, y_max=far)
    on_robot = [PedestrianState(id=i, x=0.0, y=0.0, vx=99.0, vy=-99.0, radius=0.3) for i in range(MAX_AGENTS)]
    walls = [ObstacleState(id=i, x=float(rng.uniform(-far, far)), y=float(rng.uniform(-far, far)), radius=100.0)
             for i in range(MAX_AGENTS)]
    zigzag = tuple((float(x), float(y)) for x, y in rng.uniform(-far, far, (2048, 2)))
    return [
        (ROBOT.goal, Goal(stamp=1.0, seq=1, x=far, y=-far).to_msgpack()),
        (ROBOT.goal, Goal(stamp=1.0, seq=2, x=0.0, y=0.0).to_msgpack()),
        (ROBOT.state, RobotState(stamp=1.0, seq=10**9, x=far, y=far, theta=9.9, vx=99.0, vy=-99.0,
                                 omega=9.0).to_msgpack()),
        (keys.PEDESTRIANS, Pedestrians(stamp=1.0, seq=3, pedestrians=tuple(on_robot)).to_msgpack()),
        (keys.OBSTACLES, Obstacles(stamp=1.0, seq=4, room=huge_room, obstacles=tuple(walls)).to_msgpack()),
        (keys.OBSTACLES, Obstacles(stamp=1.0, seq=5, room=Room(x_min=0.0, x_max=1e-3, y_min=0.0, y_max=1e-3),
                                   obstacles=()).to_msgpack()),
        (ROBOT.path, PlannedPath(stamp=1.0, seq=6, points=zigzag, sigmas=((0.0, 0.0),) * 2048).to_msgpack()),
        (ROBOT.cmd_vel, VelocityCommand(stamp=1.0, seq=7, vx=99.0, vy=99.0, omega=9.0).to_msgpack()),
        (keys.CLOCK, ClockTick(stamp=1.0, seq=8, tick=2**62, dt=10.0, mode="lockstep").to_msgpack()),
    ]


def _garbage(rng: np.random.Generator, valid: list[bytes]) -> bytes:
    choice = rng.integers(4)
    if choice == 0:
        return rng.bytes(int(rng.integers(0, 300)))
    source = bytearray(valid[int(rng.integers(len(valid)))])
    if choice == 1 and source:
        for _ in range(int(rng.integers(1, 6))):
            source[int(rng.integers(len(source)))] = int(rng.integers(256))
        return bytes(source)
    if choice == 2:
        return bytes(source[: int(rng.integers(len(source) + 1))])
    return json.dumps({"schema": "socnav.Goal", "version": 1, "x": "NaN"}).encode()


def test_every_service_survives_a_storm_on_its_inputs(processes, zenoh_hub, tmp_path):
    # a big room, so nothing the storm makes the robot do can end the episode within a few seconds
    save(parse({"name": "storm", "time_limit": 600.0, "room": {"x_min": -50, "x_max": 50, "y_min": -50, "y_max": 50},
                "robot": {"start": [0.0, 0.0], "goal": [0.0, 40.0]},
                "obstacles": [{"center": [20.0, 20.0], "radius": 0.5}],
                "pedestrians": [{"start": [-40.0, -40.0], "goal": [-45.0, -45.0]},
                                {"start": [40.0, -40.0], "goal": [45.0, -45.0], "speed": 1.0}]}), tmp_path / "s.json")
    bus, endpoint = zenoh_hub
    connect = connect_flags(endpoint)
    realtime = ("--timing", "realtime")
    alive: set[str] = set()
    bus.watch_liveliness(keys.ALIVE_ALL, lambda key, up: up and alive.add(key.rsplit("/", 1)[-1]))
    commands = Collector(bus, ROBOT.cmd_vel, VelocityCommand)
    states = Collector(bus, ROBOT.state, RobotState)
    children = {
        "sim": processes.socnav(*QUIET, "sim", "--scenario", str(tmp_path / "s.json"), *realtime,
                                "--participants", "", "--answers", "", "--max-ticks", "100000", *connect),
        "pedestrians": processes.socnav(*QUIET, "pedestrians", "--scenario", str(tmp_path / "s.json"), *realtime,
                                        *connect),
        "local-planner": processes.socnav(*QUIET, "local-planner", "--planner", "cnp-local-fallback", *realtime,
                                          *connect),
        "global-planner": processes.socnav(*QUIET, "global-planner", "--planner", "cnp", *realtime, *connect),
        "recorder": processes.socnav(*QUIET, "recorder", "--out", str(tmp_path / "storm.mcap"), *connect),
    }
    services = set(children) - {"sim"}
    assert wait_until(lambda: services <= alive, 60.0), f"not alive: {services - alive}"
    assert states.wait_for(lambda m: True, 60.0), "the sim publishes no state"
    rng = np.random.default_rng(2026)
    extreme = _extreme_messages(rng)
    valid = [payload for _, payload in extreme]
    input_keys = sorted({key for key, _ in extreme})
    for sent in range(1, 4001):
        if rng.random() < 0.3:
            key, payload = extreme[int(rng.integers(len(extreme)))]
        else:
            key, payload = input_keys[int(rng.integers(len(input_keys)))], _garbage(rng, valid)
        bus.session.put(key, payload)
        if sent % 20 == 0:
            time.sleep(0.01)  # the storm's pace (at most 2,000 payloads a second), not a wait for anything
    storm_end = time.monotonic()
    # after the storm the sim still steps and the planner still answers the sim's states
    last = max(m.seq for m in states.messages() if m.seq < 10**9)
    assert states.wait_for(lambda m: last + 40 <= m.seq < 10**9, 60.0), "the sim stopped stepping"
    assert commands.wait_for(lambda m: m.source in ("cnp-local", "sfm"), 60.0, since=storm_end), \
        "the planner stopped answering"
    dead = {name: child.returncode for name, child in children.items() if child.poll() is not None}
    assert not dead, f"crashed: {dead}"
    sim_states = [m for m in states.messages() if m.seq < 10**9]
    assert all(math.isfinite(v) for m in sim_states for v in (m.x, m.y, m.vx, m.vy, m.omega))
    for command in [m for m in commands.messages() if m.source in ("cnp-local", "sfm")]:
        assert math.isfinite(command.vx) and math.isfinite(command.vy) and math.isfinite(command.omega)
        assert math.hypot(command.vx, command.vy) <= MAX_SPEED + 1e-9 and abs(command.omega) <= MAX_OMEGA + 1e-9
    recorder = children["recorder"]
    os.killpg(recorder.pid, signal.SIGTERM)
    assert processes.exit_code(recorder) == 0, recorder.stderr.read()[-2000:]
    report = json.loads(processes.text(recorder, "stdout").strip().splitlines()[-1])
    assert report["written"] > 0 and report["undecodable"] > 100
