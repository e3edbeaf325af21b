"""Wire <-> arrays: messages to and from the array layouts of ``shared.planning.WorldView`` and
the crowd's states (exact float64 both ways: msgpack carries doubles unchanged)."""

from __future__ import annotations

import numpy as np

from shared.messages import Obstacles, ObstacleState, Pedestrians, PedestrianState, RobotState, Room


def robot_message(robot: np.ndarray, wheels, stamp: float, seq: int) -> RobotState:
    x, y, theta, vx, vy, omega = (float(v) for v in robot)
    return RobotState(stamp=stamp, seq=seq, x=x, y=y, theta=theta, vx=vx, vy=vy, omega=omega,
                      wheel_speeds=tuple(float(w) for w in wheels))


def robot_array(state: RobotState) -> np.ndarray:
    """(6,) x, y, theta, vx, vy, omega: the layout of WorldView.robot."""
    return np.array([state.x, state.y, state.theta, state.vx, state.vy, state.omega])


def obstacles_message(obstacles: np.ndarray, room: np.ndarray, stamp: float, seq: int) -> Obstacles:
    x_min, x_max, y_min, y_max = (float(v) for v in room)
    return Obstacles(stamp=stamp, seq=seq, room=Room(x_min=x_min, x_max=x_max, y_min=y_min, y_max=y_max),
                     obstacles=tuple(ObstacleState(id=i, x=x, y=y, radius=r, vx=vx, vy=vy)
                                     for i, (x, y, r, vx, vy) in enumerate(np.asarray(obstacles).tolist())))


def obstacles_array(message: Obstacles) -> np.ndarray:
    """(N, 5) x, y, radius, vx, vy: the layout of WorldView.obstacles."""
    return np.array([(o.x, o.y, o.radius, o.vx, o.vy) for o in message.obstacles], dtype=float).reshape(-1, 5)


def pedestrians_message(states: np.ndarray, stamp: float, seq: int) -> Pedestrians:
    """The crowd's states (M, 5) as a message: row j is pedestrian ``id`` j; a row of radius 0 (not
    in the scene) is left out."""
    return Pedestrians(stamp=stamp, seq=seq, pedestrians=tuple(
        PedestrianState(id=j, x=x, y=y, vx=vx, vy=vy, radius=r)
        for j, (x, y, r, vx, vy) in enumerate(np.asarray(states).tolist()) if r > 0.0))


def pedestrians_array(message: Pedestrians) -> np.ndarray:
    """(M, 5) x, y, radius, vx, vy: the layout of WorldView.pedestrians and the crowd's states."""
    return np.array([(p.x, p.y, p.radius, p.vx, p.vy) for p in message.pedestrians], dtype=float).reshape(-1, 5)


def pedestrian_slots(message: Pedestrians, previous: np.ndarray) -> np.ndarray:
    """(M, 5) every pedestrian's row by ``id``, as the crowd's states, for a crowd whose people come
    and go (replayed): one the message leaves out (not in the scene) keeps its row of ``previous``
    (M, 5) at radius 0, standing. ValueError for an id >= M or one given twice."""
    slots = np.array(previous, dtype=float).reshape(-1, 5)
    slots[:, 2:] = 0.0
    m, seen = len(slots), set()
    for p in message.pedestrians:
        if p.id >= m or p.id in seen:
            raise ValueError(f"pedestrian id {p.id} is {'given twice' if p.id in seen else f'not one of the {m}'}")
        seen.add(p.id)
        slots[p.id] = (p.x, p.y, p.radius, p.vx, p.vy)
    return slots
