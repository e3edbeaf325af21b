"""Scenario files: validation names the bad field and file; generators are seeded."""

from __future__ import annotations

import json
import math

import pytest

from helpers import socnav
from shared import scenarios
from shared.errors import ScenarioError

BASE = {"name": "one", "robot": {"start": [0.5, 0.0], "goal": [-1.2, 13.0]}}


def _with(**changes) -> dict:
    return json.loads(json.dumps({**BASE, **changes}))


def test_design_example_loads_with_defaults(tmp_path):
    example = {
        "name": "one-obstacle-17", "seed": 17, "time_limit": 40.0,
        "room": {"x_min": -4.0, "x_max": 4.0, "y_min": -1.0, "y_max": 14.0},
        "robot": {"start": [0.5, 0.0], "goal": [-1.2, 13.0]},
        "obstacles": [{"center": [0.0, 6.0], "radius": 0.4},
                      {"center": [2.0, 4.0], "radius": 0.3, "velocity": [-0.4, 0.0]}],
        "pedestrians": [{"start": [-3.0, 9.0], "goal": [3.0, 9.0], "speed": 1.2}],
    }
    path = tmp_path / "one.json"
    path.write_text(json.dumps(example))
    (scenario,) = scenarios.load(path)
    assert scenario.obstacles[1].moving and not scenario.obstacles[0].moving
    assert scenario.pedestrians[0].radius == scenarios.DEFAULT_PEDESTRIAN_RADIUS
    assert scenario.pedestrians[0].waypoints == [] and scenario.pedestrians[0].loop is False
    minimal = scenarios.parse(BASE)[0]
    assert minimal.time_limit == 40.0 and minimal.room.x_min == -4.0 and minimal.obstacles == []


@pytest.mark.parametrize("data, field", [
    (_with(colour="red"), "colour"),
    (_with(obstacles=[{"center": [0, 6], "radius": 0.4, "mass": 3}]), "obstacles[0].mass"),
    (_with(obstacles=[{"center": [0, 6], "radius": -0.4}]), "obstacles[0].radius"),
    (_with(obstacles=[{"center": [0, 6], "radius": 0.4, "velocity": [9.0, 0]}]), "obstacles[0].velocity[0]"),
    (_with(obstacles=[{"center": [3.9, 6], "radius": 0.4}]), "obstacles[0].center"),
    (_with(time_limit=-1), "time_limit"),
    (_with(time_limit="40"), "time_limit"),
    (_with(robot={"start": [0.5, 0.0], "goal": [9.0, 13.0]}), "robot.goal"),
    (_with(robot={"start": [0.5, 0.0]}), "robot.goal"),
    (_with(pedestrians=[{"start": [-3, 9], "goal": [3, 9], "speed": 0}]), "pedestrians[0].speed"),
    (_with(pedestrians=[{"start": [-3, 9], "goal": [3, 20]}]), "pedestrians[0].goal"),
    (_with(room={"x_min": 0.0, "x_max": 0.5}), "room.x_max"),
    ({"scenarios": [BASE, BASE]}, "scenarios[1].name"),
    ({"scenarios": [BASE, _with(name="two", seed=-3)]}, "scenarios[1].seed"),
])
def test_bad_field_is_refused_by_name(data, field, tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ScenarioError) as info:
        scenarios.load(path)
    assert str(info.value).startswith(f"{path}: {field}:"), str(info.value)


@pytest.mark.parametrize("text, reason", [("{", "invalid JSON"), ("[]", "expected a JSON object"),
                                          ('{"name": "a", "seed": NaN}', "invalid JSON")])
def test_malformed_files_are_refused(text, reason, tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=reason):
        scenarios.load(path)
    with pytest.raises(ScenarioError, match="cannot read"):
        scenarios.load(tmp_path / "missing.json")


@pytest.mark.parametrize("family", sorted(scenarios.FAMILIES))
def test_families_are_seeded_and_valid(family):
    first = scenarios.to_json(scenarios.generate(family, 40, 11))
    assert first == scenarios.to_json(scenarios.generate(family, 40, 11))
    assert first != scenarios.to_json(scenarios.generate(family, 40, 12))
    assert len(scenarios.parse(json.loads(first))) == 40


def test_family_shapes():
    for s in scenarios.generate("paper", 100, 1):
        assert s.robot.start[1] == 0.0 and s.robot.goal[1] == 13.0
        assert -3 <= s.robot.start[0] <= 3 and -3 <= s.robot.goal[0] <= 3
        assert len(s.obstacles) == 1 and not s.obstacles[0].moving
        assert 2.0 <= s.obstacles[0].center[1] <= 10.0
    multi = scenarios.generate("multi", 200, 1)
    assert {len(s.obstacles) for s in multi} == {1, 2, 3}
    assert any(o.moving for s in multi for o in s.obstacles)
    assert all(len(s.obstacles) >= 2 and not any(o.moving for o in s.obstacles)
               for s in scenarios.generate("multi-static", 100, 1))
    assert all(3 <= len(s.pedestrians) <= 8 for s in scenarios.generate("crowd", 100, 1))


def test_crossing_families_follow_crowdnav():
    circle = scenarios.generate("circle-crossing", 100, 1)
    for s in circle:
        assert (s.robot.start, s.robot.goal, s.pedestrian_model) == ((0.0, -4.0), (0.0, 4.0), "orca")
        assert len(s.pedestrians) == 5 and s.time_limit == 25.0
        for p in s.pedestrians:
            assert 3.2 <= math.hypot(*p.start) <= 4.8 and p.goal == (-p.start[0], -p.start[1])
            assert (p.speed, p.radius, p.sees_robot) == (1.0, 0.3, False)
        points = [s.robot.start, s.robot.goal] + [q for p in s.pedestrians for q in (p.start, p.goal)]
        gaps = [math.dist(a, b) for i, a in enumerate(points) for b in points[i + 1:]]
        assert min(gaps) >= 2 * scenarios.ROBOT_RADIUS + scenarios.CROSSING_DISCOMFORT - 1e-3
    square = scenarios.generate("square-crossing", 100, 1)
    for s in square:
        for p in s.pedestrians:
            assert max(abs(v) for v in p.start + p.goal) <= scenarios.SQUARE_WIDTH / 2
            assert p.start[0] * p.goal[0] <= 0.0
    dense = scenarios.generate("circle-crossing", 20, 2, scenarios.FamilyOptions(humans=20, visible=True))
    assert all(len(s.pedestrians) == 20 and all(p.sees_robot for p in s.pedestrians) for s in dense)


def test_blind_crowd_is_the_crowd_unseeing():
    seen, blind = scenarios.generate("crowd", 30, 4), scenarios.generate("crowd-blind", 30, 4)
    for a, b in zip(seen, blind):
        assert [p.start for p in a.pedestrians] == [p.start for p in b.pedestrians]
        assert all(p.sees_robot for p in a.pedestrians) and not any(p.sees_robot for p in b.pedestrians)
    orca = scenarios.generate("crowd", 5, 4, scenarios.FamilyOptions(model="orca", humans=8))
    assert all(s.pedestrian_model == "orca" and len(s.pedestrians) == 8 for s in orca)


def test_new_fields_stay_out_of_files_at_their_defaults():
    text = scenarios.to_json(scenarios.generate("crowd", 3, 1))
    assert "sees_robot" not in text and "pedestrian_model" not in text
    blind = scenarios.to_json(scenarios.generate("circle-crossing", 3, 1))
    assert '"sees_robot": false' in blind and '"pedestrian_model": "orca"' in blind
    assert scenarios.to_json(scenarios.parse(json.loads(blind))) == blind


def test_generate_bad_arguments():
    with pytest.raises(ScenarioError, match="--humans: family 'paper' has no pedestrians"):
        scenarios.generate("paper", 3, 1, scenarios.FamilyOptions(humans=3))
    with pytest.raises(ScenarioError, match="--humans: must be between"):
        scenarios.generate("crowd", 3, 1, scenarios.FamilyOptions(humans=0))
    with pytest.raises(ScenarioError, match="--model: unknown pedestrian model"):
        scenarios.generate("crowd", 3, 1, scenarios.FamilyOptions(model="boids"))
    with pytest.raises(ScenarioError, match="pedestrian_model"):
        scenarios.parse(_with(pedestrian_model="boids"))
    with pytest.raises(ScenarioError, match="--family"):
        scenarios.generate("zoo", 3, 1)
    with pytest.raises(ScenarioError, match="--count"):
        scenarios.generate("paper", 0, 1)


def test_cli_generate_is_identical_for_a_seed_and_validates(tmp_path):
    a, b, c = (tmp_path / n for n in ("a.json", "b.json", "c.json"))
    for out, seed in ((a, "5"), (b, "5"), (c, "6")):
        result = socnav("scenarios", "generate", "--family", "crowd", "--count", "25", "--seed", seed,
                        "--out", str(out))
        assert result.returncode == 0, result.stderr
    assert a.read_bytes() == b.read_bytes() != c.read_bytes()
    result = socnav("scenarios", "validate", str(a))
    assert result.returncode == 0 and "25 scenarios" in result.stdout


def test_cli_validate_names_the_bad_field(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"scenarios": [BASE, _with(name="two", obstacles=[
        {"center": [0, 6], "radius": 0.4, "colour": 1}])]}))
    result = socnav("scenarios", "validate", str(path))
    assert result.returncode != 0
    assert f"{path}: scenarios[1].obstacles[0].colour: unknown field" in result.stderr


def test_save_then_load_round_trips(tmp_path):
    suite = scenarios.generate("multi", 10, 3)
    scenarios.save(suite, tmp_path / "s.json")
    assert scenarios.load(tmp_path / "s.json") == suite
