"""What a crowd is to the rest of socnav: the one protocol every pedestrian model implements.

The in-process runner (``services.stack.inprocess``), the pedestrians node and the benchmarks
call only these members, so a new model (a class with them, picked in :func:`make_crowd` by the
scenario's ``pedestrian_model``) runs everywhere the SFM and ORCA crowds do. ``tests/test_orca.py``
holds both shipped crowds to it.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from shared.scenarios import REPLAY


@runtime_checkable
class Crowd(Protocol):
    """A scenario's pedestrians, stepped once per tick."""

    @property
    def count(self) -> int:
        """M, the number of pedestrians."""

    @property
    def arrived(self) -> np.ndarray:
        """(M,) bool: which pedestrians have reached their final goal and stopped."""

    @property
    def targets(self) -> np.ndarray:
        """(M, 2) the point each pedestrian currently walks towards."""

    def states(self) -> np.ndarray:
        """(M, 5) float64: x, y, radius, vx, vy (what the sim places and the node publishes)."""

    def step(self, dt: float, robot: np.ndarray | None, obstacles: np.ndarray | None) -> np.ndarray:
        """Advance every pedestrian by ``dt`` s and return the new :meth:`states`.

        robot: (6,) x, y, theta, vx, vy, omega, or None for no robot; obstacles: (N, >=3) rows
        x, y, radius, vx, vy (velocity 0 when absent; rows of radius 0 are padding), or None.
        """


def make_crowd(scenario) -> Crowd:
    """The crowd of ``scenario.pedestrian_model``: PedestrianCrowd (``sfm``), OrcaCrowd (``orca``)
    or ReplayCrowd (``replay``, recorded people on their tracks).

    The one place both the in-process runner and the pedestrians node build their crowd, so the
    two agree; the ORCA module (and rvo2) is imported only for ORCA scenarios.
    """
    if scenario.pedestrian_model == "orca":
        from services.pedestrians.orca import OrcaCrowd
        return OrcaCrowd(scenario)
    if scenario.pedestrian_model == REPLAY:
        from services.pedestrians.replay import ReplayCrowd
        return ReplayCrowd(scenario)
    from services.pedestrians.core import PedestrianCrowd
    return PedestrianCrowd(scenario)
