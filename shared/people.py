"""Real pedestrians: the ETH/UCY scenes of ``recordings/human-trajectories/``, loaded and checked.

The five scenes the trajectory-prediction and social-navigation literature evaluates on (ETH and
HOTEL: Pellegrini et al., ICCV 2009; ZARA01, ZARA02 and UNIV: Lerner et al., Eurographics 2007;
the folder's README gives the sources and terms). Each scene's ``obsmat.txt`` has one row per
person per annotated frame, ``frame person x z y vx vz vy`` in metres and m/s on the ground plane
(x, y), frames 0.4 s apart. :func:`load_scene` reads it into one :class:`Track` per person, times
in seconds from the scene's first frame; a row that is not eight finite numbers, a fractional
frame or id, a repeated frame of one person or a step off the scene's frame step is an error naming
the file and line (:class:`PeopleDataError`), never a row skipped in silence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from shared.errors import ScenarioError, SocnavError
from shared.planning import DEFAULT_MAX_SPEED, ROBOT_RADIUS
from shared.scenarios import (
    DEFAULT_PEDESTRIAN_RADIUS,
    MAX_PEDESTRIANS,
    REPLAY,
    PedestrianSpec,
    RobotSpec,
    RoomSpec,
    Scenario,
)

DATA = Path(__file__).resolve().parent.parent / "recordings" / "human-trajectories"
"""The scenes' folder in the repository."""
SCENES = ("eth", "hotel", "zara01", "zara02", "univ")
FRAME_PERIOD = 0.4
"""s between consecutive annotated frames (2.5 Hz) in every scene."""
COLUMNS = 8
"""frame, person, x, z, y, vx, vz, vy."""


class PeopleDataError(SocnavError):
    """A scene's file is missing or malformed; the message names the file and line."""


@dataclass(frozen=True)
class Track:
    """One person's recorded walk: ``times`` (N,) s from the scene's first frame, strictly
    increasing on the scene's grid of :data:`FRAME_PERIOD` (a frame left out leaves a longer
    step); ``positions`` (N, 2) m; ``velocities`` (N, 2) m/s as annotated."""

    person: int
    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray

    @property
    def start(self) -> float:
        return float(self.times[0])

    @property
    def end(self) -> float:
        return float(self.times[-1])

    @property
    def duration(self) -> float:
        return self.end - self.start

    @property
    def length(self) -> float:
        """m walked along the annotated points."""
        return float(np.hypot(*np.diff(self.positions, axis=0).T).sum())

    def position_at(self, t: np.ndarray | float) -> np.ndarray:
        """Positions (..., 2) at times ``t`` by linear interpolation, held at the ends outside them."""
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.times, self.positions[:, 0]),
                         np.interp(t, self.times, self.positions[:, 1])], axis=-1)


@dataclass(frozen=True)
class Scene:
    """A scene's people (``tracks``, by person id) and what the data says of the place."""

    name: str
    frame_step: int
    tracks: dict[int, Track]

    @property
    def duration(self) -> float:
        return max(track.end for track in self.tracks.values())

    def extent(self) -> tuple[float, float, float, float]:
        """x_min, x_max, y_min, y_max over every annotated position."""
        points = np.concatenate([track.positions for track in self.tracks.values()])
        return (float(points[:, 0].min()), float(points[:, 0].max()),
                float(points[:, 1].min()), float(points[:, 1].max()))


def scene_path(name: str, root: Path | str = DATA) -> Path:
    if name not in SCENES:
        raise PeopleDataError(f"unknown scene {name!r}: one of {', '.join(SCENES)}")
    return Path(root) / name / "obsmat.txt"


def parse_obsmat(text: str, source: str) -> tuple[int, dict[int, Track]]:
    """The frame step and the tracks of one ``obsmat.txt``'s ``text`` (errors name ``source`` and the line)."""
    rows: list[tuple[float, ...]] = []
    lines: list[int] = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != COLUMNS:
            raise PeopleDataError(f"{source}:{number}: {len(fields)} fields, expected {COLUMNS} "
                                  "(frame person x z y vx vz vy)")
        try:
            values = tuple(float(f) for f in fields)
        except ValueError:
            raise PeopleDataError(f"{source}:{number}: not a number in {line.strip()!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise PeopleDataError(f"{source}:{number}: a value is not finite")
        for label, value in (("frame", values[0]), ("person", values[1])):
            if value != int(value) or value < 0:
                raise PeopleDataError(f"{source}:{number}: {label} {value:g} is not a whole number >= 0")
        rows.append(values)
        lines.append(number)
    if not rows:
        raise PeopleDataError(f"{source}: no rows")
    data = np.array(rows)
    line_of = np.array(lines)
    frames = data[:, 0].astype(np.int64)
    people = data[:, 1].astype(np.int64)
    order = np.lexsort((frames, people))
    frames, people, data, line_of = frames[order], people[order], data[order], line_of[order]
    same = people[1:] == people[:-1]
    steps = np.diff(frames)[same]
    if np.any(steps == 0):
        bad = line_of[1:][same][steps == 0][0]
        raise PeopleDataError(f"{source}:{bad}: person {people[1:][same][steps == 0][0]} has frame "
                              f"{frames[1:][same][steps == 0][0]} twice")
    if not len(steps):
        raise PeopleDataError(f"{source}: no person is annotated in two frames")
    values, counts = np.unique(steps, return_counts=True)
    step = int(values[np.argmax(counts)])
    off = steps % step != 0
    if off.any():
        raise PeopleDataError(f"{source}:{line_of[1:][same][off][0]}: person {people[1:][same][off][0]} steps "
                              f"{steps[off][0]} frames, not a multiple of the scene's {step}")
    first = int(frames.min())
    tracks: dict[int, Track] = {}
    bounds = np.flatnonzero(np.r_[True, ~same, True])
    for begin, end in zip(bounds[:-1], bounds[1:]):
        times = (frames[begin:end] - first) / step * FRAME_PERIOD
        tracks[int(people[begin])] = Track(int(people[begin]), times, data[begin:end][:, [2, 4]].copy(),
                                           data[begin:end][:, [5, 7]].copy())
    return step, tracks


@lru_cache(maxsize=len(SCENES))
def _cached(path: str) -> tuple[int, dict[int, Track]]:
    try:
        text = Path(path).read_text(encoding="ascii")
    except OSError as exc:
        raise PeopleDataError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise PeopleDataError(f"{path}: not text") from None
    return parse_obsmat(text, path)


def load_scene(name: str, root: Path | str = DATA) -> Scene:
    """Scene ``name`` (one of :data:`SCENES`) from ``root``, checked (parsed once per process)."""
    step, tracks = _cached(str(scene_path(name, root)))
    return Scene(name, step, tracks)


MIN_DURATION = 4.0
"""s: a person the robot replaces was tracked at least this long..."""
MIN_TRAVEL = 3.0
"""m: ...and ended at least this far from where it started..."""
CROWD_RADIUS = 3.0
"""m: ...and at least MIN_CROWD others came this close to it while it walked."""
MIN_CROWD = 2
START_CLEARANCE = ROBOT_RADIUS + DEFAULT_PEDESTRIAN_RADIUS + 0.05
"""m: nobody else stands this close to the person's start when it starts (the robot's disc fits there)."""
ROOM_MARGIN = 1.0
"""m: the room is the scene's extent, every annotated position of it, grown by this much."""
TIME_FACTOR = 2.0
"""An episode's time limit is this many times the person's own time, or the time the robot takes
along the person's path at its top speed (DEFAULT_MAX_SPEED) where that is longer: many people walk
faster than the Robotino may drive."""
DECIMALS = 6
"""Times and positions in the scenario files are rounded to this many decimals."""


def closest_approach(track: Track, other: Track) -> float:
    """m, centre to centre: how close ``other`` came to ``track`` at ``track``'s samples while both
    were there (inf if they never were)."""
    shared = track.times[(track.times >= other.start) & (track.times <= other.end)]
    if not len(shared):
        return math.inf
    return float(np.hypot(*(other.position_at(shared) - track.position_at(shared)).T).min())


def crowd_around(scene: Scene, track: Track) -> tuple[int, float]:
    """How many others came within CROWD_RADIUS of ``track`` while it walked, and the clearance
    (m, centre to centre) of the nearest other at its start (inf for none)."""
    near, start_gap = 0, math.inf
    for other in scene.tracks.values():
        if other.person == track.person or other.end < track.start or other.start > track.end:
            continue
        near += int(closest_approach(track, other) <= CROWD_RADIUS)
        if other.start <= track.start <= other.end:
            start_gap = min(start_gap, float(np.hypot(*(other.position_at(track.start) - track.positions[0]))))
    return near, start_gap


def eligible(scene: Scene, crowd: int = MIN_CROWD) -> list[int]:
    """Ids of the people a robot can take the place of (in id order): tracked MIN_DURATION s,
    MIN_TRAVEL m from start to end, ``crowd`` others within CROWD_RADIUS on the way, nobody
    within START_CLEARANCE of the start."""
    chosen = []
    for person, track in sorted(scene.tracks.items()):
        if track.duration < MIN_DURATION or np.hypot(*(track.positions[-1] - track.positions[0])) < MIN_TRAVEL:
            continue
        near, start_gap = crowd_around(scene, track)
        if near >= crowd and start_gap > START_CLEARANCE:
            chosen.append(person)
    return chosen


def _samples(times: np.ndarray, positions: np.ndarray) -> list[tuple[float, float, float]]:
    return [(round(float(t), DECIMALS), round(float(x), DECIMALS), round(float(y), DECIMALS))
            for t, (x, y) in zip(times, positions)]


def replacement_scenario(scene: Scene, person: int, seed: int = 0) -> Scenario:
    """The episode in which the robot takes ``person``'s place: its start, goal and start time,
    every other person overlapping the episode replayed (their tracks cut to it, one sample past
    each end), the room from the scene's extent, the time limit of TIME_FACTOR and its track as
    the ``reference``."""
    track = scene.tracks[person]
    begin = track.start
    limit = round(TIME_FACTOR * max(track.duration, track.length / DEFAULT_MAX_SPEED), DECIMALS)
    end = begin + limit
    x_min, x_max, y_min, y_max = scene.extent()
    room = RoomSpec(x_min=round(x_min - ROOM_MARGIN, 3), x_max=round(x_max + ROOM_MARGIN, 3),
                    y_min=round(y_min - ROOM_MARGIN, 3), y_max=round(y_max + ROOM_MARGIN, 3))
    people: list[tuple[float, PedestrianSpec]] = []
    for other in scene.tracks.values():
        if other.person == person or other.end < begin or other.start > end:
            continue
        first = max(0, int(np.searchsorted(other.times, begin, side="right")) - 1)
        last = min(len(other.times), int(np.searchsorted(other.times, end, side="left")) + 1)
        if last - first < 2:
            continue
        samples = _samples(other.times[first:last] - begin, other.positions[first:last])
        spec = PedestrianSpec(start=samples[0][1:], goal=samples[-1][1:], track=samples)
        people.append((closest_approach(track, other), spec))
    if len(people) > MAX_PEDESTRIANS:
        people = sorted(people, key=lambda item: item[0])[:MAX_PEDESTRIANS]
    reference = _samples(track.times - begin, track.positions)
    heading = track.positions[1] - track.positions[0]
    return Scenario(name=f"{scene.name}-{person}", seed=seed, time_limit=limit, room=room,
                    robot=RobotSpec(start=reference[0][1:], goal=reference[-1][1:],
                                    start_theta=round(math.atan2(heading[1], heading[0]), DECIMALS)),
                    pedestrians=[spec for _, spec in people], pedestrian_model=REPLAY, reference=reference)


def scenarios_from_dataset(name: str, count: int, seed: int, root: Path | str = DATA) -> list[Scenario]:
    """``count`` episodes of scene ``name``, each a different eligible person's place, drawn by a
    generator seeded with ``seed`` (same seed, same scenarios)."""
    scene = load_scene(name, root)
    people = eligible(scene)
    if not 1 <= count <= len(people):
        raise ScenarioError(f"--count: {count} is not between 1 and {len(people)}, the people of {name} a "
                            f"robot can take the place of")
    drawn = np.random.default_rng(seed).choice(len(people), size=count, replace=False)
    return [replacement_scenario(scene, people[int(i)], seed) for i in drawn]
