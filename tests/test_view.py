"""``socnav view``: a Foxglove WebSocket client (the protocol's JSON control messages and binary
message frames, ``websockets``) connected during a real episode sees the advertised channels,
subscribes, and gets messages whose content is what the bus carried."""

from __future__ import annotations

import json
import signal
import struct
import time

from websockets.sync.client import connect

from helpers import QUIET, REPO, Collector, connect_flags, hub
from services.tools.view_cmd import NUMBER_SCHEMAS
from shared import keys
from shared.messages import RobotState, VelocityCommand

ROBOT = keys.RobotKeys()
SCENE = {"name": "view-corridor", "seed": 3, "time_limit": 30.0, "robot": {"start": [0.0, 0.0], "goal": [0.0, 5.0]},
         "pedestrians": [{"start": [2.0, 3.0], "goal": [-2.0, 3.0], "speed": 0.6}]}
MESSAGE_DATA = 0x01
"""The protocol's binary opcode of a message frame: subscription id (u32), log time (u64 ns), payload."""


def documented_command(endpoint: str) -> list[str]:
    """docs/view.md's ``socnav view`` line, with this test's router endpoint and any free port."""
    line = next(line for line in (REPO / "docs" / "view.md").read_text().splitlines()
                if line.startswith("socnav view "))
    argv = line.split()[1:]
    argv[argv.index("--connect") + 1] = endpoint
    argv[argv.index("--port") + 1] = "0"
    return argv + ["--mode", "peer", "--listen", "tcp/127.0.0.1:0", "--no-multicast"]


def test_a_client_sees_the_channels_subscribes_and_gets_what_the_bus_carried(processes, tmp_path):
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(SCENE))
    with hub() as (bus, endpoint):
        states, commands = Collector(bus, ROBOT.state, RobotState), Collector(bus, ROBOT.cmd_vel, VelocityCommand)
        view = processes.socnav(*QUIET, *documented_command(endpoint))
        url = json.loads(processes.lines(view, 1)[0])["url"]
        assert url.startswith("ws://127.0.0.1:")
        for argv in (["sim", "--scenario", str(scene), "--timing", "realtime", "--out", str(tmp_path / "out")],
                     ["pedestrians", "--scenario", str(scene)], ["local-planner", "--planner", "sfm"]):
            processes.socnav(*QUIET, *argv, *connect_flags(endpoint))
        with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=10) as client:
            assert json.loads(client.recv(timeout=10))["op"] == "serverInfo"
            channels: dict[str, dict] = {}
            wanted = {"/socnav/robot", "/socnav/command", "/foxglove/scene/robot", "/foxglove/scene/pedestrians"}
            deadline = time.monotonic() + 60
            while not wanted <= set(channels) and time.monotonic() < deadline:
                control = json.loads(client.recv(timeout=60))
                if control["op"] == "advertise":
                    channels |= {c["topic"]: c for c in control["channels"]}
            assert wanted <= set(channels), f"advertised only {sorted(channels)}"
            assert all(c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema" for c in channels.values())
            assert json.loads(channels["/socnav/robot"]["schema"]) == NUMBER_SCHEMAS["/socnav/robot"]
            assert channels["/foxglove/scene/robot"]["schemaName"] == "foxglove.SceneUpdate"
            topics = {1: "/socnav/robot", 2: "/socnav/command", 3: "/foxglove/scene/pedestrians"}
            client.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": sub, "channelId": channels[topic]["id"]} for sub, topic in topics.items()]}))
            received: dict[str, list[dict]] = {topic: [] for topic in topics.values()}
            while min(len(v) for v in received.values()) < 20 and time.monotonic() < deadline:
                frame = client.recv(timeout=30)
                if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                    subscription, _ = struct.unpack_from("<IQ", frame, 1)
                    received[topics[subscription]].append(json.loads(frame[13:]))
        processes.lines(view, 1)
        view.send_signal(signal.SIGTERM)
        assert processes.exit_code(view, 30) == 0, processes.text(view)[-2000:]
        final = json.loads(processes.lines(view, 2)[1])
    assert min(len(v) for v in received.values()) >= 20, {k: len(v) for k, v in received.items()}
    bus_states = {m.stamp: m for m in states.messages()}
    for body in received["/socnav/robot"]:
        state = bus_states[body["stamp"]]
        assert (body["x"], body["y"], body["theta"], body["vx"], body["vy"]) == (
            state.x, state.y, state.theta, state.vx, state.vy)
    bus_commands = {m.stamp: m for m in commands.messages()}
    for body in received["/socnav/command"]:
        command = bus_commands[body["stamp"]]
        assert (body["vx"], body["vy"], body["omega"], body["source"], body["reason"]) == (
            command.vx, command.vy, command.omega, command.source, command.reason) and body["source"] == "sfm"
        assert body["reason"] == "" and body["reason_index"] == 0, "no guard: nobody took the wheel"
    people = [entity for body in received["/foxglove/scene/pedestrians"] for entity in body["entities"]]
    assert people and all(entity["frame_id"] == "world" for entity in people)
    assert final["logged"] > 60 and final["dropped"] == 0
