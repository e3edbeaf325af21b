"""Hostile input on every key the services read, from another process (``socnav fuzz``), with the
whole stack live in realtime: no service crashes, nothing non-finite or over the limits reaches
the wheels, and every refused payload is counted, by key and kind, on the service's status key
(``socnav/status/<service>``) and in its log, exactly as many as the fuzzer's own decoding says.

The default run sends 1,000 payloads per key; the full one (slow) 10,000 with the learned
planners. Both print their counts."""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time

import numpy as np
import pytest

from helpers import Collector, connect_flags, wait_until
from services.recorder.core import read_envelope
from services.sim.kinematics import RobotinoKinematics
from services.stack.launch import load_stack
from services.tools.fuzz_cmd import CATEGORIES, SOURCE, Fuzzer, base_messages, expected_kind
from shared import keys
from shared.errors import DecodeError
from shared.messages import MESSAGE_TYPES, RobotState, ServiceStatus, VelocityCommand, decode_any
from shared.planning import DEFAULT_MAX_OMEGA, DEFAULT_MAX_SPEED
from shared.scenarios import parse, save

ROBOT = keys.RobotKeys()
LOG = ("--log-level", "WARNING")
SERVICES = ("sim", "pedestrians", "local-planner", "global-planner", "recorder")
STALL_TAIL = 100
"""Payloads still to come when the stalling test stops the planner."""
SETTLED = 8
"""Statuses (one a second) of every service with unchanged counts before the counting is over."""


def _scenario(path) -> None:
    """A big room, so nothing the fuzzer makes the robot do ends the episode during the run."""
    save(parse({"name": "hostile", "time_limit": 900.0,
                "room": {"x_min": -50, "x_max": 50, "y_min": -50, "y_max": 50},
                "robot": {"start": [0.0, 0.0], "goal": [0.0, 40.0]},
                "obstacles": [{"center": [20.0, 20.0], "radius": 0.5}],
                "pedestrians": [{"start": [-40.0, -40.0], "goal": [-45.0, -45.0]},
                                {"start": [40.0, -40.0], "goal": [45.0, -45.0], "speed": 1.0}]}), path)


def _newest(statuses: Collector) -> dict[str, ServiceStatus]:
    newest: dict[str, ServiceStatus] = {}
    for status in statuses.messages():
        newest[status.service] = status
    return newest


def _counts(status: ServiceStatus) -> dict[str, tuple[int, dict[str, int]]]:
    return {item.key: (item.rejected, {r.kind: r.count for r in item.rejections}) for item in status.inputs}


def _minus(after: tuple[int, dict], before: tuple[int, dict]) -> tuple[int, dict]:
    kinds = {kind: count - before[1].get(kind, 0) for kind, count in after[1].items()}
    return after[0] - before[0], {kind: count for kind, count in kinds.items() if count}


def _expected(service: str, key: str, report: dict) -> tuple[int, dict]:
    entry = report["keys"][key]
    if service == "recorder":
        return entry["recorder_rejected"], None
    return entry["expected_rejected"], entry["expected_kinds"]


def run_hostile(processes, zenoh_hub, tmp_path, count: int, local: str, global_: str,
                sources: tuple[str, ...]) -> dict:
    """The stack live, ``socnav fuzz --count COUNT`` against it, every check; returns the figures.
    ``sources`` are the planner's command sources (the fuzzer's commands say ``fuzz``)."""
    assert SOURCE not in sources
    _scenario(tmp_path / "s.json")
    bus, endpoint = zenoh_hub
    connect = connect_flags(endpoint)
    realtime = ("--timing", "realtime")
    alive: set[str] = set()
    bus.watch_liveliness(keys.ALIVE_ALL, lambda key, up: up and alive.add(key.rsplit("/", 1)[-1]))
    statuses = Collector(bus, keys.STATUS_ALL, ServiceStatus)
    commands = Collector(bus, ROBOT.cmd_vel, VelocityCommand)
    states = Collector(bus, ROBOT.state, RobotState)
    scenario = str(tmp_path / "s.json")
    children = {
        "sim": processes.socnav(*LOG, "sim", "--scenario", scenario, *realtime, "--participants", "",
                                "--answers", "", "--out", str(tmp_path / "episode"), *connect),
        "pedestrians": processes.socnav(*LOG, "pedestrians", "--scenario", scenario, *realtime, *connect),
        "local-planner": processes.socnav(*LOG, "local-planner", "--planner", local, *realtime, *connect),
        "global-planner": processes.socnav(*LOG, "global-planner", "--planner", global_, *realtime, *connect),
        "recorder": processes.socnav(*LOG, "recorder", "--out", str(tmp_path / "hostile.mcap"), *connect),
    }
    participants = set(SERVICES) - {"sim"}
    assert wait_until(lambda: participants <= alive, 90.0), f"not alive: {participants - alive}"
    assert commands.wait_for(lambda m: m.source in sources, 60.0), "the planner never drove"
    assert wait_until(lambda: set(SERVICES) <= set(_newest(statuses)), 30.0), "a service publishes no status"
    before = {name: _counts(status) for name, status in _newest(statuses).items()}

    # an outsider's client session through the router, connected until the counts are read: a session
    # that closes takes along what Zenoh still had queued for a slow peer (the test below)
    fuzzer = processes.socnav("fuzz", "--seed", "2026", "--count", str(count), "--linger", "inf",
                              "--mode", "client", "--connect", endpoint, "--no-multicast")
    report = json.loads(processes.lines(fuzzer, 1, timeout=60 + count * 0.1)[0])

    def since_fuzz() -> dict:
        """Per service and key (rejected, kinds) since the fuzzer started."""
        newest = _newest(statuses)
        return {name: {key: _minus(counts[key], before[name].get(key, (0, {}))) for key in report["keys"]
                       if key in (counts := _counts(newest[name]))} for name in SERVICES}

    def exact(got: dict) -> bool:
        return all(rejected == _expected(name, key, report)[0] and kinds == (_expected(name, key, report)[1]
                                                                            or kinds)
                   for name in SERVICES for key, (rejected, kinds) in got[name].items())

    def status_seqs() -> dict[str, int]:
        return {name: status.seq for name, status in _newest(statuses).items()}

    # settled: the counts did not change over SETTLED fresh statuses of every service (a service
    # whose statuses stop coming is still catching up behind a held link, not done)
    seen = {"got": since_fuzz(), "unchanged_since": status_seqs()}

    def settled() -> bool:
        now, seqs = since_fuzz(), status_seqs()
        if now != seen["got"]:
            seen.update(got=now, unchanged_since=seqs)
            return False
        return exact(now) or all(seqs[name] - seen["unchanged_since"][name] >= SETTLED for name in SERVICES)

    wait_until(lambda: exact(seen["got"]) or settled(), 60.0 + count * 0.02, 0.5)
    got = seen["got"]
    newest = _newest(statuses)
    for name in SERVICES:
        for key, (rejected, kinds) in got[name].items():
            want, want_kinds = _expected(name, key, report)
            assert rejected == want, (f"{name}: {key}: {rejected} of {want} bad payloads counted; "
                                      f"its log:\n{processes.text(children[name])[-3000:]}")
            if want_kinds is not None:
                assert kinds == want_kinds, f"{name}: {key}: rejected by kind {kinds}, the fuzzer made {want_kinds}"
    for name in SERVICES:
        assert children[name].poll() is None, f"{name} crashed: {processes.text(children[name])[-2000:]}"
    os.killpg(fuzzer.pid, signal.SIGTERM)
    assert processes.exit_code(fuzzer) == 0, processes.text(fuzzer)[-2000:]

    # every key each service reads (as its stack entry says) was fuzzed and is on its status key
    stack = load_stack("episode")
    for name in SERVICES:
        reads = stack.keys_of(name)[0]
        wanted = set(report["keys"]) if reads == [keys.ALL] else set(reads)
        assert wanted <= set(got[name]), f"{name}: no status for {wanted - set(got[name])}"
    # ... and every rejection is in its log too (the status reporter logs the totals as they grow)
    for name in SERVICES:
        log = processes.text(children[name])
        for key, (rejected, _kinds) in got[name].items():
            total = _counts(newest[name])[key][0]
            if rejected:
                assert f"{name}: {key} rejected {total} of" in log, f"{name}: {key}: no log line for {total}"

    # after the fuzzer the sim still steps and the planner still answers its states
    after = time.monotonic()
    first = states.wait_for(lambda m: True, 10.0, since=after)
    assert first is not None, "the sim stopped publishing"
    assert states.wait_for(lambda m: m.seq >= first[1].seq + 20, 30.0, since=first[0]), "the sim stopped stepping"
    assert commands.wait_for(lambda m: m.source in sources, 30.0, since=after), "the planner stopped"
    for command in (m for m in commands.messages() if m.source in sources):
        assert all(math.isfinite(v) for v in (command.vx, command.vy, command.omega)), command
        assert math.hypot(command.vx, command.vy) <= DEFAULT_MAX_SPEED + 1e-9, command
        assert abs(command.omega) <= DEFAULT_MAX_OMEGA + 1e-9, command

    # what reached the wheels, from the sim's own record of the episode
    os.killpg(children["sim"].pid, signal.SIGTERM)
    assert processes.exit_code(children["sim"]) == 0, processes.text(children["sim"])[-2000:]
    metrics = json.loads((tmp_path / "episode" / "metrics.json").read_text())
    robot = np.load(tmp_path / "episode" / "trajectory.npz")["robot"]
    assert np.isfinite(robot).all() and metrics["rejected_commands"] == 0
    drive = RobotinoKinematics()
    theta, vx, vy, omega = robot[:, 2], robot[:, 3], robot[:, 4], robot[:, 5]
    base_x, base_y = np.cos(theta) * vx + np.sin(theta) * vy, -np.sin(theta) * vx + np.cos(theta) * vy
    wheels = np.array([drive.wheels_of(a, b, c) for a, b, c in zip(base_x, base_y, omega)])
    assert np.abs(wheels).max() <= drive.max_wheel_speed + 1e-6, np.abs(wheels).max()

    summary = {"per_key": {key: {"sent": entry["sent"], "categories": entry["categories"],
                                 "rejected": entry["expected_rejected"], "kinds": entry["expected_kinds"],
                                 "recorder_rejected": entry["recorder_rejected"]}
                           for key, entry in report["keys"].items()},
               "fuzzer_seconds": round(report["seconds"], 1), "payloads_per_s": round(report["payloads_per_s"]),
               "services": {name: {key: rejected for key, (rejected, _) in got[name].items()} for name in SERVICES},
               "max_wheel_speed": float(np.abs(wheels).max()), "sim_ticks": metrics["ticks"]}
    print("HOSTILE", json.dumps(summary))
    return summary


def _payloads(seed: int, category: str, count: int = 50) -> list[tuple[type, bytes]]:
    rng = np.random.default_rng(seed)
    made = []
    for messages in base_messages().values():
        fuzzer = Fuzzer(messages, rng)
        made += [(fuzzer.message_type, fuzzer.payload(category)) for _ in range(count)]
    return made


def test_the_fuzzer_is_seeded():
    for category in CATEGORIES:
        assert _payloads(1, category, 5) == _payloads(1, category, 5)
        assert _payloads(1, category, 5) != _payloads(2, category, 5)


@pytest.mark.parametrize("category, kinds", [
    ("oversized", {"oversize"}), ("non_finite", {"non_finite"}), ("random_bytes", {"malformed", "too_long"}),
    ("deep_nesting", {"malformed", "wrong_type", "envelope", "fields", "out_of_range"}),
    ("huge_arrays", {"too_long", "wrong_type", "envelope", "out_of_range"}),
])
def test_each_hostile_category_is_refused_for_its_reason(category, kinds):
    got = {expected_kind(message_type, payload) for message_type, payload in _payloads(3, category)}
    assert None not in got, f"a {category} payload was accepted"
    assert got <= kinds and got & kinds


def test_a_deeply_nested_field_gives_a_decode_error_not_a_recursion_error():
    nested = b"\x91" * 1000 + b"\xc0"  # msgpack takes it (its limit is 1024); a repr of it recurses too deep
    for field in (b"\xa6schema", b"\xa7version"):
        payload = b"\x82" + field + nested + b"\xa5stamp\xcb" + bytes(8)
        for decode in (*(t.from_msgpack for t in MESSAGE_TYPES), decode_any, read_envelope):
            with pytest.raises(DecodeError):
                decode(payload)


@pytest.mark.slow  # 10 s; each category refused for its reason and the fuzz storm are the default tier's
def test_hostile_input_on_every_key_is_refused_and_counted(processes, zenoh_hub, tmp_path):
    summary = run_hostile(processes, zenoh_hub, tmp_path, 1000, "sfm", "straight", ("sfm",))
    assert all(entry["sent"] == 1000 for entry in summary["per_key"].values())
    assert all(all(entry["categories"].values()) for entry in summary["per_key"].values()), "a category never sent"


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_ten_thousand_hostile_payloads_per_key_with_the_learned_planners(processes, zenoh_hub, tmp_path):
    summary = run_hostile(processes, zenoh_hub, tmp_path, 10_000, "cnp-local-fallback", "cnp", ("cnp-local", "sfm"))
    assert all(entry["sent"] == 10_000 for entry in summary["per_key"].values())


def test_a_service_that_stalls_at_the_end_of_the_flood_still_counts_every_payload(processes, zenoh_hub):
    """The local planner is stopped (SIGSTOP, 1.2 s: under the 2 s lease) as the fuzzer sends its
    last payloads: they wait in the transport while the fuzzer's session stays open (``--linger``)
    and are all counted once the planner runs again. A fuzzer that closed at once took them along."""
    bus, endpoint = zenoh_hub
    count, key = 3000, ROBOT.goal
    statuses = Collector(bus, keys.STATUS_ALL, ServiceStatus)
    planner = processes.socnav(*LOG, "local-planner", "--planner", "sfm", "--timing", "realtime",
                               *connect_flags(endpoint))
    assert wait_until(lambda: "local-planner" in _newest(statuses), 60.0), processes.text(planner)[-2000:]
    seen, near_end = [0], threading.Event()

    def on_payload(_sample) -> None:
        seen[0] += 1
        if seen[0] >= count - STALL_TAIL:
            near_end.set()

    probe = bus.session.declare_subscriber(key, on_payload)
    fuzzer = processes.socnav("fuzz", "--seed", "7", "--count", str(count), "--keys", key, "--linger", "inf",
                              *connect_flags(endpoint))
    try:
        assert near_end.wait(60.0), processes.text(fuzzer)[-2000:]
        os.kill(planner.pid, signal.SIGSTOP)
        time.sleep(1.2)  # the stall, under the 2 s lease, is what is tested
    finally:
        os.kill(planner.pid, signal.SIGCONT)
        probe.undeclare()
    report = json.loads(processes.lines(fuzzer, 1, timeout=60.0)[0])
    want = report["keys"][key]["expected_rejected"]

    def rejected() -> int:
        return _counts(_newest(statuses)["local-planner"]).get(key, (0, {}))[0]

    wait_until(lambda: rejected() >= want, 30.0)
    assert rejected() == want, f"{want - rejected()} of {want} bad payloads never counted"
    os.killpg(fuzzer.pid, signal.SIGTERM)
    assert processes.exit_code(fuzzer) == 0, processes.text(fuzzer)[-2000:]
    assert planner.poll() is None, processes.text(planner)[-2000:]
