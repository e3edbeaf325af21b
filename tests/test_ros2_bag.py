"""``socnav export --ros2``: a recording as a ROS 2 bag, read back message by message with two
independent readers (``rosbags``' CDR deserializer and ``mcap-ros2-support``'s decoder) and every
value compared with the source recording's."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_typestore

from helpers import REPO, examples_recording, socnav
from services.tools.ros2_export import TOPICS, export_ros2
from shared import keys
from shared.messages import Obstacles, Pedestrians, PlannedPath, RobotState, VelocityCommand, decode_any

GOLDEN = REPO / "recordings" / "crowd-3.mcap"
ROBOT = keys.RobotKeys(keys.DEFAULT_ROBOT)
STORE = get_typestore(Stores.ROS2_HUMBLE)


def expected(source: bytes) -> dict[str, list[tuple[int, dict]]]:
    """Per ROS topic, (log time, the values it must carry) from the source, in log-time order,
    written out here from the recording's own messages."""
    topics: dict[str, list] = {topic: [] for topic in TOPICS}
    for _, channel, message in make_reader(io.BytesIO(source)).iter_messages(log_time_order=True):
        decoded = decode_any(message.data)
        t = message.log_time
        if isinstance(decoded, RobotState) and channel.topic == ROBOT.state:
            cos, sin = math.cos(decoded.theta), math.sin(decoded.theta)
            forward, left = cos * decoded.vx + sin * decoded.vy, -sin * decoded.vx + cos * decoded.vy
            topics["/clock"].append((t, {"stamp": decoded.stamp}))
            topics["/odom"].append((t, {"stamp": decoded.stamp, "x": decoded.x, "y": decoded.y, "theta": decoded.theta,
                                        "twist": (forward, left, decoded.omega)}))
            topics["/tf"].append((t, {"stamp": decoded.stamp, "x": decoded.x, "y": decoded.y, "theta": decoded.theta}))
        elif isinstance(decoded, VelocityCommand) and channel.topic == ROBOT.cmd_vel:
            topics["/cmd_vel"].append((t, {"twist": (decoded.vx, decoded.vy, decoded.omega)}))
        elif isinstance(decoded, PlannedPath) and channel.topic == ROBOT.path:
            topics["/plan"].append((t, {"stamp": decoded.stamp, "points": [tuple(p) for p in decoded.points]}))
        elif isinstance(decoded, Pedestrians):
            topics["/people"].append((t, {"discs": [(p.id, p.x, p.y, p.radius) for p in decoded.pedestrians]}))
        elif isinstance(decoded, Obstacles):
            topics["/obstacles"].append((t, {"discs": [(o.id, o.x, o.y, o.radius) for o in decoded.obstacles],
                                             "room": decoded.room}))
    return topics


def seconds(time) -> float:
    return time.sec + time.nanosec * 1e-9


def yaw(q) -> float:
    return 2.0 * math.atan2(q.z, q.w)


def check(topic: str, message, want: dict) -> None:
    """One read-back message (either reader's objects) against the values the source gives."""
    close = lambda a, b: a == pytest.approx(b, abs=1e-9)  # noqa: E731
    if "stamp" in want:
        stamp = message.clock if topic == "/clock" else (
            message.transforms[0].header.stamp if topic == "/tf" else message.header.stamp)
        assert close(seconds(stamp), want["stamp"])
    if topic == "/odom":
        pose = message.pose.pose
        assert message.header.frame_id == "odom" and message.child_frame_id == "base_link"
        assert close(pose.position.x, want["x"]) and close(pose.position.y, want["y"])
        assert close(math.remainder(yaw(pose.orientation) - want["theta"], math.tau), 0.0)
        twist = message.twist.twist
        assert close(twist.linear.x, want["twist"][0]) and close(twist.linear.y, want["twist"][1])
        assert close(twist.angular.z, want["twist"][2])
    elif topic == "/tf":
        (transform,) = message.transforms
        assert transform.header.frame_id == "odom" and transform.child_frame_id == "base_link"
        assert close(transform.transform.translation.x, want["x"]) and close(transform.transform.translation.y, want["y"])
        assert close(math.remainder(yaw(transform.transform.rotation) - want["theta"], math.tau), 0.0)
    elif topic == "/cmd_vel":
        assert (message.linear.x, message.linear.y, message.angular.z) == want["twist"]
    elif topic == "/plan":
        assert [(p.pose.position.x, p.pose.position.y) for p in message.poses] == want["points"]
    elif topic in ("/people", "/obstacles"):
        markers = list(message.markers)
        assert markers[0].action == 3, "DELETEALL first: who left does not linger"
        cylinders = [m for m in markers[1:] if m.type == 3]
        assert [(m.id, m.pose.position.x, m.pose.position.y, m.scale.x / 2) for m in cylinders] == want["discs"]
        if topic == "/obstacles":
            (walls,) = [m for m in markers[1:] if m.type == 4]
            room = want["room"]
            xs, ys = [p.x for p in walls.points], [p.y for p in walls.points]
            assert (min(xs), max(xs), min(ys), max(ys)) == (room.x_min, room.x_max, room.y_min, room.y_max)


@pytest.mark.parametrize("source", ["golden", "examples"])
def test_every_message_reads_back_with_two_readers_and_matches_the_recording(source):
    original = GOLDEN.read_bytes() if source == "golden" else examples_recording()
    target = io.BytesIO()
    counts = export_ros2(io.BytesIO(original), target)
    bag = target.getvalue()
    want = expected(original)
    reader = make_reader(io.BytesIO(bag), decoder_factories=[DecoderFactory()], validate_crcs=True)
    assert reader.get_header().profile == "ros2"
    got: dict[str, list] = {topic: [] for topic in TOPICS}
    for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
        assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
        assert schema.name == TOPICS[channel.topic]
        other = STORE.deserialize_cdr(message.data, schema.name)   # rosbags: its own definitions and decoder
        got[channel.topic].append((message.log_time, decoded, other))
    for topic in TOPICS:
        assert len(got[topic]) == len(want[topic]) == counts["topics"].get(topic, 0), topic
        for (time, decoded, other), (want_time, values) in zip(got[topic], want[topic]):
            assert time == want_time
            check(topic, decoded, values)
            check(topic, other, values)
    present = {topic for topic in TOPICS if want[topic]}
    assert present == (set(TOPICS) if source == "examples" else set(TOPICS) - {"/plan"})


def test_export_command_writes_a_bag_and_names_bad_input(tmp_path):
    out = tmp_path / "bag.mcap"
    done = socnav("export", "--ros2", str(GOLDEN), str(out), timeout=120)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["topics"]["/odom"] == 241 and report["undecodable"] == 0
    assert make_reader(out.open("rb")).get_summary().statistics.message_count == sum(report["topics"].values())
    both = socnav("export", "--ros2", "--foxglove", str(GOLDEN), str(out), timeout=120)
    assert both.returncode == 2 and "not allowed with" in both.stderr
    bad = socnav("export", "--ros2", str(tmp_path / "none.mcap"), str(out), timeout=120)
    assert bad.returncode == 2 and "none.mcap" in bad.stderr


def test_the_docs_example_runs(tmp_path):
    """docs/ros2.md's command and its Python block, run as written, in a scratch directory."""
    text = (REPO / "docs" / "ros2.md").read_text()
    command = text.split("```bash\n", 1)[1].split("```", 1)[0].split()
    assert command[:3] == ["socnav", "export", "--ros2"]
    done = socnav(*[str(REPO / part) if part.startswith("recordings/") else part for part in command[1:]],
                  cwd=tmp_path, timeout=120)
    assert done.returncode == 0, done.stderr
    example = text.split("```python\n", 1)[1].split("```", 1)[0]
    output = io.StringIO()
    cwd = os.getcwd()
    try:
        os.chdir(tmp_path)
        with contextlib.redirect_stdout(output):
            exec(compile(example, "docs/ros2.md", "exec"), {})
    finally:
        os.chdir(cwd)
    sec, nanosec, x = output.getvalue().split()
    assert int(sec) == 0 and int(nanosec) == 0 and float(x) == pytest.approx(0.248)
