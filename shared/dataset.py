"""Demonstration datasets: the training format shared by collection, recordings and training.

A dataset is one ``.npz`` file holding E episodes as flat, concatenated per-sample arrays (S
samples in all) plus per-episode arrays, so a thousand demonstrations load in one read:

==================  ==============  =========================================================
array               shape, dtype    meaning
==================  ==============  =========================================================
``offsets``         (E+1,) int64    episode e owns samples ``offsets[e]:offsets[e+1]``
``times``           (S,) float32    sim time from the episode's start, s
``robot``           (S, 6) float32  x, y, theta, vx, vy, omega (world frame)
``commands``        (S, 3) float32  the expert's world-frame twist vx, vy, omega at that sample
``obstacles``       (S, K, 5) f32   x, y, radius, vx, vy; padded rows have radius 0
``pedestrians``     (S, M, 5) f32   x, y, radius, vx, vy; padded rows have radius 0
``start``           (E, 2) float32  robot start
``goal``            (E, 2) float32  robot goal
``outcome``         (E,) str        success / collision / timeout
``scenario``        (E,) str        scenario names
``room``            (E, 4) float32  x_min, x_max, y_min, y_max of each episode's room (optional
                                    in files: older ones without it get the default room)
``meta``            () str          JSON: format version, source, family, seed, generator, ...
==================  ==============  =========================================================

The last sample of an episode is its final state; its command row is the last command applied.
Loading validates shapes, dtypes and finiteness and raises :class:`DatasetError` naming the array.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from shared.errors import SocnavError
from shared.scenarios import DEFAULT_ROOM

FORMAT_VERSION = 1
_SAMPLE_ARRAYS = {"times": 1, "robot": 2, "commands": 2, "obstacles": 3, "pedestrians": 3}
_WIDTHS = {"robot": 6, "commands": 3, "obstacles": 5, "pedestrians": 5}


class DatasetError(SocnavError, ValueError):
    """A dataset file is missing, corrupt or inconsistent; the message names the array."""


@dataclass
class Demonstrations:
    """E demonstrations in flat arrays (see the module docstring for shapes)."""

    offsets: np.ndarray
    times: np.ndarray
    robot: np.ndarray
    commands: np.ndarray
    obstacles: np.ndarray
    pedestrians: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    outcome: np.ndarray
    scenario: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    room: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.room is None:
            self.room = np.tile(np.asarray(DEFAULT_ROOM, dtype=np.float64), (len(self.offsets) - 1, 1))
        self.validate()

    def __len__(self) -> int:
        return len(self.offsets) - 1

    @property
    def samples(self) -> int:
        return int(self.offsets[-1])

    def episode(self, e: int) -> dict[str, np.ndarray]:
        """The sample arrays of episode e."""
        a, b = int(self.offsets[e]), int(self.offsets[e + 1])
        return {name: getattr(self, name)[a:b] for name in _SAMPLE_ARRAYS}

    def episode_index(self) -> np.ndarray:
        """(S,) the episode each sample belongs to."""
        return np.repeat(np.arange(len(self)), np.diff(self.offsets))

    def phase(self) -> np.ndarray:
        """(S,) normalised time in [0, 1] within each episode (the global planner's t)."""
        index = self.episode_index()
        first = self.times[self.offsets[:-1]][index]
        last = self.times[self.offsets[1:] - 1][index]
        span = np.maximum(last - first, 1e-6)
        return ((self.times - first) / span).astype(np.float32)

    def select(self, episodes: Iterable[int]) -> "Demonstrations":
        """A new dataset holding only the given episodes (in that order)."""
        chosen = [int(e) for e in episodes]
        parts = [np.arange(self.offsets[e], self.offsets[e + 1]) for e in chosen]
        rows = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
        lengths = np.array([len(p) for p in parts], dtype=np.int64)
        return Demonstrations(
            offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            **{name: getattr(self, name)[rows] for name in _SAMPLE_ARRAYS},
            start=self.start[chosen], goal=self.goal[chosen], outcome=self.outcome[chosen],
            scenario=self.scenario[chosen], meta=dict(self.meta), room=self.room[chosen],
        )

    def validate(self) -> None:
        offsets = np.asarray(self.offsets)
        if offsets.ndim != 1 or len(offsets) < 1 or offsets.dtype.kind not in "iu":
            raise DatasetError("offsets: expected a 1-D integer array of E+1 entries")
        if offsets[0] != 0 or np.any(np.diff(offsets) < 1):
            raise DatasetError("offsets: must start at 0 and increase (every episode has a sample)")
        samples = int(offsets[-1])
        for name, ndim in _SAMPLE_ARRAYS.items():
            array = getattr(self, name)
            if not isinstance(array, np.ndarray) or array.ndim != ndim or len(array) != samples:
                raise DatasetError(f"{name}: expected {ndim}-D with {samples} samples, got "
                                   f"{getattr(array, 'shape', type(array).__name__)}")
            if name in _WIDTHS and array.shape[-1] != _WIDTHS[name]:
                raise DatasetError(f"{name}: last axis must be {_WIDTHS[name]}, got {array.shape[-1]}")
            if array.dtype.kind != "f" or not np.all(np.isfinite(array)):
                raise DatasetError(f"{name}: must be finite floats")
        episodes = len(offsets) - 1
        for name in ("start", "goal"):
            array = getattr(self, name)
            if array.shape != (episodes, 2) or not np.all(np.isfinite(array)):
                raise DatasetError(f"{name}: expected ({episodes}, 2) finite floats, got {array.shape}")
        for name in ("outcome", "scenario"):
            if getattr(self, name).shape != (episodes,):
                raise DatasetError(f"{name}: expected ({episodes},), got {getattr(self, name).shape}")
        room = np.asarray(self.room)
        if room.shape != (episodes, 4) or room.dtype.kind != "f" or not np.all(np.isfinite(room)):
            raise DatasetError(f"room: expected ({episodes}, 4) finite floats, got {room.shape}")
        if np.any(room[:, 1] <= room[:, 0]) or np.any(room[:, 3] <= room[:, 2]):
            raise DatasetError("room: each row must have x_min < x_max and y_min < y_max")

    def save(self, path: str | Path) -> None:
        """Write atomically (temp file + os.replace)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        meta = {"format_version": FORMAT_VERSION, **self.meta}
        np.savez_compressed(
            tmp, offsets=self.offsets.astype(np.int64),
            **{name: getattr(self, name).astype(np.float32) for name in _SAMPLE_ARRAYS},
            start=self.start.astype(np.float32), goal=self.goal.astype(np.float32),
            outcome=self.outcome.astype(str), scenario=self.scenario.astype(str),
            room=self.room.astype(np.float32), meta=np.array(json.dumps(meta)),
        )
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | Path) -> "Demonstrations":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name] for name in data.files}
        except FileNotFoundError:
            raise DatasetError(f"{path}: no such file") from None
        except Exception as exc:  # noqa: BLE001 - zip/npy errors come in many types
            raise DatasetError(f"{path}: not a readable dataset ({type(exc).__name__}: {exc})") from None
        required = ["offsets", *_SAMPLE_ARRAYS, "start", "goal", "outcome", "scenario", "meta"]
        missing = [name for name in required if name not in arrays]
        if missing:
            raise DatasetError(f"{path}: {missing[0]}: missing array")
        try:
            meta = json.loads(str(arrays.pop("meta")))
        except ValueError:
            raise DatasetError(f"{path}: meta: not JSON") from None
        if meta.get("format_version") != FORMAT_VERSION:
            raise DatasetError(f"{path}: meta.format_version: unsupported {meta.get('format_version')!r} "
                               f"(supported: {FORMAT_VERSION})")
        room = arrays.get("room")
        try:
            return cls(**{name: arrays[name] for name in required if name != "meta"}, meta=meta, room=room)
        except DatasetError as exc:
            raise DatasetError(f"{path}: {exc}") from None

    @classmethod
    def concatenate(cls, parts: list["Demonstrations"], meta: dict[str, Any] | None = None) -> "Demonstrations":
        """Join datasets (obstacle and pedestrian rows padded to the widest)."""
        if not parts:
            raise DatasetError("concatenate: no datasets")
        k = max(p.obstacles.shape[1] for p in parts)
        m = max(p.pedestrians.shape[1] for p in parts)
        lengths = np.concatenate([np.diff(p.offsets) for p in parts])
        return cls(
            offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            times=np.concatenate([p.times for p in parts]),
            robot=np.concatenate([p.robot for p in parts]),
            commands=np.concatenate([p.commands for p in parts]),
            obstacles=np.concatenate([_pad(p.obstacles, k) for p in parts]),
            pedestrians=np.concatenate([_pad(p.pedestrians, m) for p in parts]),
            start=np.concatenate([p.start for p in parts]),
            goal=np.concatenate([p.goal for p in parts]),
            outcome=np.concatenate([p.outcome for p in parts]),
            scenario=np.concatenate([p.scenario for p in parts]),
            meta=meta if meta is not None else dict(parts[0].meta),
            room=np.concatenate([p.room for p in parts]),
        )


def _pad(tracks: np.ndarray, width: int) -> np.ndarray:
    """Pad (S, K, 5) to (S, width, 5) with zero rows (radius 0 marks padding)."""
    if tracks.shape[1] == width:
        return tracks
    pad = np.zeros((tracks.shape[0], width - tracks.shape[1], 5), dtype=tracks.dtype)
    return np.concatenate([tracks, pad], axis=1)


def from_episode(times: np.ndarray, robot: np.ndarray, commands: np.ndarray, obstacles: np.ndarray,
                 pedestrians: np.ndarray, start, goal, outcome: str, scenario: str,
                 meta: dict[str, Any] | None = None, room=DEFAULT_ROOM) -> Demonstrations:
    """One episode's arrays (as recorded by the runner or read from a recording) as a dataset.

    ``commands`` may have NaN in the last row (no command after the final state): it is replaced
    by the previous command.
    """
    commands = np.array(commands, dtype=np.float64, copy=True)
    if len(commands) > 1 and not np.all(np.isfinite(commands[-1])):
        commands[-1] = commands[-2]
    samples = len(times)
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(samples, -1, 5)
    pedestrians = np.asarray(pedestrians, dtype=np.float64).reshape(samples, -1, 5)
    return Demonstrations(
        offsets=np.array([0, samples], dtype=np.int64),
        times=np.asarray(times, dtype=np.float64) - float(times[0]),
        robot=np.asarray(robot, dtype=np.float64), commands=commands,
        obstacles=obstacles, pedestrians=pedestrians,
        start=np.asarray(start, dtype=np.float64).reshape(1, 2),
        goal=np.asarray(goal, dtype=np.float64).reshape(1, 2),
        outcome=np.array([outcome]), scenario=np.array([scenario]), meta=dict(meta or {}),
        room=np.asarray(room, dtype=np.float64).reshape(1, 4),
    )
