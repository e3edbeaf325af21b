"""Replayed pedestrians (``pedestrian_model: replay``): recorded people walking their tracks again.

Each pedestrian's ``track`` holds samples (t, x, y) (real people every 0.4 s, :mod:`shared.people`).
At time t a pedestrian is in the scene from its first sample's time to its last one's, at the
linear interpolation of its track, moving at the velocity of the segment it is on; outside that
span it is not in the scene: its row has radius 0 and stands where it was last (at the track's
first sample before it appears; where the last tick in the scene left it after), as the sim
keeps a row the pedestrians service leaves out of its message (:func:`shared.wire.pedestrian_slots`). The sim
keeps such a row out of every view, contact and metric, so people appear and leave when they did.
Replayed people react to nothing (neither the robot nor each other): what they do is what was
recorded, so the same scenario gives the same states bit for bit, in process or as a service.
"""

from __future__ import annotations

import numpy as np

from shared.scenarios import Scenario

PRESENT_TOLERANCE = 1e-9
"""s: a tick this close to a track's first or last sample counts as inside it."""


class ReplayCrowd:
    """A scenario's replayed pedestrians (the :class:`services.pedestrians.crowd.Crowd` protocol)."""

    def __init__(self, scenario: Scenario):
        peds = scenario.pedestrians
        self._m = m = len(peds)
        lengths = np.array([len(p.track) for p in peds], dtype=np.int64)
        width = int(lengths.max(initial=2))
        self._times = np.full((m, width), np.inf)
        self._points = np.zeros((m, width, 2))
        for j, p in enumerate(peds):
            samples = np.asarray(p.track, dtype=float).reshape(-1, 3)
            self._times[j, :len(samples)] = samples[:, 0]
            self._points[j, :len(samples)] = samples[:, 1:]
            self._points[j, len(samples):] = samples[-1, 1:]
        self._last = lengths - 1
        self._first_time = self._times[:, 0].copy()
        self._last_time = self._times[np.arange(m), self._last] if m else np.zeros(0)
        self._radius = np.array([p.radius for p in peds], dtype=float)
        self._rows = np.arange(m)
        self._segment = np.zeros(m, dtype=np.int64)
        self.time = 0.0
        self._states = np.zeros((m, 5))
        self._states[:, :2] = self._points[:, 0]
        self._states = self._at(self.time)

    @property
    def count(self) -> int:
        return self._m

    @property
    def arrived(self) -> np.ndarray:
        """(M,) bool: who has walked the whole track and left the scene."""
        return self.time > self._last_time + PRESENT_TOLERANCE

    @property
    def targets(self) -> np.ndarray:
        """(M, 2) the next sample each pedestrian walks towards (the last one once it has left)."""
        ahead = np.minimum(self._segment + 1, self._last)
        return self._points[self._rows, ahead].copy()

    def present(self) -> np.ndarray:
        """(M,) bool: who is in the scene now."""
        return self._states[:, 2] > 0.0

    def states(self) -> np.ndarray:
        """(M, 5) float64: x, y, radius (0 for one not in the scene), vx, vy."""
        return self._states.copy()

    def step(self, dt: float, robot: np.ndarray | None, obstacles: np.ndarray | None) -> np.ndarray:
        """Advance the clock by ``dt`` s and return the states then; the robot and the obstacles
        change nothing (recorded people do not react)."""
        self.time += float(dt)
        self._states = self._at(self.time)
        return self._states.copy()

    def _at(self, t: float) -> np.ndarray:
        """The states at time ``t`` (the segment indices only move forwards)."""
        m = self._m
        states = np.zeros((m, 5))
        if not m:
            return states
        rows, segment = self._rows, self._segment
        while True:
            later = (segment < self._last - 1) & (self._times[rows, np.minimum(segment + 1, self._last)] <= t)
            if not later.any():
                break
            segment[later] += 1
        a, b = self._times[rows, segment], self._times[rows, segment + 1]
        p, q = self._points[rows, segment], self._points[rows, segment + 1]
        span = b - a
        fraction = np.clip((t - a) / span, 0.0, 1.0)
        present = (t >= self._first_time - PRESENT_TOLERANCE) & (t <= self._last_time + PRESENT_TOLERANCE)
        states[:, :2] = np.where(present[:, None], p + fraction[:, None] * (q - p), self._states[:, :2])
        states[:, 2] = np.where(present, self._radius, 0.0)
        states[:, 3:5] = np.where(present[:, None], (q - p) / span[:, None], 0.0)
        return states
