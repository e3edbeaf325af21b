"""socnav messages -> Foxglove's well-known JSON messages, so a recording can be watched in Foxglove.

The schemas are minimal but correct subsets of Foxglove's (``foxglove.SceneUpdate``,
``foxglove.PoseInFrame``, ``foxglove.PosesInFrame``), stored in ``shared/foxglove_schemas/`` and
registered as ``jsonschema`` with the JSON channels. Everything is drawn in the ``world`` frame
(REP-103, z up, metres); shapes are 2-D footprints extruded to a nominal height. Timestamps are the
messages' sim stamps.
"""

from __future__ import annotations

import json
import math
from functools import cache
from pathlib import Path
from typing import Any

from shared.messages import Goal, Obstacles, Pedestrians, PlannedPath, RobotState
from shared.planning import ROBOT_RADIUS

FRAME = "world"
SCHEMA_DIR = Path(__file__).resolve().parent / "foxglove_schemas"
SCHEMA_NAMES = ("foxglove.SceneUpdate", "foxglove.PoseInFrame", "foxglove.PosesInFrame")

WALL_THICKNESS = 0.05
WALL_HEIGHT = 0.5
OBSTACLE_HEIGHT = 0.6
PEDESTRIAN_HEIGHT = 1.7
ROBOT_HEIGHT = 0.3

GREY = (0.4, 0.4, 0.4, 1.0)
WALL = (0.15, 0.15, 0.15, 1.0)
PEDESTRIAN = (0.95, 0.55, 0.1, 0.8)
ROBOT = (0.1, 0.4, 0.9, 0.9)
GOAL = (0.9, 0.1, 0.1, 0.8)
PATH = (0.1, 0.7, 0.2, 1.0)
PATH_BAND = (0.1, 0.7, 0.2, 0.45)


@cache
def schema(name: str) -> dict[str, Any]:
    """The registered JSON Schema of a Foxglove message type, e.g. ``foxglove.SceneUpdate``."""
    if name not in SCHEMA_NAMES:
        raise KeyError(f"no Foxglove schema {name!r} (known: {', '.join(SCHEMA_NAMES)})")
    return json.loads((SCHEMA_DIR / f"{name.removeprefix('foxglove.')}.json").read_text(encoding="utf-8"))


def schema_bytes(name: str) -> bytes:
    return json.dumps(schema(name), separators=(",", ":")).encode()


def time_of(stamp: float) -> dict[str, int]:
    """Sim time (s) as Foxglove's {sec, nsec}."""
    total = int(round(stamp * 1e9))
    return {"sec": total // 1_000_000_000, "nsec": total % 1_000_000_000}


def color(rgba: tuple[float, float, float, float]) -> dict[str, float]:
    r, g, b, a = rgba
    return {"r": r, "g": g, "b": b, "a": a}


def pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)}}


def _vec(x: float, y: float, z: float) -> dict[str, float]:
    return {"x": x, "y": y, "z": z}


def cylinder(x: float, y: float, radius: float, height: float, rgba) -> dict[str, Any]:
    return {"pose": pose(x, y, height / 2.0), "size": _vec(2 * radius, 2 * radius, height),
            "bottom_scale": 1.0, "top_scale": 1.0, "color": color(rgba)}


def cube(x: float, y: float, sx: float, sy: float, sz: float, rgba) -> dict[str, Any]:
    return {"pose": pose(x, y, sz / 2.0), "size": _vec(sx, sy, sz), "color": color(rgba)}


def arrow(x: float, y: float, z: float, yaw: float, length: float, rgba) -> dict[str, Any]:
    head = min(0.15, 0.4 * length)
    return {"pose": pose(x, y, z, yaw), "shaft_length": max(length - head, 1e-3), "shaft_diameter": 0.04,
            "head_length": head, "head_diameter": 0.1, "color": color(rgba)}


def line_strip(points: list[tuple[float, float]], rgba, z: float = 0.02, thickness: float = 0.05) -> dict[str, Any]:
    return {"type": 0, "pose": pose(0.0, 0.0), "thickness": thickness, "scale_invariant": False,
            "points": [_vec(x, y, z) for x, y in points], "color": color(rgba), "colors": [], "indices": []}


def text(x: float, y: float, z: float, value: str) -> dict[str, Any]:
    return {"pose": pose(x, y, z), "billboard": True, "font_size": 14.0, "scale_invariant": True,
            "color": color((1.0, 1.0, 1.0, 1.0)), "text": value}


def entity(entity_id: str, stamp: float, **primitives: list) -> dict[str, Any]:
    """A SceneEntity in the world frame that lives until replaced (lifetime 0)."""
    body = {"timestamp": time_of(stamp), "frame_id": FRAME, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False, "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        body[kind] = list(primitives.get(kind, []))
    return body


def scene_update(entities: list[dict], stamp: float, replace_all: bool = True) -> dict[str, Any]:
    """A SceneUpdate; ``replace_all`` first deletes the entities of the previous update on the topic."""
    deletions = [{"timestamp": time_of(stamp), "type": 1, "id": ""}] if replace_all else []
    return {"deletions": deletions, "entities": entities}


def room_scene(message: Obstacles) -> dict[str, Any]:
    """The room's four walls as thin boxes."""
    room, t = message.room, WALL_THICKNESS
    cx, cy = (room.x_min + room.x_max) / 2.0, (room.y_min + room.y_max) / 2.0
    width, depth = room.x_max - room.x_min + 2 * t, room.y_max - room.y_min
    walls = [cube(cx, room.y_min - t / 2, width, t, WALL_HEIGHT, WALL),
             cube(cx, room.y_max + t / 2, width, t, WALL_HEIGHT, WALL),
             cube(room.x_min - t / 2, cy, t, depth, WALL_HEIGHT, WALL),
             cube(room.x_max + t / 2, cy, t, depth, WALL_HEIGHT, WALL)]
    return scene_update([entity("room", message.stamp, cubes=walls)], message.stamp, replace_all=False)


def obstacles_scene(message: Obstacles) -> dict[str, Any]:
    """One entity per obstacle: a grey cylinder (and its velocity arrow when it moves)."""
    entities = []
    for o in message.obstacles:
        speed = math.hypot(o.vx, o.vy)
        arrows = [arrow(o.x, o.y, OBSTACLE_HEIGHT, math.atan2(o.vy, o.vx), speed, GREY)] if speed > 0 else []
        entities.append(entity(f"obstacle/{o.id}", message.stamp,
                               cylinders=[cylinder(o.x, o.y, o.radius, OBSTACLE_HEIGHT, GREY)], arrows=arrows))
    return scene_update(entities, message.stamp)


def pedestrians_scene(message: Pedestrians) -> dict[str, Any]:
    """One entity per pedestrian: an orange cylinder, its velocity arrow and its id."""
    entities = []
    for p in message.pedestrians:
        speed = math.hypot(p.vx, p.vy)
        arrows = [arrow(p.x, p.y, 1.0, math.atan2(p.vy, p.vx), speed, PEDESTRIAN)] if speed > 0 else []
        entities.append(entity(f"pedestrian/{p.id}", message.stamp,
                               cylinders=[cylinder(p.x, p.y, p.radius, PEDESTRIAN_HEIGHT, PEDESTRIAN)],
                               arrows=arrows, texts=[text(p.x, p.y, PEDESTRIAN_HEIGHT + 0.2, str(p.id))]))
    return scene_update(entities, message.stamp)


def robot_scene(state: RobotState, goal: Goal | None = None) -> dict[str, Any]:
    """The robot disc with a heading arrow and a velocity arrow, and the goal marker."""
    speed = math.hypot(state.vx, state.vy)
    arrows = [arrow(state.x, state.y, ROBOT_HEIGHT + 0.02, state.theta, 0.35, (1.0, 1.0, 1.0, 1.0))]
    if speed > 0:
        arrows.append(arrow(state.x, state.y, ROBOT_HEIGHT / 2, math.atan2(state.vy, state.vx), speed, ROBOT))
    entities = [entity("robot", state.stamp, cylinders=[cylinder(state.x, state.y, ROBOT_RADIUS, ROBOT_HEIGHT, ROBOT)],
                       arrows=arrows)]
    if goal is not None:
        entities.append(entity("goal", state.stamp, cylinders=[cylinder(goal.x, goal.y, goal.tolerance, 0.02, GOAL)]))
    return scene_update(entities, state.stamp, replace_all=False)


def robot_pose(state: RobotState) -> dict[str, Any]:
    """foxglove.PoseInFrame of the robot."""
    return {"timestamp": time_of(state.stamp), "frame_id": FRAME, "pose": pose(state.x, state.y, 0.0, state.theta)}


def path_poses(message: PlannedPath) -> dict[str, Any]:
    """foxglove.PosesInFrame of a planned path (each pose heading along the path)."""
    points = list(message.points)
    poses = []
    for i, (x, y) in enumerate(points):
        nx, ny = points[min(i + 1, len(points) - 1)]
        px, py = points[max(i - 1, 0)]
        poses.append(pose(x, y, 0.0, math.atan2(ny - py, nx - px) if len(points) > 1 else 0.0))
    return {"timestamp": time_of(message.stamp), "frame_id": FRAME, "poses": poses}


def path_scene(message: PlannedPath) -> dict[str, Any]:
    """The planned path as a line strip, and its 2-sigma band: a thinner strip each side, at each
    point twice the path's sigma across the path (its x and y sigmas projected on the normal)."""
    points = list(message.points)
    lines = [line_strip(points, PATH)]
    if len(points) > 1 and len(message.sigmas) == len(points):
        left, right = [], []
        for i, ((x, y), (sx, sy)) in enumerate(zip(points, message.sigmas)):
            (ax, ay), (bx, by) = points[max(i - 1, 0)], points[min(i + 1, len(points) - 1)]
            length = math.hypot(bx - ax, by - ay) or 1.0
            nx, ny = -(by - ay) / length, (bx - ax) / length
            half = 2.0 * math.hypot(nx * sx, ny * sy)
            left.append((x + half * nx, y + half * ny))
            right.append((x - half * nx, y - half * ny))
        lines += [line_strip(left, PATH_BAND, thickness=0.02), line_strip(right, PATH_BAND, thickness=0.02)]
    return scene_update([entity("path", message.stamp, lines=lines)], message.stamp)
