"""Replayed pedestrians (``pedestrian_model: replay``): recorded people walking their tracks again.

Each pedestrian's ``track`` holds samples (t, x, y) (real people every 0.4 s, :mod:`shared.people`).
At time t a pedestrian is in the scene from its first sample's time to its last one's, at the
linear interpolation of its track, moving at the velocity of the segment it is on; outside that
span it is not in the scene: its row has radius 0 and stands where it was last (at the track's
first sample before it appears; where the last tick in the scene left it after), as the sim
keeps a row the pedestrians service leaves out of its message (:func:`shared.wire.pedestrian_slots`).
The sim keeps such a row out of every view, contact and metric, so people appear and leave when
they did.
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
        self._flat_times = self._times.reshape(-1)
        self._flat_x, self._flat_y = self._points[:, :, 0].ravel(), self._points[:, :, 1].ravel()
        self._first_time = self._times[:, 0].copy()
        self._last_time = self._times[np.arange(m), self._last] if m else np.zeros(0)
        self._radius = np.array([p.radius for p in peds], dtype=float)
        self._rows = np.arange(m)
        self._segment = np.zeros(m, dtype=np.int64)
        self.time = 0.0
        self._states = np.zeros((m, 5))
        self._states[:, :2] = self._points[:, 0]
        self._states = self._at(self.time)
        self._table: np.ndarray | None = None
        self._table_dt = 0.0
        self._table_times = np.zeros(1)
        self._row = 0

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
        ahead = np.minimum((self._times <= self.time + PRESENT_TOLERANCE).sum(axis=1), self._last)
        return self._points[self._rows, ahead].copy()

    def states(self) -> np.ndarray:
        """(M, 5) float64: x, y, radius (0 for one not in the scene), vx, vy."""
        return self._states.copy()

    def step(self, dt: float, robot: np.ndarray | None, obstacles: np.ndarray | None) -> np.ndarray:
        """Advance the clock by ``dt`` s and return the states then; the robot and the obstacles
        change nothing (recorded people do not react). At a steady ``dt`` the states of every
        tick to the last person's leaving are computed once, on the first step (:meth:`_table_from`);
        another ``dt`` computes the tick alone."""
        dt = float(dt)
        if self._table is None or dt != self._table_dt or self._row + 1 >= len(self._table):
            self._table, self._table_dt, self._row = self._table_from(self.time, dt), dt, 0
        self._row += 1
        self.time = float(self._table_times[self._row])
        self._states = self._table[self._row]
        return self._states.copy()

    def _table_from(self, now: float, dt: float) -> np.ndarray:
        """(K, M, 5) the states at now, now + dt, ... (the clock added up as :meth:`step` does)
        until everyone has left, one tick past it, at least two ticks: every pedestrian's track
        interpolated at every tick it is in the scene at once, as :meth:`_at` does one tick."""
        horizon = float(self._last_time.max(initial=now)) + dt
        steps = max(1, int(np.ceil((horizon - now) / dt)) + 1)
        ticks = np.add.accumulate(np.r_[now, np.full(steps, dt)])   # in order, as step() adds them up
        ticks = self._table_times = ticks[:max(2, int(np.searchsorted(ticks, horizon, side="left")) + 1)]
        later = ticks[1:]
        m, count = self._m, len(later)
        first = np.searchsorted(later, self._first_time - PRESENT_TOLERANCE, side="left")
        last = np.searchsorted(later, self._last_time + PRESENT_TOLERANCE, side="right")
        lengths = np.maximum(last - first, 0)
        owner, index = _spans(first, lengths)
        at = later[index]
        segment = np.empty(len(at), dtype=np.int64)
        offsets = np.cumsum(lengths) - lengths
        for j in np.flatnonzero(lengths):   # each track's own samples: the one search per person
            chunk = slice(offsets[j], offsets[j] + lengths[j])
            segment[chunk] = np.searchsorted(self._times[j, :self._last[j] + 1], at[chunk], side="right") - 1
        sample = owner * self._times.shape[1] + np.clip(segment, 0, self._last[owner] - 1)   # flat: 1-d takes
        a, b = self._flat_times[sample], self._flat_times[sample + 1]
        fraction = np.clip((at - a) / (b - a), 0.0, 1.0)
        x0, y0 = self._flat_x[sample], self._flat_y[sample]
        dx, dy = self._flat_x[sample + 1] - x0, self._flat_y[sample + 1] - y0
        x, y = x0 + fraction * dx, y0 + fraction * dy
        there = lengths > 0   # the rest stand still: at the first sample before appearing, where last seen after
        held = self._states[:, :2].copy()
        last_seen = (offsets + lengths - 1)[there]
        held[there, 0], held[there, 1] = x[last_seen], y[last_seen]
        before = np.arange(count)[:, None] < np.where(there, first, 0)[None, :]
        table = np.zeros((len(ticks), m, 5))
        table[0] = self._states
        rows = table[1:]
        rows[:, :, 0] = np.where(before, self._points[:, 0, 0], held[:, 0])
        rows[:, :, 1] = np.where(before, self._points[:, 0, 1], held[:, 1])
        flat = rows.reshape(-1)   # the present cells by flat index: a 1-d scatter is the fast one
        cell = (index * m + owner) * 5
        span = b - a
        flat[cell], flat[cell + 1], flat[cell + 2] = x, y, self._radius[owner]
        flat[cell + 3], flat[cell + 4] = dx / span, dy / span
        return table

    def _at(self, t: float, previous: np.ndarray | None = None) -> np.ndarray:
        """The states at time ``t`` after ``previous`` (default: the current states; the segment
        indices only move forwards)."""
        m = self._m
        previous = self._states if previous is None else previous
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
        states[:, :2] = np.where(present[:, None], p + fraction[:, None] * (q - p), previous[:, :2])
        states[:, 2] = np.where(present, self._radius, 0.0)
        states[:, 3:5] = np.where(present[:, None], (q - p) / span[:, None], 0.0)
        return states


def _spans(starts: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(owner, index) of every tick index ``starts[j] .. starts[j] + lengths[j] - 1`` of each j."""
    owner = np.repeat(np.arange(len(lengths)), lengths)
    offsets = np.cumsum(lengths) - lengths
    return owner, np.arange(int(lengths.sum())) - np.repeat(offsets, lengths) + np.repeat(starts, lengths)
