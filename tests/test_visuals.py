"""The episode pictures: who drove and the global paths recorded per tick, the PNG's path band
and fallback marks, the animated GIF, and ``socnav run`` writing it."""

from __future__ import annotations

import json

import matplotlib.pyplot as plt
import numpy as np
import pytest
from PIL import Image

from services.global_planner.registry import make_replanner
from services.local_planner.expert.scalar import SFMExpert
from services.local_planner.fallback import FallbackPlanner
from services.stack.inprocess import run_episode
from services.tools import run_cmd
from shared.episode import animate_episode, draw_episode, frame_ticks, sigma_band, write_episode
from shared.errors import ConfigError, SocnavError
from shared.planning import Twist, WorldView
from shared.scenarios import parse

SCENE = {"name": "visuals", "time_limit": 3.0, "robot": {"start": [0.0, 0.0], "goal": [0.0, 6.0]},
         "obstacles": [{"center": [0.0, 1.6], "radius": 0.4}],
         "pedestrians": [{"start": [-2.0, 3.0], "goal": [2.0, 3.0]}]}


class HeadOn:
    """A 'learned' planner that drives straight at the goal, through the obstacle: the guard's
    collision check hands over to the SFM expert in front of it."""

    name = "head-on"

    def reset(self) -> None:
        pass

    def step(self, view: WorldView) -> Twist:
        d = view.goal - view.robot[:2]
        d = d / max(float(np.hypot(*d)), 1e-9) * 0.8
        return Twist(float(d[0]), float(d[1]), 0.0)


@pytest.fixture(scope="module")
def episode():
    scenario = parse(SCENE)[0]
    result = run_episode(scenario, FallbackPlanner(HeadOn(), SFMExpert()), global_planner=make_replanner("straight"))
    return scenario, result


def test_the_runner_records_who_drove_and_the_path(episode):
    scenario, result = episode
    drivers = result.info["drivers"]
    assert set(drivers) == {"head-on", "sfm"} and drivers["sfm"] > 0
    assert result.fallback_source == "sfm" and set(result.source_names) == set(drivers)
    assert result.sources[-1] == -1 and (result.sources[:-1] >= 0).all()
    assert len(result.fallback_ticks()) == drivers["sfm"]
    ticks = result.path_ticks
    assert ticks[0] == 0 and (np.diff(ticks) > 0).all() and len(result.paths) == len(result.path_sigmas) == len(ticks)
    for i, k in enumerate(ticks):  # each plan runs from where the robot was when it was made to the goal
        assert np.allclose(result.paths[i][[0, -1]], [result.robot[k, :2], scenario.robot.goal])
        assert result.path_at(int(k)) == i
    assert result.path_at(len(result.times) - 1) == len(ticks) - 1


def test_write_episode_stores_the_new_arrays_and_writes_png_and_gif(episode, tmp_path):
    scenario, result = episode
    write_episode(result, scenario, tmp_path, "head-on+sfm", gif=True)
    npz = np.load(tmp_path / "trajectory.npz")
    names = list(npz["source_names"])
    assert np.count_nonzero(npz["sources"] == names.index("sfm")) == result.info["drivers"]["sfm"]
    assert str(npz["fallback_source"]) == "sfm"
    assert np.array_equal(npz["path_ticks"], result.path_ticks)
    for i, (points, sigmas) in enumerate(zip(result.paths, result.path_sigmas)):
        n = npz["path_lengths"][i]
        assert n == len(points) and np.isnan(npz["paths"][i, n:]).all()
        assert np.array_equal(npz["paths"][i, :n], points) and np.array_equal(npz["path_sigmas"][i, :n], sigmas)
    assert (tmp_path / "trajectory.png").stat().st_size > 0
    with Image.open(tmp_path / "trajectory.gif") as gif:
        samples = len(result.times)
        assert gif.n_frames == (samples - 1 + 3) // 4 + 1  # every 4th sample and the last
        assert gif.size == (320, 448)


def test_the_png_marks_each_tick_the_fallback_drove(episode):
    scenario, result = episode
    fig, ax = plt.subplots()
    try:
        artists = draw_episode(ax, result, scenario)
        marked = artists["fallback"].get_offsets()
        assert len(marked) == result.info["drivers"]["sfm"]
        assert np.allclose(marked, result.robot[result.fallback_ticks(), :2])
        assert np.allclose(artists["path"].get_xydata(), result.paths[-1])
    finally:
        plt.close(fig)


def test_animation_frames_size_and_rate_follow_the_arguments(episode, tmp_path):
    scenario, result = episode
    count = animate_episode(result, scenario, tmp_path / "a.gif", fps=5.0, every=7, size=(4.0, 5.0), dpi=50)
    with Image.open(tmp_path / "a.gif") as gif:
        assert gif.n_frames == count == len(frame_ticks(len(result.times), 7))
        assert gif.size == (200, 250) and gif.info["duration"] == 200


def test_frame_ticks_take_every_nth_and_the_last():
    assert frame_ticks(10, 4) == [0, 4, 8, 9]
    assert frame_ticks(9, 4) == [0, 4, 8]
    with pytest.raises(ConfigError, match="every"):
        frame_ticks(10, 0)


def test_sigma_band_is_two_sigma_across_the_path():
    points = np.column_stack((np.zeros(5), np.linspace(0.0, 4.0, 5)))  # along +y: the normal is x
    sigmas = np.tile([0.1, 0.3], (5, 1))
    band = sigma_band(points, sigmas)
    assert band.shape == (10, 2)
    assert np.allclose(band[:5, 0], -0.2) and np.allclose(band[5:, 0], 0.2)
    assert np.allclose(band[:5, 1], points[:, 1]) and np.allclose(band[5:, 1], points[::-1, 1])
    assert sigma_band(points[:1], sigmas[:1]) is None


def test_socnav_run_writes_the_gif_unless_told_not_to(tmp_path):
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({**SCENE, "time_limit": 1.0}))
    for flags, out in (([], tmp_path / "with"), (["--no-gif"], tmp_path / "without")):
        args = run_cmd.build_parser("socnav run").parse_args(["--scenario", str(scene), "--out", str(out), *flags])
        assert run_cmd.run(args) == 0
        assert (out / "trajectory.png").is_file() and (out / "trajectory.gif").is_file() == (not flags)
    with Image.open(tmp_path / "with" / "trajectory.gif") as gif:
        ticks = json.loads((tmp_path / "with" / "metrics.json").read_text())["ticks"]
        assert gif.n_frames == len(frame_ticks(ticks + 1, 4))


def test_a_bad_rate_is_an_error_naming_it(episode, tmp_path):
    scenario, result = episode
    with pytest.raises(SocnavError, match="fps"):
        animate_episode(result, scenario, tmp_path / "a.gif", fps=0.0)
