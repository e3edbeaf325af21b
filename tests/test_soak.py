"""The soak: the realtime episode stack (router, sim, 50 pedestrians, the sfm local planner, the
recorder) for 10 minutes of wall time. Every service's resident memory (``VmRSS``) stays within
10 % of its level at minute 2 (the sim's episode record spills to disk beyond two chunks of
ticks), every control tick gets a fresh command, and the recording is complete and valid. Slow: run it deliberately (``python -m pytest tests/test_soak.py -m slow -s``);
``SOCNAV_SOAK_SECONDS`` shortens it while working on it."""

from __future__ import annotations

import json
import os
import signal
import statistics
import time
from pathlib import Path

import pytest

from services.recorder.core import read_recording
from services.stack.launch import load_stack, program_launch
from services.stack.processes import kill_group
from shared import keys
from shared.messages import RobotState, VelocityCommand, decode_any
from shared.scenarios import parse, save

SOAK_SECONDS = float(os.environ.get("SOCNAV_SOAK_SECONDS", "600"))
BASELINE_AT = min(120.0, SOAK_SECONDS / 5)  # RSS is compared from here (allocators settle first)
SAMPLE_EVERY = 5.0
RSS_GROWTH = 0.10
CREEP = 0.005  # m/s: the robot barely moves, so it never reaches the crowd or its goal in the soak
ROBOT = keys.RobotKeys()


def soak_scenario(time_limit: float):
    """50 pedestrians walking loops across the far half of the room; the robot at the near end."""
    peds = []
    for row in range(5):
        for col in range(10):
            x = -3.4 + 0.75 * col if row % 2 == 0 else 3.4 - 0.75 * col
            y = 6.0 + 1.6 * row
            peds.append({"start": [x, y], "goal": [-x, y + 0.6], "loop": True, "speed": 0.8 + 0.05 * (col % 5)})
    return parse({"name": "soak", "time_limit": time_limit, "robot": {"start": [0.0, 0.0], "goal": [0.0, 13.0]},
                  "pedestrians": peds})[0]


def vm_rss_kb(pid: int) -> int:
    """The resident set size of a process, kB, from /proc/PID/status."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for pid {pid}")


def _level(samples: list[tuple[float, int]], start: float, end: float) -> float:
    """The median RSS of the samples taken between start and end s."""
    window = [rss for t, rss in samples if start <= t <= end]
    assert window, f"no RSS sample between {start} and {end} s"
    return statistics.median(window)


@pytest.mark.slow
@pytest.mark.timeout(SOAK_SECONDS + 600)
def test_ten_minutes_of_the_realtime_stack_stay_flat(tmp_path):
    scenario_file = tmp_path / "soak.json"
    scenario = soak_scenario(SOAK_SECONDS + 300.0)
    save([scenario], scenario_file)
    recording, out = tmp_path / "soak.mcap", tmp_path / "episode"
    params = {"scenario": str(scenario_file), "planner": "sfm", "timing": "realtime",
              "recording": str(recording), "out": str(out)}
    load_before = os.getloadavg()
    deadline = time.monotonic() + SOAK_SECONDS + 300.0
    with program_launch(load_stack("episode"), params, tmp_path / "logs", log_level="WARNING",
                        extra={"local-planner": ["--max-speed", str(CREEP)]}) as run:
        run.start(deadline)
        children = dict(run.children)
        samples: dict[str, list[tuple[float, int]]] = {name: [] for name in children}
        loads = []
        start = time.monotonic()
        while (now := time.monotonic() - start) < SOAK_SECONDS:
            dead = {name: child.returncode for name, child in children.items() if child.poll() is not None}
            assert not dead, f"exited during the soak: {dead}\n" + "\n".join(run.tail(n) for n in dead)
            for name, child in children.items():
                samples[name].append((now, vm_rss_kb(child.pid)))
            loads.append(os.getloadavg()[0])
            time.sleep(SAMPLE_EVERY)  # the sampling period of the soak, not a wait for anything
        kill_group(children["sim"], signal.SIGTERM)  # the episode ends as if stopped: metrics, events, file
        reports = run.finish(deadline)

    rss = {name: {"baseline_mb": _level(s, BASELINE_AT - 30, BASELINE_AT + 30) / 1024,
                  "end_mb": _level(s, SOAK_SECONDS - 60, SOAK_SECONDS) / 1024,
                  "max_mb": max(kb for _, kb in s) / 1024} for name, s in samples.items()}
    metrics = json.loads((out / "metrics.json").read_text())
    for name, figures in rss.items():
        figures["growth"] = figures["end_mb"] / figures["baseline_mb"] - 1.0
    stats = metrics["stats"]
    records = read_recording(recording, seeking=True, validate_crcs=True)
    states = {decode_any(r.payload).seq for r in records if r.topic == ROBOT.state}
    commands = {decode_any(r.payload).seq for r in records if r.topic == ROBOT.cmd_vel}
    unanswered = sorted(states - commands - {max(states)})  # the last state came as the sim stopped
    report = reports["recorder"]
    figures = {"seconds": SOAK_SECONDS, "load_before": load_before, "load_median": statistics.median(loads),
               "load_max": max(loads), "cpus": os.cpu_count(), "rss": rss, "ticks": stats["ticks"],
               "sim_wall_s": metrics["wall_time"], "overruns": stats["overruns"], "watchdog_stops": stats["watchdog_stops"],
               "states_recorded": len(states), "unanswered": len(unanswered),
               "unanswered_first": unanswered[:20], "written": report["written"],
               "dropped": report["dropped"], "outcome": metrics["outcome"]}
    print("SOAK", json.dumps(figures, indent=1))

    for name, figure in rss.items():
        assert abs(figure["growth"]) <= RSS_GROWTH, f"{name}: RSS {figure}"
    assert metrics["outcome"] == "stopped", "the episode ended before the soak did"
    assert metrics["wall_time"] >= SOAK_SECONDS - 60 and stats["ticks"] >= 0.98 * metrics["wall_time"] / metrics["dt"], \
        "the sim fell behind the wall clock"
    assert stats["watchdog_stops"] == 0, "a tick went without a fresh command"
    assert report["dropped"] == 0 and report["written"] == len(records)
    assert len(states) >= stats["ticks"], "states missing from the recording"
    # a state the planner skipped (it answers the newest) is a missed control tick; the bench's p99
    # allows 1 % of commands to be late, none to be missing for long (watchdog_stops above)
    assert len(unanswered) <= 0.01 * len(states), f"{len(unanswered)} states never answered: {unanswered[:20]}"
    assert all(type(decode_any(r.payload)) in (RobotState, VelocityCommand) for r in records
               if r.topic in (ROBOT.state, ROBOT.cmd_vel))
