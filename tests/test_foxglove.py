"""``socnav export --foxglove``: every added message validates against the schema registered with
its channel, which is our subset of Foxglove's well-known schema; the original data is copied."""

from __future__ import annotations

import io
import json

import jsonschema
import pytest
from mcap.reader import make_reader

from helpers import REPO, examples_recording, socnav
from services.tools.export_cmd import FOXGLOVE_TOPICS, export_foxglove
from shared import foxglove
from shared.examples import example_messages

GOLDEN = REPO / "recordings" / "crowd-3.mcap"


def _read(data: bytes):
    return list(make_reader(io.BytesIO(data), validate_crcs=True).iter_messages(log_time_order=True))


def _export(source: bytes) -> bytes:
    target = io.BytesIO()
    export_foxglove(io.BytesIO(source), target)
    return target.getvalue()


@pytest.mark.parametrize("source", ["golden", "examples"])
def test_every_foxglove_message_validates_against_its_registered_schema(source):
    original = GOLDEN.read_bytes() if source == "golden" else examples_recording()
    exported = _read(_export(original))
    seen = set()
    validators = {}
    for schema, channel, message in exported:
        if channel.message_encoding != "json":
            continue
        assert schema.encoding == "jsonschema" and schema.name == FOXGLOVE_TOPICS[channel.topic][0]
        if schema.name not in validators:
            registered = json.loads(schema.data)
            assert registered == foxglove.schema(schema.name)
            jsonschema.Draft202012Validator.check_schema(registered)
            validators[schema.name] = jsonschema.Draft202012Validator(registered)
        validators[schema.name].validate(json.loads(message.data))
        seen.add(channel.topic)
    expected = set(FOXGLOVE_TOPICS) if source == "examples" else set(FOXGLOVE_TOPICS) - {"/foxglove/path",
                                                                                          "/foxglove/scene/path"}
    assert seen == expected
    copied = [(c.topic, m.log_time, m.publish_time, m.data) for _, c, m in exported if c.message_encoding == "msgpack"]
    assert copied == [(c.topic, m.log_time, m.publish_time, m.data) for _, c, m in _read(original)]


def test_scene_content_matches_the_world():
    exported = _read(_export(examples_recording()))
    bodies = {c.topic: json.loads(m.data) for _, c, m in exported if c.message_encoding == "json"}
    peds = bodies["/foxglove/scene/pedestrians"]["entities"]
    assert [e["id"] for e in peds] == ["pedestrian/0", "pedestrian/1"]
    assert peds[0]["cylinders"][0]["pose"]["position"]["x"] == -3.0 and peds[0]["frame_id"] == "world"
    assert len(bodies["/foxglove/scene/room"]["entities"][0]["cubes"]) == 4
    pose = bodies["/foxglove/robot/pose"]
    assert pose["pose"]["position"]["x"] == 0.5 and pose["timestamp"] == {"sec": 0, "nsec": 50_000_000}
    assert len(bodies["/foxglove/path"]["poses"]) == 3


def test_the_schemas_reject_what_foxglove_would_not_read():
    update = foxglove.pedestrians_scene(example_messages()[4][1])
    broken = json.loads(json.dumps(update))
    broken["entities"][0]["cylinders"][0]["color"]["r"] = 2.0
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(broken, foxglove.schema("foxglove.SceneUpdate"))
    del broken["entities"][0]["timestamp"]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(broken, foxglove.schema("foxglove.SceneUpdate"))


def test_export_command(tmp_path):
    out = tmp_path / "out.mcap"
    done = socnav("export", "--foxglove", str(GOLDEN), str(out), timeout=120)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["foxglove"] > 0 and report["undecodable"] == 0 and out.stat().st_size > GOLDEN.stat().st_size
    bad = socnav("export", "--foxglove", str(tmp_path / "none.mcap"), str(out), timeout=120)
    assert bad.returncode == 2 and "none.mcap" in bad.stderr


def test_demos_command(tmp_path):
    out = tmp_path / "demos.npz"
    done = socnav("demos-from-recordings", *[str(p) for p in sorted((REPO / "recordings").glob("*.mcap"))],
                  "--out", str(out), timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1])["episodes"] == 2  # the two successful goldens
