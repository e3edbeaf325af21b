"""Contract checkers for planner plug-ins: one call tells whether a planner keeps the rules every
socnav planner keeps, as Gymnasium's ``check_env`` does for environments.

``check_local_planner(factory)`` steps fresh planners on typical and extreme-but-valid views
(robot at rest or moving, goal near, reached, far or behind, an obstacle or pedestrian touching the
robot, a crowd, a wall ahead, an empty unbounded world, huge coordinates, a global path) and in
short point-mass closed loops. Rules, each named in the error:

- ``name``: a non-empty string attribute;
- ``output``: ``step`` returns a ``shared.planning.Twist``;
- ``finite``: every component finite;
- ``speed_limit``: |v| <= DEFAULT_MAX_SPEED and |omega| <= DEFAULT_MAX_OMEGA;
- ``deterministic``: two fresh planners given the same views return the same twists;
- ``reset``: after ``reset()`` a used planner returns what a fresh one does;
- ``period``: the control period comes from the views' time stamps: a closed loop stepped at
  4 Hz covers about the distance of one stepped at 20 Hz in the same time (an integrator of a
  fixed 0.05 s period is five times too slow at 4 Hz).

``check_global_planner(factory)`` plans on typical scenes and checks ``name``, ``output`` (points
and sigmas of the same (K, 2) shape, K >= 2), ``finite``, ``sigma`` (>= 0), ``ends`` (first point
within PATH_END_TOLERANCE of start, last of goal), ``inside_room`` and ``deterministic``.

Either checker takes a factory (a callable returning a fresh planner: a class, a registry entry)
or one planner; with one planner "fresh" means that planner after ``reset()`` (local) or again
(global). A broken rule raises :class:`PlannerContractError`. Pure: no services imports.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Iterable

import numpy as np

from shared.errors import SocnavError
from shared.planning import DEFAULT_MAX_OMEGA, DEFAULT_MAX_SPEED, PATH_END_TOLERANCE, ROBOT_RADIUS, Twist, WorldView

ROOM = np.array([-4.0, 4.0, -1.0, 14.0])
TOLERANCE = 1e-9
"""Absolute tolerance (m/s, m) of "the same output" and of the limits."""
PERIOD_HORIZON = 2.0
"""s of closed loop compared at 4 Hz and 20 Hz."""
PERIOD_TOLERANCE = 0.3
"""m: allowed difference of the distance covered in PERIOD_HORIZON at the two rates."""


class PlannerContractError(SocnavError):
    """A planner breaks a rule of its contract; ``rule`` names it, the message says where."""

    def __init__(self, planner: str, rule: str, detail: str):
        self.planner, self.rule, self.detail = planner, rule, detail
        super().__init__(f"planner {planner!r} breaks rule {rule!r}: {detail}")


def view(robot=(0.0, 0.0), goal=(0.0, 12.0), obstacles=(), pedestrians=(), room=ROOM, time: float = 0.0,
         velocity=(0.0, 0.0), theta: float = 0.0, path=None, path_sigma=None) -> WorldView:
    """A WorldView from plain sequences (obstacle and pedestrian rows x, y, radius, vx, vy)."""
    return WorldView(time=float(time), robot=np.array([*robot, theta, *velocity, 0.0], dtype=float),
                     goal=np.array(goal, dtype=float), obstacles=np.array(obstacles, dtype=float).reshape(-1, 5),
                     pedestrians=np.array(pedestrians, dtype=float).reshape(-1, 5),
                     room=np.array(room, dtype=float),
                     path=None if path is None else np.array(path, dtype=float).reshape(-1, 2),
                     path_sigma=None if path_sigma is None else np.array(path_sigma, dtype=float).reshape(-1, 2))


def local_views() -> list[tuple[str, WorldView]]:
    """The single views every local planner must answer within its limits (label, view)."""
    touching = 0.4 + ROBOT_RADIUS
    rng = np.random.default_rng(0)
    crowd = np.column_stack([rng.uniform(-3.0, 3.0, 12), rng.uniform(2.0, 9.0, 12), np.full(12, 0.3),
                             rng.uniform(-1.0, 1.0, 12), rng.uniform(-1.0, 1.0, 12)])
    line = np.column_stack([np.zeros(21), np.linspace(0.0, 12.0, 21)])
    huge = 1.0e6
    return [
        ("at rest, goal far ahead", view(obstacles=[(0.3, 5.0, 0.4, 0.0, 0.0)])),
        ("moving, obstacle ahead", view(robot=(0.0, 3.0), velocity=(0.0, 0.8), obstacles=[(0.0, 5.0, 0.4, 0.0, 0.0)])),
        ("moving fast sideways", view(robot=(0.0, 3.0), velocity=(1.2, 0.0), theta=1.0)),
        ("goal near", view(robot=(0.0, 11.9), velocity=(0.0, 0.5))),
        ("goal reached", view(robot=(0.0, 12.0))),
        ("goal behind", view(robot=(0.0, 10.0), goal=(0.0, 2.0), velocity=(0.0, 0.8))),
        ("goal far outside the data", view(goal=(0.0, -1000.0), room=(-2000.0, 2000.0, -2000.0, 2000.0))),
        ("obstacle touching", view(robot=(0.0, 5.0 - touching), velocity=(0.0, 0.8),
                                   obstacles=[(0.0, 5.0, 0.4, 0.0, 0.0)])),
        ("obstacle touching, moving at the robot", view(robot=(0.0, 5.0 - touching),
                                                        obstacles=[(0.0, 5.0, 0.4, 0.0, -1.0)])),
        ("pedestrian touching", view(robot=(0.0, 3.0), velocity=(0.0, 0.8),
                                     pedestrians=[(0.0, 3.0 + 0.3 + ROBOT_RADIUS, 0.3, 0.0, -1.3)])),
        ("crowd", view(robot=(0.0, 1.0), velocity=(0.0, 0.4), pedestrians=crowd)),
        ("wall ahead", view(robot=(3.8 - ROBOT_RADIUS, 6.0), goal=(3.5, 12.0), velocity=(0.8, 0.0))),
        ("empty unbounded world", view(obstacles=(), room=(-np.inf, np.inf, -np.inf, np.inf))),
        ("huge coordinates", view(robot=(huge, huge), goal=(huge + 3.0, huge + 9.0),
                                  obstacles=[(huge + 1.0, huge + 3.0, 0.4, 0.0, 0.0)],
                                  room=(huge - 10.0, huge + 10.0, huge - 10.0, huge + 20.0))),
        ("global path", view(obstacles=[(0.0, 6.0, 0.4, 0.0, 0.0)], path=line, path_sigma=np.zeros_like(line))),
    ]


def _scene(kind: str) -> dict[str, Any]:
    """Closed-loop scenes: the robot at rest, a goal, obstacles and walking pedestrians."""
    if kind == "obstacle":
        return dict(robot=(0.0, 0.0), goal=(0.0, 12.0), obstacles=[(0.2, 4.0, 0.4, 0.0, 0.0)],
                    pedestrians=[(-2.0, 6.0, 0.3, 0.5, 0.0), (1.5, 8.0, 0.3, -0.4, -0.2)], room=ROOM)
    if kind == "diagonal":
        return dict(robot=(-2.0, 1.0), goal=(2.5, 9.0), obstacles=[(0.0, 5.0, 0.5, 0.0, 0.0)],
                    pedestrians=[(2.0, 3.0, 0.3, -0.6, 0.3)], room=ROOM)
    return dict(robot=(0.0, 0.0), goal=(0.0, 25.0), obstacles=[], pedestrians=[], room=(-10.0, 10.0, -5.0, 30.0))


def closed_loop(planner, scene: str, dt: float, steps: int, t0: float = 0.0) -> np.ndarray:
    """Step ``planner`` in a point-mass loop (the robot moves at each command for ``dt``; the
    pedestrians at constant velocity); returns the commands (steps, 3) and the final position."""
    s = _scene(scene)
    position = np.array(s["robot"], dtype=float)
    velocity = np.zeros(2)
    pedestrians = np.array(s["pedestrians"], dtype=float).reshape(-1, 5)
    out = []
    for k in range(steps):
        twist = planner.step(view(position, s["goal"], s["obstacles"], pedestrians.copy(), s["room"],
                                  time=round(t0 + k * dt, 9), velocity=velocity))
        out.append(_components(planner, twist, f"{scene} loop at {1 / dt:g} Hz, step {k}"))
        velocity = np.array(out[-1][:2])
        position = position + velocity * dt
        pedestrians[:, :2] += pedestrians[:, 3:5] * dt
    return np.array(out).reshape(-1, 3), position


def _name(planner) -> str:
    return getattr(planner, "name", None) or type(planner).__name__


def _components(planner, twist, where: str) -> tuple[float, float, float]:
    if not isinstance(twist, Twist):
        raise PlannerContractError(_name(planner), "output", f"{where}: step returned {type(twist).__name__}, "
                                                             "not shared.planning.Twist")
    values = (twist.vx, twist.vy, twist.omega)
    try:
        values = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise PlannerContractError(_name(planner), "output", f"{where}: {values!r} are not numbers") from None
    if not all(math.isfinite(v) for v in values):
        raise PlannerContractError(_name(planner), "finite", f"{where}: twist {values} is not finite")
    speed = math.hypot(values[0], values[1])
    if speed > DEFAULT_MAX_SPEED + TOLERANCE:
        raise PlannerContractError(_name(planner), "speed_limit",
                                   f"{where}: speed {speed:.4g} m/s above {DEFAULT_MAX_SPEED} m/s")
    if abs(values[2]) > DEFAULT_MAX_OMEGA + TOLERANCE:
        raise PlannerContractError(_name(planner), "speed_limit",
                                   f"{where}: |omega| {abs(values[2]):.4g} rad/s above {DEFAULT_MAX_OMEGA} rad/s")
    return values


def _factory(planner_or_factory, method: str) -> Callable[[], Any]:
    if not isinstance(planner_or_factory, type) and hasattr(planner_or_factory, method):
        return lambda: planner_or_factory
    if not callable(planner_or_factory):
        raise TypeError(f"expected a planner (with .{method}) or a factory of one, got {planner_or_factory!r}")
    return planner_or_factory


def _check_name(planner) -> str:
    name = getattr(planner, "name", None)
    if not isinstance(name, str) or not name:
        raise PlannerContractError(type(planner).__name__, "name", f"name is {name!r}, expected a non-empty string")
    return name


def _same(planner, rule: str, first: np.ndarray, second: np.ndarray, what: str) -> None:
    if first.shape != second.shape or not np.allclose(first, second, rtol=0.0, atol=TOLERANCE):
        bad = (int(np.argmax(np.abs(first - second).max(axis=-1) > TOLERANCE))
               if first.shape == second.shape else -1)
        raise PlannerContractError(_name(planner), rule, f"{what} (first difference at step {bad})")


def check_local_planner(planner_or_factory) -> None:
    """Raise PlannerContractError unless the local planner keeps every rule of the module docstring."""
    fresh = _factory(planner_or_factory, "step")

    def new():
        planner = fresh()
        planner.reset()
        return planner

    first = new()
    _check_name(first)
    for label, v in local_views():
        first.reset()
        _components(first, first.step(v), f"view {label!r}")
    views = [v for _, v in local_views()]
    in_order = [np.array([_components(p, p.step(v), "views in sequence") for v in views]) for p in (new(), new())]
    _same(first, "deterministic", *in_order, "two fresh planners gave different commands on the same views")
    loop_a, _ = closed_loop(new(), "obstacle", 0.05, 60)
    loop_b, _ = closed_loop(new(), "obstacle", 0.05, 60)
    _same(first, "deterministic", loop_a, loop_b, "two fresh planners gave different commands on the same loop")

    used = new()
    closed_loop(used, "diagonal", 0.05, 40)
    used.reset()
    after_reset, _ = closed_loop(used, "obstacle", 0.05, 60)
    _same(first, "reset", after_reset, loop_a, "after reset() the planner answers differently from a fresh one")

    _, at_20hz = closed_loop(new(), "open", 0.05, round(PERIOD_HORIZON / 0.05), t0=1.0)
    _, at_4hz = closed_loop(new(), "open", 0.25, round(PERIOD_HORIZON / 0.25), t0=1.0)
    start = np.array(_scene("open")["robot"])
    d20, d4 = float(np.linalg.norm(at_20hz - start)), float(np.linalg.norm(at_4hz - start))
    if abs(d20 - d4) > PERIOD_TOLERANCE:
        raise PlannerContractError(_name(first), "period",
                                   f"in {PERIOD_HORIZON:g} s the robot covers {d20:.3f} m stepped at 20 Hz but "
                                   f"{d4:.3f} m at 4 Hz: the control period is not taken from view.time")


def global_scenes() -> list[tuple[str, dict[str, Any]]]:
    """Typical global planning problems (label, plan arguments): the default room, start on
    y = 0, goal on y = 13 and at least one obstacle, as in the scenario families the shipped
    models learned from (outside them the Replanner's straight-line fallback takes over)."""
    return [
        ("obstacle on the line", dict(start=(0.0, 0.0), goal=(0.0, 13.0),
                                      obstacles=[(0.0, 6.5, 0.4, 0.0, 0.0)], room=ROOM)),
        ("obstacle beside a diagonal", dict(start=(2.5, 0.0), goal=(-1.8, 13.0),
                                            obstacles=[(-0.2, 3.4, 0.45, 0.0, 0.0)], room=ROOM)),
        ("moving obstacle and padding rows", dict(start=(-1.0, 0.0), goal=(1.0, 13.0),
                                                  obstacles=[(-0.3, 7.0, 0.3, 0.6, 0.0), (0.0, 0.0, 0.0, 0.0, 0.0)],
                                                  room=ROOM)),
        ("several obstacles", dict(start=(-1.0, 0.0), goal=(1.0, 13.0),
                                   obstacles=[(-0.5, 4.0, 0.4, 0.0, 0.0), (0.8, 8.0, 0.4, 0.0, 0.0),
                                              (2.5, 6.0, 0.3, 0.0, 0.0)], room=ROOM)),
    ]


def _plan(planner, scene: str, arguments: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    name = _name(planner)
    result = planner.plan(np.array(arguments["start"], dtype=float), np.array(arguments["goal"], dtype=float),
                          np.array(arguments["obstacles"], dtype=float).reshape(-1, 5),
                          np.array(arguments["room"], dtype=float))
    try:
        points, sigmas = (np.asarray(part, dtype=float) for part in result)
    except (TypeError, ValueError):
        raise PlannerContractError(name, "output", f"scene {scene!r}: plan returned {type(result).__name__}, "
                                                   "not (points, sigmas) arrays") from None
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 2 or sigmas.shape != points.shape:
        raise PlannerContractError(name, "output", f"scene {scene!r}: points {points.shape} and sigmas "
                                                   f"{sigmas.shape}, expected both (K, 2) with K >= 2")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(sigmas))):
        raise PlannerContractError(name, "finite", f"scene {scene!r}: the path or its sigma is not finite")
    if np.any(sigmas < 0.0):
        raise PlannerContractError(name, "sigma", f"scene {scene!r}: negative sigma {sigmas.min():.4g}")
    for end, point, target in (("first", points[0], arguments["start"]), ("last", points[-1], arguments["goal"])):
        miss = float(np.hypot(*(point - np.asarray(target, dtype=float))))
        if miss > PATH_END_TOLERANCE:
            raise PlannerContractError(name, "ends", f"scene {scene!r}: the {end} point is {miss:.3f} m from "
                                                     f"{'start' if end == 'first' else 'goal'} "
                                                     f"(tolerance {PATH_END_TOLERANCE} m)")
    x_min, x_max, y_min, y_max = arguments["room"]
    outside = ((points[:, 0] < x_min) | (points[:, 0] > x_max) | (points[:, 1] < y_min) | (points[:, 1] > y_max))
    if outside.any():
        k = int(np.argmax(outside))
        raise PlannerContractError(name, "inside_room", f"scene {scene!r}: point {k} {points[k].tolist()} "
                                                        f"is outside the room {list(arguments['room'])}")
    return points, sigmas


def check_global_planner(planner_or_factory, scenes: Iterable[tuple[str, dict[str, Any]]] | None = None) -> None:
    """Raise PlannerContractError unless the global planner keeps every rule of the module docstring."""
    fresh = _factory(planner_or_factory, "plan")
    first, second = fresh(), fresh()
    _check_name(first)
    for scene, arguments in scenes if scenes is not None else global_scenes():
        points, sigmas = _plan(first, scene, arguments)
        for other, who in ((first, "the same planner asked again"), (second, "a second fresh planner")):
            again_points, again_sigmas = _plan(other, scene, arguments)
            _same(first, "deterministic", np.hstack([points, sigmas]), np.hstack([again_points, again_sigmas]),
                  f"scene {scene!r}: {who} gave a different path")
