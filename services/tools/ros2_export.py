"""``socnav export --ros2 IN OUT``: a recording as a ROS 2 bag (rosbag2's MCAP storage: schemas
``ros2msg``, messages CDR), for ``ros2 bag play``, RViz, Foxglove and the rosbags tools.

=============  =====================================  ==========================================
topic          type                                   from
=============  =====================================  ==========================================
``/clock``     ``rosgraph_msgs/msg/Clock``            robot state: the sim time of each tick
``/odom``      ``nav_msgs/msg/Odometry``              robot state (twist in ``base_link``)
``/tf``        ``tf2_msgs/msg/TFMessage``             robot state: ``odom`` -> ``base_link``
``/cmd_vel``   ``geometry_msgs/msg/Twist``            velocity command (base frame, REP-103)
``/plan``      ``nav_msgs/msg/Path``                  global path
``/people``    ``visualization_msgs/msg/MarkerArray`` pedestrians: a cylinder each
``/obstacles`` ``visualization_msgs/msg/MarkerArray`` obstacles: a cylinder each, the room's walls
=============  =====================================  ==========================================

The world frame is ``odom`` (the simulator's odometry is exact, so it is the map too); header
stamps are sim time (``use_sim_time``, with ``/clock``), log times the recording's own. Each
MarkerArray starts with a DELETEALL marker, so people who left do not linger. Message
definitions are ROS 2 Humble's (the ``rosbags`` type store); the CDR writer is ``mcap-ros2-support``'s.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import IO, Any

from services.recorder.core import RecordingReader, decode_recorded
from shared import keys
from shared.messages import Message, Obstacles, Pedestrians, PlannedPath, RobotState, VelocityCommand
from shared.planning import world_to_base

WORLD_FRAME = "odom"
BASE_FRAME = "base_link"
PERSON_HEIGHT = 1.7
"""m: a pedestrian's marker height."""
OBSTACLE_HEIGHT = 0.5
WALL_WIDTH = 0.05

TOPICS: dict[str, str] = {
    "/clock": "rosgraph_msgs/msg/Clock", "/odom": "nav_msgs/msg/Odometry", "/tf": "tf2_msgs/msg/TFMessage",
    "/cmd_vel": "geometry_msgs/msg/Twist", "/plan": "nav_msgs/msg/Path",
    "/people": "visualization_msgs/msg/MarkerArray", "/obstacles": "visualization_msgs/msg/MarkerArray",
}
MARKER_DELETEALL, MARKER_CYLINDER, MARKER_LINE_STRIP = 3, 3, 4
PERSON_COLOR = {"r": 0.9, "g": 0.45, "b": 0.1, "a": 0.9}
OBSTACLE_COLOR = {"r": 0.4, "g": 0.4, "b": 0.45, "a": 0.9}
WALL_COLOR = {"r": 0.1, "g": 0.1, "b": 0.1, "a": 1.0}


def ros_time(seconds: float) -> dict[str, int]:
    """``builtin_interfaces/Time`` of a time in seconds, to the nanosecond."""
    nanoseconds = int(round(seconds * 1e9))
    return {"sec": nanoseconds // 1_000_000_000, "nanosec": nanoseconds % 1_000_000_000}


def yaw_quaternion(theta: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2.0), "w": math.cos(theta / 2.0)}


def _header(stamp: float, frame: str = WORLD_FRAME) -> dict:
    return {"stamp": ros_time(stamp), "frame_id": frame}


def _cylinder(stamp: float, namespace: str, ident: int, x: float, y: float, radius: float, height: float,
              color: dict) -> dict:
    return {"header": _header(stamp), "ns": namespace, "id": ident, "type": MARKER_CYLINDER, "action": 0,
            "pose": {"position": {"x": x, "y": y, "z": height / 2.0}, "orientation": yaw_quaternion(0.0)},
            "scale": {"x": 2.0 * radius, "y": 2.0 * radius, "z": height}, "color": color}


def _delete_all(stamp: float, namespace: str) -> dict:
    return {"header": _header(stamp), "ns": namespace, "id": 0, "type": 0, "action": MARKER_DELETEALL}


class Ros2Converter:
    """Pure: one recorded message -> the ROS 2 (topic, message dict) messages drawn from it."""

    def __init__(self, robot: str = keys.DEFAULT_ROBOT):
        self.robot_keys = keys.RobotKeys(robot)

    def convert(self, topic: str, message: Message) -> Iterator[tuple[str, dict]]:
        if isinstance(message, RobotState) and topic == self.robot_keys.state:
            yield from self._state(message)
        elif isinstance(message, VelocityCommand) and topic == self.robot_keys.cmd_vel:
            yield "/cmd_vel", {"linear": {"x": message.vx, "y": message.vy, "z": 0.0},
                               "angular": {"x": 0.0, "y": 0.0, "z": message.omega}}
        elif isinstance(message, PlannedPath) and topic == self.robot_keys.path:
            yield "/plan", {"header": _header(message.stamp), "poses": [
                {"header": _header(message.stamp), "pose": {"position": {"x": x, "y": y, "z": 0.0},
                                                           "orientation": yaw_quaternion(0.0)}}
                for x, y in message.points]}
        elif isinstance(message, Pedestrians):
            yield "/people", {"markers": [_delete_all(message.stamp, "pedestrians")] + [
                _cylinder(message.stamp, "pedestrians", p.id, p.x, p.y, p.radius, PERSON_HEIGHT, PERSON_COLOR)
                for p in message.pedestrians]}
        elif isinstance(message, Obstacles):
            room = message.room
            corners = [(room.x_min, room.y_min), (room.x_max, room.y_min), (room.x_max, room.y_max),
                       (room.x_min, room.y_max), (room.x_min, room.y_min)]
            walls = {"header": _header(message.stamp), "ns": "room", "id": 0, "type": MARKER_LINE_STRIP, "action": 0,
                     "pose": {"orientation": yaw_quaternion(0.0)}, "scale": {"x": WALL_WIDTH}, "color": WALL_COLOR,
                     "points": [{"x": x, "y": y, "z": 0.0} for x, y in corners]}
            yield "/obstacles", {"markers": [_delete_all(message.stamp, "obstacles"), walls] + [
                _cylinder(message.stamp, "obstacles", o.id, o.x, o.y, o.radius, OBSTACLE_HEIGHT, OBSTACLE_COLOR)
                for o in message.obstacles]}

    @staticmethod
    def _state(state: RobotState) -> Iterator[tuple[str, dict]]:
        pose = {"position": {"x": state.x, "y": state.y, "z": 0.0}, "orientation": yaw_quaternion(state.theta)}
        vx, vy = world_to_base(state.vx, state.vy, state.theta)   # Odometry's twist is in the child frame
        yield "/clock", {"clock": ros_time(state.stamp)}
        yield "/odom", {"header": _header(state.stamp), "child_frame_id": BASE_FRAME,
                        "pose": {"pose": pose, "covariance": [0.0] * 36},
                        "twist": {"twist": {"linear": {"x": vx, "y": vy, "z": 0.0},
                                            "angular": {"x": 0.0, "y": 0.0, "z": state.omega}},
                                  "covariance": [0.0] * 36}}
        yield "/tf", {"transforms": [{"header": _header(state.stamp), "child_frame_id": BASE_FRAME, "transform": {
            "translation": {"x": state.x, "y": state.y, "z": 0.0}, "rotation": yaw_quaternion(state.theta)}}]}


def message_definitions() -> dict[str, str]:
    """Each exported type's ``ros2msg`` definition (its dependencies appended), ROS 2 Humble's."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    return {name: store.generate_msgdef(name, ros_version=2)[0] for name in dict.fromkeys(TOPICS.values())}


def export_ros2(source: IO[bytes], target: IO[bytes], robot: str = keys.DEFAULT_ROBOT,
                report: Callable[[str], object] | None = None, name: str = "IN") -> dict[str, Any]:
    """Write the ROS 2 bag of the recording ``source`` into ``target``; returns message counts
    (per ROS topic, and recorded messages that were not msgpack or did not decode). A recording
    cut short is read up to its last complete chunk (``report`` says what was lost)."""
    from mcap_ros2.writer import Writer

    reader = RecordingReader(source, report, name)
    writer = Writer(target)
    definitions = message_definitions()
    schemas: dict[str, Any] = {}
    converter = Ros2Converter(robot)
    counts: dict[str, Any] = {"read": 0, "undecodable": 0, "topics": {}}
    for _, channel, message in reader.messages():
        counts["read"] += 1
        decoded = decode_recorded(channel, message, counts)
        if decoded is None:
            continue
        for topic, body in converter.convert(channel.topic, decoded):
            kind = TOPICS[topic]
            if kind not in schemas:
                schemas[kind] = writer.register_msgdef(kind, definitions[kind])
            writer.write_message(topic, schemas[kind], body, log_time=message.log_time,
                                 publish_time=message.publish_time, sequence=counts["topics"].get(topic, 0))
            counts["topics"][topic] = counts["topics"].get(topic, 0) + 1
    writer.finish()
    return counts
