"""The episode record of the sim node spills to disk: the same result as one held in memory, and
the memory it holds stays bounded however long the episode runs."""

from __future__ import annotations

import numpy as np
import pytest

from shared.episode import EpisodeRecorder
from shared.outcomes import Outcome
from shared.planning import WorldView
from shared.scenarios import parse


def _scenario(obstacles: int = 1):
    return parse({"name": "record", "time_limit": 600.0, "robot": {"start": [0.0, 0.0], "goal": [0.0, 10.0]},
                  "obstacles": [{"center": [2.0, 5.0], "radius": 0.4}][:obstacles],
                  "pedestrians": [{"start": [-3.0, 4.0], "goal": [3.0, 4.0]}, {"start": [3.0, 6.0], "goal": [-3.0, 6.0]}]})[0]


def _record(recorder: EpisodeRecorder, ticks: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    obstacles = len(recorder.scenario.obstacles)
    for k in range(ticks):
        view = WorldView(time=0.05 * k, robot=rng.normal(size=6), goal=np.array([0.0, 10.0]),
                         pedestrians=rng.normal(size=(2, 5)), obstacles=rng.normal(size=(obstacles, 5)),
                         room=np.array([-5.0, 5.0, -1.0, 11.0]))
        assert recorder.add(view) == k
        recorder.command(k, rng.normal(size=3), rng.normal(size=3))
        recorder.source(k, "vo" if k % 7 == 0 else "cnp-crowd")
        if k % 500 == 0:
            recorder.path(k, rng.normal(size=(4, 2)), rng.uniform(size=(4, 2)))


@pytest.mark.parametrize("obstacles", [1, 0])
@pytest.mark.parametrize("ticks", [1, EpisodeRecorder.SPILL_CHUNK * 2, EpisodeRecorder.SPILL_CHUNK * 5 + 17])
def test_a_spilled_record_gives_the_result_of_one_in_memory(ticks, obstacles):
    scenario = _scenario(obstacles)
    held, spilled = EpisodeRecorder(scenario, 100), EpisodeRecorder(scenario, 100, spill=True)
    _record(held, ticks, seed=3)
    _record(spilled, ticks, seed=3)
    a, b = held.result(Outcome.SUCCESS), spilled.result(Outcome.SUCCESS)
    for name in ("times", "robot", "pedestrians", "obstacles", "commands", "twists", "sources", "path_ticks"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert len(b.times) == ticks and a.source_names == b.source_names == (("vo", "cnp-crowd") if ticks > 1 else ("vo",))
    assert a.metrics == b.metrics
    assert all(np.array_equal(p, q) for p, q in zip(a.paths, b.paths)) and len(a.paths) == len(b.paths)


def test_the_spilling_record_holds_two_chunks_however_long_the_episode():
    recorder = EpisodeRecorder(_scenario(), 100, spill=True)
    _record(recorder, EpisodeRecorder.SPILL_CHUNK * 9, seed=1)
    assert all(len(array) == 2 * EpisodeRecorder.SPILL_CHUNK for array in recorder._arrays.values())
    with pytest.raises(IndexError, match="already spilled"):
        recorder.command(0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    recorder.command(recorder.count - 1, (1.0, 0.0, 0.0), (1.0, 0.0, 0.0))  # the newest ticks stay writable
    assert recorder.result(Outcome.TIMEOUT).commands[-1][0] == 1.0
