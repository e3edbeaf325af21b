"""Scenario files: load, validate and generate (the JSON contract of ARCHITECTURE.md).

A file holds one scenario or a suite ``{"scenarios": [...]}``. Unknown fields and bad values are
errors that name the file and the field path (``suite.json: scenarios[2].obstacles[0].radius:
...``). Missing optional fields take the defaults below.

Families (seeded generators):

- ``paper``: the paper's data collection: start x ~ U[-3, 3] at y = 0, goal x ~ U[-3, 3] at
  y = 13, one static obstacle with y ~ U[2, 10] and x ~ N(line, 1), where *line* is the
  start-goal line's x at that y (the midpoint of start and goal x for an obstacle half way).
- ``multi``: the same start/goal, 1-3 obstacles near the line, each moving with probability 0.5
  (speed U[0.2, 0.5] m/s, bouncing off the walls).
- ``multi-static``: 2-3 static obstacles near the line.
- ``crowd``: the paper start/goal, no obstacle, 3-8 pedestrians crossing the room (side to side)
  or walking against the robot; SFM pedestrians that see the robot. ``crowd-blind``: the same
  scenes with pedestrians that do not see it.
- ``circle-crossing`` (CrowdNav's, Chen et al. 2019): open space, the robot from (0, -4) to
  (0, 4); each human starts on the circle of radius 4 m (plus up to 0.5 m of noise per axis) and
  walks to the opposite point at 1 m/s; ORCA humans that do not see the robot. Default 5 humans.
- ``square-crossing``: the same, humans from a random point on one side of a 10 m square to a
  random point on the other side.

The crowd families take options (``humans``: how many; ``visible``: whether the pedestrians see
the robot; ``model``: ``sfm`` or ``orca``); a family's defaults apply where none is given.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path as FilePath
from typing import Annotated, Any, Callable, Iterable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from shared.errors import ScenarioError
from shared.planning import ROBOT_RADIUS

DEFAULT_PEDESTRIAN_RADIUS = 0.3
DEFAULT_PEDESTRIAN_SPEED = 1.2
DEFAULT_TIME_LIMIT = 40.0
PEDESTRIAN_MODELS = ("sfm", "orca")
"""How generated pedestrians move: the Social Force Model or ORCA (optimal reciprocal collision avoidance)."""
REPLAY = "replay"
"""The pedestrian model of recorded people: each follows its ``track`` and reacts to nothing."""
GOAL_TOLERANCE = 0.2
MAX_SCENARIOS = 100_000
MAX_ITEMS = 64
MAX_PEDESTRIANS = 256
"""A scene of real people can hold more than MAX_ITEMS; the pedestrians message holds this many."""
MAX_TRACK = 8192
"""Samples of one replayed pedestrian's track."""

_CONFIG = ConfigDict(strict=True, extra="forbid", frozen=True, allow_inf_nan=False)

Coord = Annotated[float, Field(ge=-1000.0, le=1000.0)]
Vec2 = tuple[Coord, Coord]


class RoomSpec(BaseModel):
    """Axis-aligned rectangular room; its four sides are walls."""

    model_config = _CONFIG
    x_min: Coord = -4.0
    x_max: Coord = 4.0
    y_min: Coord = -1.0
    y_max: Coord = 14.0

    @model_validator(mode="after")
    def _ordered(self) -> "RoomSpec":
        if self.x_max - self.x_min < 1.0:
            raise _field_error("x_max", "must exceed x_min by at least 1 m")
        if self.y_max - self.y_min < 1.0:
            raise _field_error("y_max", "must exceed y_min by at least 1 m")
        return self

    def contains(self, point: tuple[float, float], margin: float = 0.0) -> bool:
        x, y = point
        return (self.x_min + margin <= x <= self.x_max - margin
                and self.y_min + margin <= y <= self.y_max - margin)

    def bounds(self) -> tuple[float, float, float, float]:
        """x_min, x_max, y_min, y_max: the layout of ``WorldView.room``."""
        return (self.x_min, self.x_max, self.y_min, self.y_max)


DEFAULT_ROOM = RoomSpec().bounds()
"""The default room's bounds (x_min, x_max, y_min, y_max), for data and views that carry none."""


class RobotSpec(BaseModel):
    model_config = _CONFIG
    start: Vec2
    goal: Vec2
    start_theta: Annotated[float, Field(ge=-math.pi, le=math.pi)] = 0.0


class ObstacleSpec(BaseModel):
    """A circle; a non-zero velocity (m/s) makes it move and bounce off the walls."""

    model_config = _CONFIG
    center: Vec2
    radius: Annotated[float, Field(gt=0.0, le=5.0)]
    velocity: tuple[Annotated[float, Field(ge=-3.0, le=3.0)], Annotated[float, Field(ge=-3.0, le=3.0)]] = (0.0, 0.0)

    @property
    def moving(self) -> bool:
        return self.velocity != (0.0, 0.0)


class PedestrianSpec(BaseModel):
    """A pedestrian walking start -> waypoints -> goal by the scenario's pedestrian model.

    ``sees_robot`` false makes the robot invisible to this pedestrian: it avoids the others and
    the obstacles but not the robot (CrowdNav's invisible setting). ``track`` (the ``replay``
    model's, and only its): samples (t, x, y), t in s from the episode's start and strictly
    increasing; the pedestrian is in the scene from the first sample's time to the last one's,
    ``start`` and ``goal`` are the track's ends.
    """

    model_config = _CONFIG
    start: Vec2
    goal: Vec2
    speed: Annotated[float, Field(gt=0.0, le=3.0)] = DEFAULT_PEDESTRIAN_SPEED
    radius: Annotated[float, Field(gt=0.0, le=1.0)] = DEFAULT_PEDESTRIAN_RADIUS
    waypoints: list[Vec2] = Field(default_factory=list, max_length=MAX_ITEMS)
    loop: bool = False
    sees_robot: bool = True
    track: list[tuple[Annotated[float, Field(ge=-3600.0, le=3600.0)], Coord, Coord]] = Field(
        default_factory=list, max_length=MAX_TRACK)


class Scenario(BaseModel):
    """One episode's world: room, robot start and goal, obstacles, pedestrians, limits."""

    model_config = _CONFIG
    name: Annotated[str, Field(min_length=1, max_length=128)]
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = 0
    time_limit: Annotated[float, Field(gt=0.0, le=3600.0)] = DEFAULT_TIME_LIMIT
    room: RoomSpec = RoomSpec()
    robot: RobotSpec
    obstacles: list[ObstacleSpec] = Field(default_factory=list, max_length=MAX_ITEMS)
    pedestrians: list[PedestrianSpec] = Field(default_factory=list, max_length=MAX_PEDESTRIANS)
    pedestrian_model: Literal["sfm", "orca", "replay"] = "sfm"
    reference: list[tuple[Annotated[float, Field(ge=-3600.0, le=3600.0)], Coord, Coord]] = Field(
        default_factory=list, max_length=MAX_TRACK)
    """Samples (t, x, y) of the person whose place the robot takes (``socnav scenarios
    from-dataset``): what the episode's ``displacement_*`` and ``human_*`` metrics compare with."""

    @model_validator(mode="after")
    def _geometry(self) -> "Scenario":
        room = self.room
        for label, point in (("robot.start", self.robot.start), ("robot.goal", self.robot.goal)):
            if not room.contains(point, ROBOT_RADIUS):
                raise _field_error(label, f"{list(point)} is not inside the room (robot radius {ROBOT_RADIUS} m)")
        if _dist(self.robot.start, self.robot.goal) <= GOAL_TOLERANCE:
            raise _field_error("robot.goal", "is within the goal tolerance of the start")
        for i, obstacle in enumerate(self.obstacles):
            if not room.contains(obstacle.center, obstacle.radius):
                raise _field_error(f"obstacles[{i}].center", f"{list(obstacle.center)} puts the obstacle outside the room")
            if _dist(obstacle.center, self.robot.start) < obstacle.radius + ROBOT_RADIUS:
                raise _field_error(f"obstacles[{i}].center", "overlaps the robot's start")
            if not obstacle.moving and _dist(obstacle.center, self.robot.goal) < obstacle.radius + ROBOT_RADIUS:
                raise _field_error(f"obstacles[{i}].center", "overlaps the robot's goal")
        for j in range(1, len(self.reference)):
            if not self.reference[j][0] > self.reference[j - 1][0]:
                raise _field_error(f"reference[{j}]",
                                   f"t {self.reference[j][0]} does not follow {self.reference[j - 1][0]}")
        if self.pedestrian_model != REPLAY and len(self.pedestrians) > MAX_ITEMS:
            raise _field_error("pedestrians", f"{len(self.pedestrians)} pedestrians: at most {MAX_ITEMS} "
                                              f"walk by {self.pedestrian_model} (more only replayed)")
        for i, pedestrian in enumerate(self.pedestrians):
            if self.pedestrian_model == REPLAY:
                _check_track(i, pedestrian, room, self.robot.start)
                continue
            if pedestrian.track:
                raise _field_error(f"pedestrians[{i}].track", f"only replayed pedestrians have a track "
                                                              f"(pedestrian_model is {self.pedestrian_model!r})")
            points = [("start", pedestrian.start), ("goal", pedestrian.goal)]
            points += [(f"waypoints[{j}]", w) for j, w in enumerate(pedestrian.waypoints)]
            for label, point in points:
                if not room.contains(point, pedestrian.radius):
                    raise _field_error(f"pedestrians[{i}].{label}", f"{list(point)} is not inside the room")
            if _dist(pedestrian.start, self.robot.start) < pedestrian.radius + ROBOT_RADIUS:
                raise _field_error(f"pedestrians[{i}].start", "overlaps the robot's start")
        return self


def _check_track(i: int, pedestrian: PedestrianSpec, room: RoomSpec, robot_start: Vec2) -> None:
    """A replayed pedestrian's track: two samples or more, in time order, inside the room, its
    ends the pedestrian's start and goal, and clear of the robot's start if there at time 0."""
    track = pedestrian.track
    if len(track) < 2:
        raise _field_error(f"pedestrians[{i}].track", "a replayed pedestrian needs two samples (t, x, y) or more")
    for j in range(1, len(track)):
        if not track[j][0] > track[j - 1][0]:
            raise _field_error(f"pedestrians[{i}].track[{j}]", f"t {track[j][0]} does not follow {track[j - 1][0]}")
    for j, (_, x, y) in enumerate(track):
        if not room.contains((x, y)):
            raise _field_error(f"pedestrians[{i}].track[{j}]", f"{[x, y]} is not inside the room")
    for label, point, sample in (("start", pedestrian.start, track[0]), ("goal", pedestrian.goal, track[-1])):
        if _dist(point, sample[1:]) > 1e-6:
            raise _field_error(f"pedestrians[{i}].{label}", f"{list(point)} is not the track's "
                                                           f"{'first' if label == 'start' else 'last'} point")
    if track[0][0] <= 0.0 <= track[-1][0]:
        times, xs, ys = zip(*track)
        at = (float(np.interp(0.0, times, xs)), float(np.interp(0.0, times, ys)))
        if _dist(at, robot_start) < pedestrian.radius + ROBOT_RADIUS:
            raise _field_error(f"pedestrians[{i}].track", "overlaps the robot's start at time 0")


def initial_pedestrian_states(scenario: Scenario) -> np.ndarray:
    """(M, 5) x, y, radius, vx, vy at time 0 before any crowd model has stepped: everyone standing
    at its start; a replayed pedestrian at its track's point at time 0, or at its first one with
    radius 0 (not in the scene) if it comes later or has left (what the sim shows until the crowd
    speaks)."""
    rows = np.array([(p.start[0], p.start[1], p.radius, 0.0, 0.0) for p in scenario.pedestrians],
                    dtype=float).reshape(-1, 5)
    if scenario.pedestrian_model == REPLAY:
        for j, p in enumerate(scenario.pedestrians):
            times, xs, ys = (np.array(column) for column in zip(*p.track))
            if times[0] <= 0.0 <= times[-1]:
                rows[j, :2] = (np.interp(0.0, times, xs), np.interp(0.0, times, ys))
            else:
                rows[j, 2] = 0.0
    return rows


class Suite(BaseModel):
    model_config = _CONFIG
    scenarios: list[Scenario] = Field(min_length=1, max_length=MAX_SCENARIOS)

    @model_validator(mode="after")
    def _unique_names(self) -> "Suite":
        seen: dict[str, int] = {}
        for i, scenario in enumerate(self.scenarios):
            if scenario.name in seen:
                raise _field_error(f"scenarios[{i}].name", f"{scenario.name!r} repeats scenarios[{seen[scenario.name]}]")
            seen[scenario.name] = i
        return self


class _FieldError(ScenarioError):
    """Raised inside validators to name a field path relative to the model."""

    def __init__(self, path: str, reason: str):
        self.path, self.reason = path, reason
        super().__init__(f"{path}: {reason}")


def _field_error(path: str, reason: str) -> _FieldError:
    return _FieldError(path, reason)


def _dist(a: Iterable[float], b: Iterable[float]) -> float:
    (ax, ay), (bx, by) = a, b
    return math.hypot(ax - bx, ay - by)


def _format_loc(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def _explain(exc: ValidationError) -> str:
    """The first error as ``path: reason``, using the path a model validator named if any."""
    error = exc.errors(include_url=False)[0]
    loc = _format_loc(tuple(error["loc"]))
    ctx_error = (error.get("ctx") or {}).get("error")
    if isinstance(ctx_error, _FieldError):
        path = f"{loc}.{ctx_error.path}" if loc else ctx_error.path
        return f"{path}: {ctx_error.reason}"
    reasons = {"missing": "missing field", "extra_forbidden": "unknown field"}
    reason = reasons.get(error["type"], error["msg"].removeprefix("Value error, "))
    return f"{loc or '(top level)'}: {reason}"


def parse(data: Any, source: str = "<data>") -> list[Scenario]:
    """Validate parsed JSON (one scenario or a suite) into scenarios; errors name source and field."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: expected a JSON object (a scenario or {{\"scenarios\": [...]}})")
    try:
        text = json.dumps(data)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{source}: not JSON data ({exc})") from None
    try:
        if "scenarios" in data:
            return list(Suite.model_validate_json(text).scenarios)
        return [Scenario.model_validate_json(text)]
    except ValidationError as exc:
        raise ScenarioError(f"{source}: {_explain(exc)}") from None


def load(path: str | FilePath) -> list[Scenario]:
    """Read and validate a scenario or suite file."""
    path = FilePath(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{path}: not UTF-8 text") from None
    try:
        data = json.loads(text, parse_constant=_reject_constant)
    except (json.JSONDecodeError, ValueError) as exc:
        raise ScenarioError(f"{path}: invalid JSON ({exc})") from None
    return parse(data, str(path))


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not allowed")


_OMITTED_AT_DEFAULT = {"pedestrian_model": "sfm", "reference": []}
_PEDESTRIAN_OMITTED_AT_DEFAULT = {"sees_robot": True, "track": []}


def scenario_dict(scenario: Scenario) -> dict:
    """One scenario as JSON data. Fields added after the first files (``pedestrian_model``,
    ``reference``, ``sees_robot``, ``track``) are left out at their defaults, so older files and
    goldens keep their bytes."""
    data = scenario.model_dump(mode="json")
    for key, default in _OMITTED_AT_DEFAULT.items():
        if data.get(key) == default:
            del data[key]
    for pedestrian in data["pedestrians"]:
        for key, default in _PEDESTRIAN_OMITTED_AT_DEFAULT.items():
            if pedestrian.get(key) == default:
                del pedestrian[key]
    return data


def to_json(scenarios: list[Scenario]) -> str:
    """A suite as stable, human-readable JSON (same scenarios -> same bytes)."""
    suite = {"scenarios": [scenario_dict(s) for s in scenarios]}
    return json.dumps(suite, indent=1) + "\n"


def save(scenarios: list[Scenario], path: str | FilePath) -> None:
    path = FilePath(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(to_json(scenarios), encoding="utf-8")
    tmp.replace(path)


# ---------------------------------------------------------------------------------------------
# Generators


def _r(value: float) -> float:
    """Round to the millimetre so files are readable and exact."""
    return round(float(value), 3)


def _paper_start_goal(rng: np.random.Generator) -> tuple[tuple[float, float], tuple[float, float]]:
    return (_r(rng.uniform(-3.0, 3.0)), 0.0), (_r(rng.uniform(-3.0, 3.0)), 13.0)


def _line_x(start: tuple[float, float], goal: tuple[float, float], y: float) -> float:
    (sx, sy), (gx, gy) = start, goal
    return sx + (gx - sx) * (y - sy) / (gy - sy)


def _obstacle_near_line(rng: np.random.Generator, room: RoomSpec, start, goal, radius: float):
    y = rng.uniform(2.0, 10.0)
    x = rng.normal(_line_x(start, goal, y), 1.0)
    x = float(np.clip(x, room.x_min + radius + 0.05, room.x_max - radius - 0.05))
    return (_r(x), _r(y))


def _place_obstacles(rng: np.random.Generator, room: RoomSpec, start, goal, count: int,
                     moving_probability: float) -> list[dict]:
    obstacles: list[dict] = []
    for _ in range(1000):
        if len(obstacles) == count:
            break
        radius = _r(rng.uniform(0.3, 0.5))
        center = _obstacle_near_line(rng, room, start, goal, radius)
        if any(_dist(center, o["center"]) < radius + o["radius"] + 0.6 for o in obstacles):
            continue
        obstacle = {"center": center, "radius": radius}
        if rng.uniform() < moving_probability:
            speed, heading = rng.uniform(0.2, 0.5), rng.uniform(-math.pi, math.pi)
            obstacle["velocity"] = (_r(speed * math.cos(heading)), _r(speed * math.sin(heading)))
        obstacles.append(obstacle)
    return obstacles


def _paper(rng: np.random.Generator, room: RoomSpec) -> dict:
    start, goal = _paper_start_goal(rng)
    return {"robot": {"start": start, "goal": goal},
            "obstacles": _place_obstacles(rng, room, start, goal, 1, 0.0)}


def _multi(rng: np.random.Generator, room: RoomSpec) -> dict:
    start, goal = _paper_start_goal(rng)
    count = int(rng.integers(1, 4))
    return {"robot": {"start": start, "goal": goal},
            "obstacles": _place_obstacles(rng, room, start, goal, count, 0.5)}


def _multi_static(rng: np.random.Generator, room: RoomSpec) -> dict:
    start, goal = _paper_start_goal(rng)
    count = int(rng.integers(2, 4))
    return {"robot": {"start": start, "goal": goal},
            "obstacles": _place_obstacles(rng, room, start, goal, count, 0.0)}


@dataclass(frozen=True)
class FamilyOptions:
    """Options of the crowd families; None takes the family's default."""

    humans: int | None = None
    visible: bool | None = None
    model: str | None = None

    def resolve(self, humans: int, visible: bool, model: str) -> "FamilyOptions":
        return FamilyOptions(humans if self.humans is None else self.humans,
                             visible if self.visible is None else self.visible,
                             model if self.model is None else self.model)


def _crowd(rng: np.random.Generator, room: RoomSpec, options: FamilyOptions = FamilyOptions()) -> dict:
    start, goal = _paper_start_goal(rng)
    pedestrians: list[dict] = []
    count = int(rng.integers(3, 9))
    if options.humans is not None:
        count = options.humans
    margin = DEFAULT_PEDESTRIAN_RADIUS + 0.2
    for _ in range(1000):
        if len(pedestrians) == count:
            break
        speed = _r(np.clip(rng.normal(1.2, 0.15), 0.8, 1.6))
        if rng.uniform() < 0.7:
            side = 1.0 if rng.uniform() < 0.5 else -1.0
            y0, y1 = rng.uniform(2.0, 11.0), rng.uniform(2.0, 11.0)
            p_start = (_r(side * (room.x_max - margin)), _r(y0))
            p_goal = (_r(-side * (room.x_max - margin)), _r(y1))
        else:
            p_start = (_r(rng.uniform(-3.0, 3.0)), _r(rng.uniform(10.0, 13.0)))
            p_goal = (_r(rng.uniform(-3.0, 3.0)), _r(rng.uniform(0.0, 1.5)))
        if _dist(p_start, start) < 1.5 or any(_dist(p_start, p["start"]) < 0.8 for p in pedestrians):
            continue
        pedestrians.append({"start": p_start, "goal": p_goal, "speed": speed})
    return _crowd_body({"robot": {"start": start, "goal": goal}, "pedestrians": pedestrians,
                        "time_limit": 60.0}, options.resolve(count, True, "sfm"))


def _crowd_blind(rng: np.random.Generator, room: RoomSpec, options: FamilyOptions = FamilyOptions()) -> dict:
    visible = False if options.visible is None else options.visible
    return _crowd(rng, room, FamilyOptions(options.humans, visible, options.model))


def _crowd_body(body: dict, options: FamilyOptions) -> dict:
    """Apply the visibility and pedestrian model; defaults stay implicit, so files keep their bytes."""
    if not options.visible:
        for pedestrian in body["pedestrians"]:
            pedestrian["sees_robot"] = False
    if options.model != "sfm":
        body["pedestrian_model"] = options.model
    return body


CROSSING_ROOM = {"x_min": -6.0, "x_max": 6.0, "y_min": -6.0, "y_max": 6.0}
"""The open space of the crossing families: walls 2 m beyond the 4 m circle."""
CROSSING_RADIUS = 4.0
CROSSING_HUMAN_SPEED = 1.0
CROSSING_DISCOMFORT = 0.2
"""m: spawn spacing beyond touching, as CrowdNav's ``discomfort_dist``."""
CROSSING_TIME_LIMIT = 25.0
SQUARE_WIDTH = 10.0
CROSSING_DRAWS = 5000
CROSSING_ATTEMPTS = 100
"""Humans are placed by rejection, ``CROSSING_DRAWS`` draws per attempt; an attempt whose early
humans leave no room for the rest starts the scene afresh."""


def _crossing(rng: np.random.Generator, options: FamilyOptions, draw: Callable) -> dict:
    """Robot (0, -4) -> (0, 4) and humans whose starts and goals keep clear of every agent's."""
    options = options.resolve(5, False, "orca")
    start, goal = (0.0, -CROSSING_RADIUS), (0.0, CROSSING_RADIUS)
    radius = DEFAULT_PEDESTRIAN_RADIUS
    for _ in range(CROSSING_ATTEMPTS):
        taken = [(start, ROBOT_RADIUS), (goal, ROBOT_RADIUS)]
        pedestrians: list[dict] = []
        for _ in range(CROSSING_DRAWS):
            if len(pedestrians) == options.humans:
                break
            p_start, p_goal = draw(rng)
            if any(_dist(p, q) < radius + r + CROSSING_DISCOMFORT for q, r in taken for p in (p_start, p_goal)):
                continue
            taken += [(p_start, radius), (p_goal, radius)]
            pedestrians.append({"start": p_start, "goal": p_goal, "speed": CROSSING_HUMAN_SPEED, "radius": radius})
        if len(pedestrians) == options.humans:
            break
    else:
        raise ScenarioError(f"--humans: cannot place {options.humans} humans apart in this family's space")
    body = {"room": dict(CROSSING_ROOM), "robot": {"start": start, "goal": goal, "start_theta": _r(math.pi / 2)},
            "pedestrians": pedestrians, "time_limit": CROSSING_TIME_LIMIT}
    return _crowd_body(body, options)


def _circle_point(rng: np.random.Generator) -> tuple[tuple[float, float], tuple[float, float]]:
    angle = rng.uniform(0.0, 2.0 * math.pi)
    noise = rng.uniform(-0.5, 0.5, size=2) * CROSSING_HUMAN_SPEED
    x, y = CROSSING_RADIUS * math.cos(angle) + noise[0], CROSSING_RADIUS * math.sin(angle) + noise[1]
    return (_r(x), _r(y)), (_r(-x), _r(-y))


def _square_point(rng: np.random.Generator) -> tuple[tuple[float, float], tuple[float, float]]:
    width = SQUARE_WIDTH
    sign = -1.0 if rng.uniform() > 0.5 else 1.0
    p_start = (_r(rng.uniform() * width * 0.5 * sign), _r((rng.uniform() - 0.5) * width))
    p_goal = (_r(rng.uniform() * width * 0.5 * -sign), _r((rng.uniform() - 0.5) * width))
    return p_start, p_goal


def _circle_crossing(rng: np.random.Generator, room: RoomSpec, options: FamilyOptions = FamilyOptions()) -> dict:
    return _crossing(rng, options, _circle_point)


def _square_crossing(rng: np.random.Generator, room: RoomSpec, options: FamilyOptions = FamilyOptions()) -> dict:
    return _crossing(rng, options, _square_point)


FAMILIES: dict[str, Callable[..., dict]] = {
    "paper": _paper,
    "multi": _multi,
    "multi-static": _multi_static,
    "crowd": _crowd,
    "crowd-blind": _crowd_blind,
    "circle-crossing": _circle_crossing,
    "square-crossing": _square_crossing,
}
CROWD_FAMILIES = ("crowd", "crowd-blind", "circle-crossing", "square-crossing")
"""The families with pedestrians, which take :class:`FamilyOptions`."""


def generate(family: str, count: int, seed: int, options: FamilyOptions | None = None) -> list[Scenario]:
    """``count`` scenarios of a family; the same (family, count, seed, options) gives the same list."""
    if family not in FAMILIES:
        raise ScenarioError(f"--family: unknown family {family!r} (known: {', '.join(FAMILIES)})")
    options = options or FamilyOptions()
    if options != FamilyOptions() and family not in CROWD_FAMILIES:
        given = [f"--{name}" for name in ("humans", "visible", "model") if getattr(options, name) is not None]
        raise ScenarioError(f"{given[0]}: family {family!r} has no pedestrians "
                            f"(crowd families: {', '.join(CROWD_FAMILIES)})")
    if options.humans is not None and not 1 <= options.humans <= MAX_ITEMS:
        raise ScenarioError(f"--humans: must be between 1 and {MAX_ITEMS}, got {options.humans}")
    if options.model is not None and options.model not in PEDESTRIAN_MODELS:
        raise ScenarioError(f"--model: unknown pedestrian model {options.model!r} "
                            f"(known: {', '.join(PEDESTRIAN_MODELS)})")
    if not 1 <= count <= MAX_SCENARIOS:
        raise ScenarioError(f"--count: must be between 1 and {MAX_SCENARIOS}, got {count}")
    if not 0 <= seed < 2**63:
        raise ScenarioError(f"--seed: must be a non-negative 63-bit integer, got {seed}")
    room = RoomSpec()
    root = np.random.SeedSequence(seed)
    scenarios = []
    for index, child in enumerate(root.spawn(count)):
        rng = np.random.default_rng(child)
        body = FAMILIES[family](rng, room, options) if family in CROWD_FAMILIES else FAMILIES[family](rng, room)
        body.setdefault("time_limit", DEFAULT_TIME_LIMIT)
        scenario = {"name": f"{family}-{seed}-{index:05d}",
                    "seed": int(child.generate_state(2, np.uint32).view(np.uint64)[0] >> np.uint64(1)),
                    **body}
        scenarios.append(scenario)
    return parse({"scenarios": scenarios}, f"generated {family}")
