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
from types import SimpleNamespace

import numpy as np
import pytest

from helpers import QUIET, REPO, Collector, connect_flags, wait_until
from services.local_planner.registry import make
from services.recorder import replay as replay_module
from services.recorder.core import NS, RecorderCore, read_recording
from services.recorder.episodes import episode_arrays, planner_commands, split_episodes
from services.recorder.replay import replay, schedule, select
from services.stack.inprocess import run_episode
from services.tools.demos_cmd import demonstrations_from_recordings
from shared import keys
from shared.dataset import Demonstrations
from shared.messages import RobotState, VelocityCommand
from shared.metrics import episode_metrics
from shared.outcomes import Outcome
from shared.scenarios import parse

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
    """The planner fed the recorded inputs, and the whole episode re-run in process (its own
    simulated inputs), both give the golden commands."""
    expected, episode = _golden(name)
    assert_commands(planner_commands(episode, make(expected["planner"])), expected)
    rerun = run_episode(parse(expected["scenario"])[0], make(expected["planner"]), dt=expected["dt"])
    assert_commands({k: tuple(c) for k, c in enumerate(rerun.commands[:-1])}, expected)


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


def test_replay_over_zenoh_to_a_local_planner_process(processes, zenoh_hub):
    """``socnav replay`` drives a real local-planner process through the recorded ticks."""
    name = "crowd-3" if "crowd-3" in GOLDENS else GOLDENS[0]
    expected, _ = _golden(name)
    bus, endpoint = zenoh_hub
    commands = Collector(bus, ROBOT.cmd_vel, VelocityCommand)
    planner = processes.socnav(*QUIET, "local-planner", "--planner", expected["planner"], "--timing", "auto",
                               *connect_flags(endpoint))
    player = processes.socnav(*QUIET, "replay", str(RECORDINGS / f"{name}.mcap"), "--max-rate",
                              "--exclude", ROBOT.cmd_vel, "--await-key", ROBOT.cmd_vel, "--wait-for",
                              "local-planner", *connect_flags(endpoint))
    assert processes.exit_code(player, 300) == 0, player.stderr.read()[-2000:]
    report = json.loads(player.stdout.read().strip().splitlines()[-1])
    assert report["ticks_awaited"] == expected["ticks"]

    def first_per_seq() -> dict[int, tuple]:
        got: dict[int, tuple] = {}
        for message in commands.messages():
            got.setdefault(message.seq, (message.vx, message.vy, message.omega))
        return got
    assert wait_until(lambda: len(first_per_seq()) >= expected["ticks"], 30.0)
    assert planner.poll() is None
    assert_commands(first_per_seq(), expected)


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


class _FakeClock:
    """Stands in for the replay module's clock and stop event: waiting advances the time."""

    def __init__(self) -> None:
        self.now = 100.0

    def monotonic(self) -> float:
        return self.now

    def wait(self, delay: float) -> bool:
        self.now += delay
        return False

    def is_set(self) -> bool:
        return False


def _fake_bus(clock: _FakeClock, published: list, late: dict[int, float]):
    """A bus whose publishers log (clock time, payload); publish number i takes late[i] s."""
    def put(payload) -> None:
        published.append((clock.now, payload))
        clock.now += late.get(len(published) - 1, 0.0)
    publisher = SimpleNamespace(put=put, undeclare=lambda: None)
    return SimpleNamespace(session=SimpleNamespace(declare_publisher=lambda *a, **k: publisher))


def test_replay_keeps_the_recorded_timing_scaled_by_the_rate(tmp_path, monkeypatch):
    """Rate 2 halves the recorded 0.2 s gaps; the schedule is absolute, so a publish that takes
    0.25 s delays only the samples due during it, not the rest."""
    records = select(read_recording(_timed_recording(tmp_path, [0.2] * 5)), ROBOT.state)
    clock = _FakeClock()
    monkeypatch.setattr(replay_module, "time", clock)
    published: list = []
    stats = replay(_fake_bus(clock, published, {1: 0.25}), records, 2.0, clock)
    assert stats.published == 6 and [p for _, p in published] == [r.payload for r in records]
    offsets = [t - published[0][0] for t, _ in published]
    assert offsets == pytest.approx([0.0, 0.1, 0.35, 0.35, 0.4, 0.5], abs=1e-9)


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


def _records(messages: list[tuple[str, object]]) -> list:
    """Recorded rows in the given arrival order (log times 1, 2, ...)."""
    from services.recorder.core import Recorded
    return [Recorded(topic, i + 1, int(message.stamp * NS), message.to_msgpack())
            for i, (topic, message) in enumerate(messages)]


def _tick(k: int, dt: float = 0.05) -> list[tuple[str, object]]:
    from shared.messages import Goal
    stamp = k * dt
    return [(ROBOT.goal, Goal(stamp=stamp, seq=k, x=0.0, y=10.0)),
            (ROBOT.state, RobotState(stamp=stamp, seq=k, x=0.0, y=0.1 * k, theta=0.0, vx=0.0, vy=0.5, omega=0.0))]


def test_the_final_state_logged_after_the_outcome_stays_in_its_episode():
    """Keys of different QoS are not ordered with each other: the sim publishes its final state and
    then the outcome, and the recorder may log them the other way round (seen in a secure realtime
    run). The late state belongs to the ended episode; the next episode's first ticks do not."""
    from shared.messages import EpisodeEvent
    started = EpisodeEvent(stamp=0.0, seq=0, kind="started", scenario="a")
    success = EpisodeEvent(stamp=3 * 0.05, seq=1, kind="success", scenario="a")
    again = EpisodeEvent(stamp=0.0, seq=2, kind="started", scenario="b")
    timeout = EpisodeEvent(stamp=0.05, seq=3, kind="timeout", scenario="b")
    early = [m for k in range(3) for m in _tick(k)]
    final = _tick(3)
    arrival = ([(ROBOT.events, started), *early, (ROBOT.events, success), *final[1:], *_tick(0)[:1], *final[:1],
                (ROBOT.events, again), *_tick(0)[1:], *_tick(1), (ROBOT.events, timeout)])
    episodes = split_episodes(_records(arrival))
    assert [(e.scenario, e.outcome) for e in episodes] == [("a", "success"), ("b", "timeout")]
    assert episodes[0].seqs == [0, 1, 2, 3] and sorted(episodes[0].goals) == [0, 1, 2, 3]
    assert episodes[1].seqs == [0, 1] and sorted(episodes[1].goals) == [0, 1]
    assert episodes[0].states[3].y == pytest.approx(0.3)


def test_a_recording_whose_pedestrians_re_sent_seq_k_reads_as_the_same_episode():
    """Recordings made while the pedestrians answered tick k with seq k again and seq k+1
    (``tests/data/crowd-3-resend.mcap``, the crowd-3 golden as it was recorded then) hold every seq
    but the last twice; they read as the same episode as the golden of one message per answer."""
    old = read_recording(Path(__file__).parent / "data" / "crowd-3-resend.mcap")
    new = read_recording(RECORDINGS / "crowd-3.mcap")

    def seqs(records) -> list[int]:
        return sorted(s for s in (r.decode().seq for r in records if r.topic == keys.PEDESTRIANS) if s > 0)
    assert len(seqs(old)) == 2 * len(set(seqs(old))) - 1 and len(seqs(new)) == len(set(seqs(new)))
    (before,), (after,) = split_episodes(old), split_episodes(new)
    then, now = episode_arrays(before), episode_arrays(after)
    assert set(then) == set(now)
    for name in now:  # the two were recorded at different commits: the crowd's last bits differ
        np.testing.assert_allclose(then[name], now[name], rtol=0, atol=1e-9, err_msg=name)


def test_replay_waits_for_the_last_ticks_answer_before_what_follows_the_outcome():
    """Awaiting answers, the replay holds back what was logged after the sim's outcome event (here
    the pedestrians' seq 0 of their reset) until the last tick is answered: a planner still on that
    tick would otherwise see the next episode's seq 0 first and drop its tick's inputs."""
    from shared.messages import ClockTick, EpisodeEvent, Pedestrians, VelocityCommand

    tick = ClockTick(stamp=0.05, seq=1, tick=1, dt=0.05, mode="lockstep")
    outcome = EpisodeEvent(stamp=0.1, seq=1, kind="timeout", scenario="a")
    reset = Pedestrians(stamp=0.0, seq=0, pedestrians=())
    records = _records([*_tick(1), (keys.CLOCK, tick), (ROBOT.events, outcome), (keys.PEDESTRIANS, reset)])
    handlers, published = [], []
    answered = threading.Event()

    def answer() -> None:
        time.sleep(0.3)
        payload = VelocityCommand(stamp=0.05, seq=1, vx=0.0, vy=0.0, omega=0.0, source="sfm").to_msgpack()
        answered.set()
        for handler in handlers:
            handler(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload)))

    def put(payload) -> None:
        published.append((payload, answered.is_set()))
        if payload == records[2].payload:
            threading.Thread(target=answer, daemon=True).start()
    publisher = SimpleNamespace(put=put, undeclare=lambda: None)
    bus = SimpleNamespace(session=SimpleNamespace(declare_publisher=lambda *a, **k: publisher,
                                                  declare_subscriber=lambda _expr, handler: handlers.append(handler)))
    stats = replay(bus, records, None, threading.Event(), await_keys=[ROBOT.cmd_vel], await_timeout=5.0)
    assert [p for p, _ in published] == [r.payload for r in records] and stats.ticks_awaited == 1
    assert [after for _, after in published] == [False, False, False, True, True]
