"""``socnav view``: the running bus, live in Foxglove, over its WebSocket protocol (``foxglove-sdk``).

Open Foxglove, "Open connection", ``ws://127.0.0.1:8765`` (the address it prints). Channels (JSON,
with their JSON schemas advertised):

- the scene, as ``socnav export --foxglove`` draws it: ``/foxglove/scene/room``, ``.../obstacles``,
  ``.../pedestrians``, ``.../robot``, ``.../path`` (the global path with its 2-sigma band), and
  ``/foxglove/robot/pose``, ``/foxglove/path``; add a 3D panel with display frame ``world``;
- the numbers, for Plot panels: ``/socnav/robot`` (pose, velocity, ``speed``), ``/socnav/command``
  (the command, its ``speed``, ``source``: who drove, and ``source_index``, that source's number
  in order of first appearance, so a plot shows the hand-overs; ``reason``: why the guard's
  expert drove, and ``reason_index``, 0 while the learned planner drives), ``/socnav/events``
  (outcomes).

Every subscription decodes and validates what it receives (a bad message is dropped and counted,
``dropped`` in the final JSON line). The server listens on ``--host`` (default 127.0.0.1, this
machine only). Stops on SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
import threading
import time

from services.tools.export_cmd import FOXGLOVE_TOPICS, FoxgloveConverter
from shared import foxglove as foxglove_schemas
from shared import keys
from shared.bus import Bus, add_zenoh_arguments, options_from_args
from shared.cli import command_parser
from shared.errors import ConfigError
from shared.messages import EpisodeEvent, Goal, Message, Obstacles, Pedestrians, PlannedPath, RobotState, VelocityCommand
from shared.node import stop_event

DEFAULT_PORT = 8765
NUMBER_SCHEMAS: dict[str, dict] = {
    "/socnav/robot": {"type": "object", "title": "socnav.RobotNumbers", "properties": {
        name: {"type": "number"} for name in ("stamp", "x", "y", "theta", "vx", "vy", "omega", "speed")}},
    "/socnav/command": {"type": "object", "title": "socnav.CommandNumbers", "properties": {
        **{name: {"type": "number"} for name in ("stamp", "vx", "vy", "omega", "speed", "source_index", "reason_index")},
        "source": {"type": "string"}, "reason": {"type": "string"}}},
    "/socnav/events": {"type": "object", "title": "socnav.Event", "properties": {
        "stamp": {"type": "number"}, "kind": {"type": "string"}}},
}


class LiveView:
    """Bus messages -> Foxglove channels of one ``foxglove.Context`` (one server's)."""

    def __init__(self, context, robot: str = keys.DEFAULT_ROBOT):
        import foxglove

        self._foxglove, self._context = foxglove, context
        self.robot_keys = keys.RobotKeys(robot)
        self.converter = FoxgloveConverter(robot)
        self.channels: dict[str, object] = {}
        self.sources: dict[str, int] = {}
        self.reasons: dict[str, int] = {"": 0}
        self.logged = 0
        self._lock = threading.Lock()

    def _channel(self, topic: str):
        if topic not in self.channels:
            if topic in FOXGLOVE_TOPICS:
                name = FOXGLOVE_TOPICS[topic][0]
                data = foxglove_schemas.schema_bytes(name)
            else:
                name, data = NUMBER_SCHEMAS[topic]["title"], json.dumps(NUMBER_SCHEMAS[topic]).encode()
            schema = self._foxglove.Schema(name=name, encoding="jsonschema", data=data)
            self.channels[topic] = self._foxglove.Channel(topic, schema=schema, message_encoding="json",
                                                          context=self._context)
        return self.channels[topic]

    def on_message(self, key: str, message: Message) -> None:
        """Log everything drawn from one bus message (called on Zenoh's threads)."""
        with self._lock:
            now = time.time_ns()
            for topic, body in self._drawn(key, message):
                self._channel(topic).log(body, log_time=now)
                self.logged += 1

    def _drawn(self, key: str, message: Message):
        yield from self.converter.convert(key, message)
        if isinstance(message, RobotState) and key == self.robot_keys.state:
            yield "/socnav/robot", {"stamp": message.stamp, "x": message.x, "y": message.y, "theta": message.theta,
                                    "vx": message.vx, "vy": message.vy, "omega": message.omega,
                                    "speed": math.hypot(message.vx, message.vy)}
        elif isinstance(message, VelocityCommand) and key == self.robot_keys.cmd_vel:
            index = self.sources.setdefault(message.source, len(self.sources))
            why = self.reasons.setdefault(message.reason, len(self.reasons))
            yield "/socnav/command", {"stamp": message.stamp, "vx": message.vx, "vy": message.vy,
                                      "omega": message.omega, "speed": math.hypot(message.vx, message.vy),
                                      "source": message.source, "source_index": index,
                                      "reason": message.reason, "reason_index": why}
        elif isinstance(message, EpisodeEvent) and key == self.robot_keys.events:
            yield "/socnav/events", {"stamp": message.stamp, "kind": message.kind}


SUBSCRIPTIONS: tuple[tuple[str, type[Message]], ...] = (
    ("state", RobotState), ("cmd_vel", VelocityCommand), ("goal", Goal), ("path", PlannedPath),
    ("events", EpisodeEvent), ("pedestrians", Pedestrians), ("obstacles", Obstacles))
"""What the view subscribes to: :class:`shared.keys.RobotKeys` attribute and message type."""


class ViewServer:
    """A Foxglove WebSocket server fed by the bus: start, then stop (a context manager)."""

    def __init__(self, bus: Bus, host: str = "127.0.0.1", port: int = DEFAULT_PORT, robot: str = keys.DEFAULT_ROBOT):
        import foxglove

        self.context = foxglove.Context()
        self.view = LiveView(self.context, robot)
        self.server = foxglove.start_server(name="socnav", host=host, port=port, context=self.context)
        self.url = f"ws://{host}:{self.server.port}"
        robot_keys = keys.RobotKeys(robot)
        self.subscribers = [bus.subscribe(getattr(robot_keys, attribute), kind, self.view.on_message)
                            for attribute, kind in SUBSCRIPTIONS]

    @property
    def dropped(self) -> int:
        return sum(subscriber.stats.dropped for subscriber in self.subscribers)

    def stop(self) -> None:
        for subscriber in self.subscribers:
            subscriber.undeclare()
        self.server.stop()

    def __enter__(self) -> "ViewServer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--host", default="127.0.0.1", help="address the WebSocket server listens on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"its port (default {DEFAULT_PORT}; 0: one the OS picks)")
    parser.add_argument("--robot", default=keys.DEFAULT_ROBOT, help=f"robot id (default {keys.DEFAULT_ROBOT})")
    add_zenoh_arguments(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    if importlib.util.find_spec("foxglove") is None:
        raise ConfigError("socnav view needs the view extra (pip install -e '.[view]'): foxglove-sdk is missing")
    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port: must be in 0..65535, got {args.port}")
    keys.check_robot(args.robot, "--robot")
    stop = stop_event()
    with Bus.open(options_from_args(args)) as bus:
        try:
            server = ViewServer(bus, args.host, args.port, args.robot)
        except RuntimeError as exc:
            raise ConfigError(f"--host/--port: cannot serve on {args.host}:{args.port}: {exc}") from None
        with server:
            print(json.dumps({"url": server.url}), flush=True)
            stop.wait()
            print(json.dumps({"url": server.url, "logged": server.view.logged, "dropped": server.dropped}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(run(build_parser("socnav view").parse_args()))
