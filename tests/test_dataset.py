"""The demonstration dataset format: build from episodes, save/load, select, validate."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from services.local_planner import registry
from services.stack.inprocess import run_episode
from shared import scenarios
from shared.dataset import DatasetError, Demonstrations, from_episode


def _episodes(family: str, count: int) -> list[Demonstrations]:
    parts = []
    for scenario in scenarios.generate(family, count, 9):
        result = run_episode(scenario, registry.make("sfm"))
        parts.append(from_episode(result.times, result.robot, result.twists, result.obstacles,
                                  result.pedestrians, scenario.robot.start, scenario.robot.goal,
                                  result.outcome.value, scenario.name, {"source": "test"}))
    return parts


def test_round_trip_select_and_phase(tmp_path):
    data = Demonstrations.concatenate(_episodes("paper", 2) + _episodes("crowd", 1))
    assert len(data) == 3 and data.obstacles.shape[1] == 1 and data.pedestrians.shape[1] >= 3
    assert np.all(data.pedestrians[: data.offsets[2], :, 2] == 0.0)
    path = tmp_path / "demos.npz"
    data.save(path)
    loaded = Demonstrations.load(path)
    assert loaded.meta["source"] == "test" and loaded.meta["format_version"] == 1
    np.testing.assert_allclose(loaded.robot, data.robot, atol=1e-5)
    assert list(loaded.outcome) == list(data.outcome)
    phase = loaded.phase()
    assert phase[0] == 0.0 and phase[loaded.offsets[1] - 1] == pytest.approx(1.0)
    assert np.all((phase >= 0) & (phase <= 1))
    second = loaded.select([1])
    assert len(second) == 1 and second.samples == loaded.offsets[2] - loaded.offsets[1]
    np.testing.assert_array_equal(second.robot, loaded.episode(1)["robot"])
    assert np.all(np.isfinite(loaded.commands))


def test_bad_files_are_refused_by_array_name(tmp_path):
    (good,) = _episodes("paper", 1)
    path = tmp_path / "d.npz"
    good.save(path)
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    broken = tmp_path / "missing.npz"
    with zipfile.ZipFile(broken, "w") as archive:
        for name, content in members.items():
            if name != "robot.npy":
                archive.writestr(name, content)
    with pytest.raises(DatasetError, match="robot: missing array"):
        Demonstrations.load(broken)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file")
    with pytest.raises(DatasetError, match="not a readable dataset"):
        Demonstrations.load(garbage)
    with pytest.raises(DatasetError, match="no such file"):
        Demonstrations.load(tmp_path / "nothing.npz")
    robot = good.robot.copy()
    robot[3, 0] = np.nan
    with pytest.raises(DatasetError, match="robot: must be finite"):
        Demonstrations(**{**good.__dict__, "robot": robot})
    with pytest.raises(DatasetError, match="offsets"):
        Demonstrations(**{**good.__dict__, "offsets": np.array([0, 5, 3])})
    meta = dict(np.load(path))
    meta["meta"] = np.array(json.dumps({"format_version": 99}))
    future = tmp_path / "future.npz"
    np.savez(future, **meta)
    with pytest.raises(DatasetError, match="format_version"):
        Demonstrations.load(future)


def test_the_room_is_kept_per_episode_and_older_files_get_the_default(tmp_path):
    from services.learning.collect import collect
    from services.learning.train_local import pairs

    suite = scenarios.generate("paper", 2, 31)
    small = suite[1].model_copy(update={"room": suite[1].room.model_copy(update={"x_min": -3.0, "x_max": 3.5})})
    data = collect([suite[0], small], engine="batch", progress=False, keep_failures=True)
    assert data.room.tolist() == [[-4.0, 4.0, -1.0, 14.0], [-3.0, 3.5, -1.0, 14.0]]
    data.save(tmp_path / "d.npz")
    loaded = Demonstrations.load(tmp_path / "d.npz")
    assert loaded.room.tolist() == data.room.tolist() and loaded.select([1]).room.tolist() == [[-3.0, 3.5, -1.0, 14.0]]
    u, _ = pairs(loaded, ("walls",))
    second = loaded.offsets[1]
    x = loaded.robot[second:, 0].astype(np.float64)
    np.testing.assert_allclose(u[second:, 0], np.clip(x + 3.0, 0.0, 2.0), atol=1e-6)   # wall at x = -3 there
    np.testing.assert_allclose(u[:second, 0], np.clip(loaded.robot[:second, 0] + 4.0, 0.0, 2.0), atol=1e-6)
    with np.load(tmp_path / "d.npz") as npz:
        arrays = {name: npz[name] for name in npz.files if name != "room"}
    np.savez(tmp_path / "old.npz", **arrays)
    assert Demonstrations.load(tmp_path / "old.npz").room.tolist() == [[-4.0, 4.0, -1.0, 14.0]] * 2
    with pytest.raises(DatasetError, match="room"):
        Demonstrations(**{**loaded.__dict__, "room": np.array([[1.0, 0.0, 0.0, 1.0]] * 2)})
