"""Replay and the golden recorded sessions (recordings/): a planner fed a recording's inputs, in its
core and over Zenoh through ``socnav replay``, gives the expected cmd_vel per tick and metrics.

Tolerances (from each .expected.json): cmd_vel within 1e-6 m/s and rad/s per tick, metrics within
1e-6 absolute or relative, outcome and tick count exact.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.local_planner.registry import make
from services.recorder.core import NS, RecorderCore, read_recording
from services.recorder.episodes import episode_arrays, planner_commands, split_episodes
from services.recorder.replay import replay, schedule, select
from services.stack.inprocess import run_episode
from services.tools.demos_cmd import demonstrations_from_recordings
from shared import keys
from shared.bus import Bus, ZenohOptions
from shared.dataset import Demonstrations
from shared.metrics import episode_metrics
from shared.messages import RobotState
from shared.outcomes import Outcome
from shared.scenarios import parse

from conftest import REPO, free_port

RECORDINGS = REPO / "recordings"
GOLDENS = sorted(p.name.removesuffix(".expected.json") for p in RECORDINGS.glob("*.expected.json"))
ROBOT = keys.RobotKeys()


def _golden(name: str):
    expected = json.loads((RECORDINGS / f"{name}.expected.json").read_text())
    episodes = split_episodes(read_recording(RECORDINGS / f"{name}.mcap"))
    assert len(episodes) == 1
    return expected, episodes[0]


def assert_commands(got: dict[int, tuple], expected: dict) -> None:
    tol = expected["tolerances"]["cmd_vel_abs"]
    want = np.array(expected["cmd_vel"])
    assert sorted(got) == list(range(len(want))), "one command per tick"
    have = np.array([got[k] for k in range(len(want))])
    error = np.abs(have - want).max(axis=1)
    bad = np.flatnonzero(error > tol)
    assert not len(bad), (f"cmd_vel differs from the golden at {len(bad)} of {len(want)} ticks, first at tick "
                          f"{bad[0]}: {have[bad[0]].tolist()} != {want[bad[0]].tolist()} (tolerance {tol})")


def assert_metrics(got: dict, expected: dict) -> None:
    tol = expected["tolerances"]
    for key, want in expected["metrics"].items():
        have = got[key]
        if isinstance(want, str) or want is None:
            assert have == want, key
        else:
            assert math.isclose(have, want, rel_tol=tol["metrics_rel"], abs_tol=tol["metrics_abs"]), \
                f"{key}: {have} != {want}"


def test_goldens_exist_and_are_small():
    assert len(GOLDENS) >= 3
    for name in GOLDENS:
        assert (RECORDINGS / f"{name}.mcap").stat().st_size < 1 << 20


@pytest.mark.parametrize("name", GOLDENS)
def test_planner_core_on_recorded_inputs_gives_the_golden_commands(name):
    expected, episode = _golden(name)
    assert_commands(planner_commands(episode, make(expected["planner"])), expected)
    recorded = {k: (c.vx, c.vy, c.omega) for k, c in episode.commands.items()}
    assert_commands(recorded, expected)


@pytest.mark.parametrize("name", GOLDENS)
def test_episode_metrics_match_the_golden(name):
    """From the recording (what happened) and re-run in process (what the planner does now)."""
    expected, episode = _golden(name)
    scenario = parse(expected["scenario"])[0]
    arrays = episode_arrays(episode)
    recorded = episode_metrics(arrays["times"], arrays["robot"], arrays["pedestrians"], arrays["obstacles"],
                               Outcome(episode.outcome), scenario.robot.goal)
    assert episode.outcome == expected["outcome"] and len(arrays["times"]) - 1 == expected["ticks"]
    assert_metrics(recorded, expected)
    rerun = run_episode(scenario, make(expected["planner"]), dt=expected["dt"])
    assert rerun.outcome.value == expected["outcome"] and len(rerun.times) - 1 == expected["ticks"]
    assert_metrics(rerun.metrics, expected)


def test_replay_over_zenoh_to_a_local_planner_process(processes):
    """``socnav replay`` drives a real local-planner process through the recorded ticks."""
    name = "crowd-3" if "crowd-3" in GOLDENS else GOLDENS[0]
    expected, _ = _golden(name)
    test_endpoint, replay_endpoint = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    base = ["--mode", "peer", "--no-multicast"]
    got: dict[int, tuple] = {}
    lock = threading.Lock()
    with Bus.open(ZenohOptions(mode="peer", listen=[test_endpoint], multicast=False)) as bus:
        from shared.messages import VelocityCommand

        def on_command(_key, message):
            with lock:
                got.setdefault(message.seq, (message.vx, message.vy, message.omega))

        bus.subscribe(ROBOT.cmd_vel, VelocityCommand, on_command)
        planner = processes.socnav("--log-level", "WARNING", "local-planner", "--planner", expected["planner"],
                                   "--timing", "auto", *base, "--connect", test_endpoint, "--connect", replay_endpoint)
        player = processes.socnav("--log-level", "WARNING", "replay", str(RECORDINGS / f"{name}.mcap"), "--max-rate",
                                  "--exclude", ROBOT.cmd_vel, "--await-key", ROBOT.cmd_vel, "--wait-for",
                                  "local-planner", *base, "--listen", replay_endpoint, "--connect", test_endpoint)
        out, err = player.communicate(timeout=60)
        assert player.returncode == 0, err[-2000:]
        report = json.loads(out.strip().splitlines()[-1])
        assert report["ticks_awaited"] == expected["ticks"]
        time.sleep(0.2)
        assert planner.poll() is None
    with lock:
        assert_commands(dict(got), expected)


def _timed_recording(tmp_path, gaps_s: list[float]) -> Path:
    path = tmp_path / "timed.mcap"
    with open(path, "wb") as stream:
        core = RecorderCore(stream)
        t = 1_700_000_000 * NS
        for seq, gap in enumerate([0.0, *gaps_s]):
            t += int(gap * NS)
            message = RobotState(stamp=seq * 0.05, seq=seq, x=0.0, y=0.0, theta=0.0, vx=0.0, vy=0.0, omega=0.0)
            core.add(ROBOT.state, message.to_msgpack(), t)
            core.add(ROBOT.cmd_vel if seq % 2 else "socnav/other/state", message.to_msgpack(), t)
        core.finish()
    return path


def test_schedule_scales_log_time_gaps_and_select_filters_keys(tmp_path):
    records = read_recording(_timed_recording(tmp_path, [0.1, 0.3, 0.2]))
    chosen = select(records, "socnav/robotino/**", [ROBOT.cmd_vel])
    assert [r.topic for r in chosen] == [ROBOT.state] * 4
    assert schedule(chosen, 2.0) == pytest.approx([0.0, 0.05, 0.2, 0.3])
    assert schedule(chosen, None) == [0.0] * 4
    assert len(select(records)) == 8


def test_replay_keeps_the_recorded_timing_scaled_by_the_rate(tmp_path, zenoh_endpoint):
    records = select(read_recording(_timed_recording(tmp_path, [0.2] * 5)), ROBOT.state)
    arrivals = []
    with Bus.open(ZenohOptions(mode="peer", listen=[zenoh_endpoint], multicast=False)) as listener, \
            Bus.open(ZenohOptions(mode="peer", connect=[zenoh_endpoint], multicast=False)) as player:
        listener.subscribe(ROBOT.state, RobotState, lambda _k, m: arrivals.append((m.seq, time.monotonic())))
        time.sleep(0.5)
        stats = replay(player, records, 2.0, threading.Event())
        time.sleep(0.2)
    assert stats.published == 6 and [seq for seq, _ in arrivals] == list(range(6))
    times = np.array([t for _, t in arrivals])
    gaps = np.diff(times)
    # the schedule is absolute, so one late sample does not shift the rest: the span is tight,
    # single gaps may carry a loaded machine's scheduling jitter
    assert times[-1] - times[0] == pytest.approx(0.5, abs=0.05), gaps
    assert np.all(np.abs(gaps - 0.1) < 0.07), gaps


def test_demonstrations_from_a_recording_equal_the_in_process_episode(tmp_path):
    name = "paper-11" if "paper-11" in GOLDENS else GOLDENS[0]
    expected, _ = _golden(name)
    dataset = demonstrations_from_recordings([RECORDINGS / f"{name}.mcap"], outcomes=None)
    dataset.save(tmp_path / "d.npz")
    loaded = Demonstrations.load(tmp_path / "d.npz")
    result = run_episode(parse(expected["scenario"])[0], make("sfm"), dt=expected["dt"])
    assert len(loaded) == 1 and loaded.samples == len(result.times)
    np.testing.assert_array_equal(loaded.robot, result.robot.astype(np.float32))
    np.testing.assert_array_equal(loaded.commands[:-1], result.twists[:-1].astype(np.float32))
    np.testing.assert_array_equal(loaded.obstacles, result.obstacles.astype(np.float32))
    assert loaded.outcome[0] == expected["outcome"] and loaded.scenario[0] == name
    np.testing.assert_array_equal(loaded.goal[0], np.float32(expected["scenario"]["robot"]["goal"]))
