"""``socnav export --foxglove IN OUT``: a copy of a recording with Foxglove channels added;
``socnav export --ros2 IN OUT``: the recording as a ROS 2 bag (:mod:`services.tools.ros2_export`).

Every original channel, schema and message is copied unchanged (same log and publish times).
Added JSON channels (message encoding ``json``, ``jsonschema`` schemas from
shared/foxglove_schemas/), at the log time of the message they are drawn from:

=============================  =======================  ======================================
topic                          schema                   from
=============================  =======================  ======================================
``/foxglove/scene/room``       foxglove.SceneUpdate     obstacles (the room's walls)
``/foxglove/scene/obstacles``  foxglove.SceneUpdate     obstacles
``/foxglove/scene/pedestrians``foxglove.SceneUpdate     pedestrians
``/foxglove/scene/robot``      foxglove.SceneUpdate     robot state (+ the newest goal)
``/foxglove/robot/pose``       foxglove.PoseInFrame     robot state
``/foxglove/path``             foxglove.PosesInFrame    path
``/foxglove/scene/path``       foxglove.SceneUpdate     path (line strip)
=============================  =======================  ======================================

Open OUT in Foxglove, add a 3D panel with display frame ``world`` and enable the topics.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path
from collections.abc import Callable
from typing import IO, Iterator

from mcap.writer import CompressionType, Writer

from services.recorder.core import UNREADABLE, RecordCopier, RecordingReader, decode_recorded
from shared import foxglove, keys
from shared.cli import atomic_output, command_parser, output_file, warn
from shared.errors import ConfigError
from shared.messages import Goal, Message, Obstacles, Pedestrians, PlannedPath, RobotState

JSON_ENCODING = "json"
CHUNK_BYTES = 1 << 20

FOXGLOVE_TOPICS: dict[str, tuple[str, type[Message]]] = {
    "/foxglove/scene/room": ("foxglove.SceneUpdate", Obstacles),
    "/foxglove/scene/obstacles": ("foxglove.SceneUpdate", Obstacles),
    "/foxglove/scene/pedestrians": ("foxglove.SceneUpdate", Pedestrians),
    "/foxglove/scene/robot": ("foxglove.SceneUpdate", RobotState),
    "/foxglove/robot/pose": ("foxglove.PoseInFrame", RobotState),
    "/foxglove/path": ("foxglove.PosesInFrame", PlannedPath),
    "/foxglove/scene/path": ("foxglove.SceneUpdate", PlannedPath),
}


class FoxgloveConverter:
    """Pure: one recorded message -> the Foxglove (topic, JSON dict) messages drawn from it."""

    def __init__(self, robot: str = keys.DEFAULT_ROBOT):
        self.robot_keys = keys.RobotKeys(robot)
        self.goal: Goal | None = None
        self.last_room = None

    def convert(self, topic: str, message: Message) -> Iterator[tuple[str, dict]]:
        if isinstance(message, Goal) and topic == self.robot_keys.goal:
            self.goal = message
        elif isinstance(message, Obstacles):
            if message.room != self.last_room:
                self.last_room = message.room
                yield "/foxglove/scene/room", foxglove.room_scene(message)
            yield "/foxglove/scene/obstacles", foxglove.obstacles_scene(message)
        elif isinstance(message, Pedestrians):
            yield "/foxglove/scene/pedestrians", foxglove.pedestrians_scene(message)
        elif isinstance(message, RobotState) and topic == self.robot_keys.state:
            yield "/foxglove/scene/robot", foxglove.robot_scene(message, self.goal)
            yield "/foxglove/robot/pose", foxglove.robot_pose(message)
        elif isinstance(message, PlannedPath) and topic == self.robot_keys.path:
            yield "/foxglove/path", foxglove.path_poses(message)
            yield "/foxglove/scene/path", foxglove.path_scene(message)


def export_foxglove(source: IO[bytes], target: IO[bytes], robot: str = keys.DEFAULT_ROBOT,
                    report: Callable[[str], object] | None = None, name: str = "IN") -> dict[str, int]:
    """Copy ``source`` into ``target`` adding the Foxglove channels; returns message counts. A
    recording cut short is copied up to its last complete chunk (``report`` says what was lost)."""
    reader = RecordingReader(source, report, name)
    writer = Writer(target, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD, enable_crcs=True)
    writer.start(profile=reader.header.profile, library="socnav-export")
    copier = RecordCopier(writer)
    fox_schemas = {name: writer.register_schema(name, "jsonschema", foxglove.schema_bytes(name))
                   for name in dict.fromkeys(s for s, _ in FOXGLOVE_TOPICS.values())}
    fox_channels: dict[str, int] = {}
    converter = FoxgloveConverter(robot)
    counts = {"copied": 0, "foxglove": 0, "undecodable": 0}
    for schema, channel, message in reader.messages():
        copier.add(schema, channel, message)
        counts["copied"] += 1
        decoded = decode_recorded(channel, message, counts)
        if decoded is None:
            continue
        for topic, body in converter.convert(channel.topic, decoded):
            if topic not in fox_channels:
                fox_channels[topic] = writer.register_channel(topic, JSON_ENCODING, fox_schemas[FOXGLOVE_TOPICS[topic][0]])
            writer.add_message(fox_channels[topic], message.log_time, json.dumps(body).encode(),
                               message.publish_time, message.sequence)
            counts["foxglove"] += 1
    copier.add_metadata(reader.metadata())
    writer.finish()
    return counts


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    kind = parser.add_mutually_exclusive_group(required=True)
    kind.add_argument("--foxglove", action="store_true",
                      help="a copy with Foxglove well-known-schema JSON channels added")
    kind.add_argument("--ros2", action="store_true",
                      help="a ROS 2 bag (rosbag2 MCAP: ros2msg schemas, CDR): /cmd_vel, /odom, /tf, /plan, "
                           "/people, /obstacles, /clock")
    parser.add_argument("input", metavar="IN", help="MCAP recording")
    parser.add_argument("output", metavar="OUT", help="MCAP file to write")
    parser.add_argument("--robot", default=keys.DEFAULT_ROBOT, help=f"robot id (default {keys.DEFAULT_ROBOT})")
    return parser


def run(args: argparse.Namespace) -> int:
    export = export_foxglove
    if args.ros2:
        missing = [name for name in ("mcap_ros2", "rosbags") if importlib.util.find_spec(name) is None]
        if missing:
            raise ConfigError(f"--ros2: needs the ros2 extra (pip install -e '.[ros2]'); missing: {', '.join(missing)}")
        from services.tools.ros2_export import export_ros2 as export
    source, target = Path(args.input), output_file(args.output, "OUT")
    if source.resolve() == target.resolve():
        raise ConfigError("OUT: must differ from IN")
    keys.check_robot(args.robot, "--robot")
    try:
        src = open(source, "rb")
    except OSError as exc:
        raise ConfigError(f"IN: cannot read {source}: {exc.strerror or exc}") from None
    with src:
        try:
            with atomic_output(target) as tmp, open(tmp, "wb") as dst:
                counts = export(src, dst, args.robot, report=warn, name=str(source))
        except UNREADABLE as exc:
            raise ConfigError(f"IN: {source} is not a readable MCAP file: {exc}") from None
    sys.stdout.write(json.dumps({"out": str(target), **counts}) + "\n")
    return 0
