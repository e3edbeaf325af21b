"""The Zenoh bus over real sessions: typed pub/sub across OS processes, liveliness, flags."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from helpers import REPO, connect_flags, wait_until
from services.tools.bus_cmd import measure_lockstep_pace, measure_round_trips
from shared import keys
from shared.bus import (
    DEFAULT_LEASE_MS,
    RELIABLE,
    Bus,
    ZenohOptions,
    add_zenoh_arguments,
    options_from_args,
)
from shared.errors import ConfigError, SocnavError
from shared.examples import example_messages as sample_messages
from shared.messages import Goal, Message, VelocityCommand, decode_any

ROBOT = keys.RobotKeys()


def _client(endpoint: str) -> Bus:
    return Bus.open(ZenohOptions(mode="peer", connect=[endpoint], multicast=False))


def test_typed_messages_cross_processes(processes, zenoh_hub):
    """Parent publishes every type; a separate `socnav bus echo` process decodes them all."""
    bus, endpoint = zenoh_hub
    messages = sample_messages()
    echo = processes.socnav("bus", "echo", "socnav/**", "--count", str(len(messages)), *connect_flags(endpoint))
    processes.wait_text(echo, "# listening")
    publishers = {key: bus.publisher(key, type(m)) for key, m in messages}
    assert all(p.wait_for_subscribers(30.0) for p in publishers.values())
    for key, message in messages:
        publishers[key].put(message)
    assert processes.exit_code(echo) == 0
    received = [json.loads(line) for line in processes.lines(echo, len(messages))]
    by_key = {record["key"]: record for record in received}
    for key, message in messages:
        record = by_key[key]
        assert record["schema"] == message.schema_name()
        assert type(message).model_validate_json(json.dumps(record["message"])) == message


PUBLISHER_CHILD = """
import sys
sys.path.insert(0, {repo!r})
from shared.bus import Bus, ZenohOptions
from shared.examples import example_messages as sample_messages
with Bus.open(ZenohOptions(connect=[{endpoint!r}], multicast=False)) as bus:
    pubs = [(bus.publisher(k, type(m)), m) for k, m in sample_messages()]
    print("ready", flush=True)
    sys.stdin.readline()
    for pub, _ in pubs:
        pub.wait_for_subscribers(30.0)
    for pub, message in pubs:
        pub.put(message)
    bus.session.put("socnav/robotino/state", b"\\x93not a message")
    print("sent", flush=True)
    sys.stdin.readline()
"""


def test_child_publishes_and_parent_decodes_with_drop_count(processes, zenoh_hub):
    """The other direction, plus a bad payload that is counted and dropped, not raised."""
    bus, endpoint = zenoh_hub
    child = processes.start([sys.executable, "-c", PUBLISHER_CHILD.format(repo=str(REPO), endpoint=endpoint)],
                            stdin=subprocess.PIPE)
    processes.wait_text(child, "ready", "stdout")
    got: list[Message] = []
    done = threading.Event()
    expected = sample_messages()
    subscribers = []
    for key, message in expected:
        def on_message(_key, decoded, sink=got):
            sink.append(decoded)
            if len(sink) == len(expected):
                done.set()
        subscribers.append(bus.subscribe(key, type(message), on_message))
    child.stdin.write("go\n")
    child.stdin.flush()
    assert done.wait(30.0)
    state_stats = subscribers[0].stats
    assert wait_until(lambda: state_stats.dropped >= 1, 30.0)
    child.stdin.close()
    assert processes.exit_code(child) == 0
    assert sorted(got, key=repr) == sorted((m for _, m in expected), key=repr)
    assert state_stats.dropped == 1 and state_stats.decoded == 1
    assert "RobotState.payload" in state_stats.last_error


LIVELINESS_CHILD = """
import sys
sys.path.insert(0, {repo!r})
from shared.bus import Bus, ZenohOptions
from shared import keys
bus = Bus.open(ZenohOptions(connect=[{endpoint!r}], multicast=False))
bus.liveliness_token(keys.alive("victim"))
print("ready", flush=True)
sys.stdin.readline()
"""


def _token_vanishes_after_sigkill(processes, zenoh_hub) -> float:
    """A child's liveliness token seen, the child SIGKILLed: the wall seconds until its DELETE came."""
    bus, endpoint = zenoh_hub
    events: list[tuple[str, bool, float]] = []
    appeared, vanished = threading.Event(), threading.Event()

    def on_change(key: str, alive: bool) -> None:
        events.append((key, alive, time.monotonic()))
        (appeared if alive else vanished).set()

    bus.watch_liveliness(keys.ALIVE_ALL, on_change)
    child = processes.start([sys.executable, "-c", LIVELINESS_CHILD.format(repo=str(REPO), endpoint=endpoint)],
                            stdin=subprocess.PIPE)
    processes.wait_text(child, "ready", "stdout")
    assert appeared.wait(30.0), "token never seen"
    killed_at = time.monotonic()
    os.kill(child.pid, signal.SIGKILL)
    assert vanished.wait(30.0), "no DELETE after SIGKILL"
    key, alive, seen_at = events[-1]
    assert key == "socnav/alive/victim" and not alive
    print(f"liveliness DELETE {1000 * (seen_at - killed_at):.1f} ms after SIGKILL")
    return seen_at - killed_at


def test_liveliness_delete_after_sigkill(processes, zenoh_hub):
    """A killed process's token vanishes (its DELETE comes within the helper's 30 s): the others hear
    of it without the process saying goodbye."""
    _token_vanishes_after_sigkill(processes, zenoh_hub)


@pytest.mark.slow  # a bound on wall time, which a loaded machine stretches
def test_liveliness_delete_within_the_lease_of_sigkill(processes, zenoh_hub):
    """A killed process's token vanishes at the latest when its 2 s lease runs out (on loopback
    the closed socket usually tells sooner)."""
    assert _token_vanishes_after_sigkill(processes, zenoh_hub) < DEFAULT_LEASE_MS / 1000 + 1.0


def test_handler_exceptions_are_counted_not_raised(zenoh_hub):
    a, endpoint = zenoh_hub
    with _client(endpoint) as b:
        def explode(_key, _message):
            raise RuntimeError("handler bug")
        subscriber = b.subscribe(ROBOT.cmd_vel, VelocityCommand, explode)
        publisher = a.publisher(ROBOT.cmd_vel, VelocityCommand, RELIABLE)
        assert publisher.wait_for_subscribers(30.0)
        for seq in range(3):
            publisher.put(VelocityCommand(stamp=0.0, seq=seq, vx=0.0, vy=0.0, omega=0.0))
        assert wait_until(lambda: subscriber.stats.handler_errors >= 3, 30.0)
        assert subscriber.stats.handler_errors == 3
        assert publisher.next_seq() == 3


def test_latest_keeps_newest_and_its_age(zenoh_hub):
    a, endpoint = zenoh_hub
    with _client(endpoint) as b:
        latest = b.latest(ROBOT.goal, Goal)
        assert latest.get() == (None, float("inf"))
        publisher = a.publisher(ROBOT.goal, Goal)
        assert publisher.wait_for_subscribers(30.0)
        sent = time.monotonic()
        publisher.put(Goal(stamp=0.0, seq=0, x=1.0, y=2.0))
        publisher.put(Goal(stamp=1.0, seq=1, x=3.0, y=4.0))
        assert latest.wait(30.0) is not None
        assert wait_until(lambda: latest.get()[0].seq == 1, 30.0)
        message, age = latest.get()
        assert (message.x, message.y) == (3.0, 4.0) and 0 <= age <= time.monotonic() - sent, age


def test_publisher_refuses_the_wrong_type(zenoh_hub):
    bus, _endpoint = zenoh_hub
    publisher = bus.publisher(ROBOT.goal, Goal)
    with pytest.raises(TypeError):
        publisher.put(VelocityCommand(stamp=0.0, seq=0, vx=0.0, vy=0.0, omega=0.0))


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    return parser.parse_args(argv)


def test_flags_override_environment(monkeypatch):
    monkeypatch.setenv("SOCNAV_ZENOH_MODE", "client")
    monkeypatch.setenv("SOCNAV_ZENOH_CONNECT", "tcp/127.0.0.1:7001, tcp/127.0.0.1:7002")
    monkeypatch.setenv("SOCNAV_ZENOH_NO_MULTICAST", "1")
    from_env = options_from_args(_parse([]))
    assert from_env.mode == "client" and not from_env.multicast
    assert from_env.connect == ["tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"]
    flags = options_from_args(_parse(["--mode", "peer", "-e", "tcp/127.0.0.1:7100",
                                      "--listen", "tcp/127.0.0.1:7101"]))
    assert flags.mode == "peer" and flags.connect == ["tcp/127.0.0.1:7100"]
    assert flags.listen == ["tcp/127.0.0.1:7101"]


def test_config_carries_the_options_and_short_lease():
    config = ZenohOptions(mode="client", connect=["tcp/127.0.0.1:7447"], multicast=False).to_config()
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("transport/link/tx/lease")) == 2000


def test_bad_options_are_config_errors(tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match="--config"):
        ZenohOptions(config_file=str(tmp_path / "missing.json5")).to_config()
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ConfigError, match="--config"):
        ZenohOptions(config_file=str(bad)).to_config()
    with pytest.raises(ConfigError, match="--connect"):
        ZenohOptions(connect=["not an endpoint"]).to_config()
    monkeypatch.setenv("SOCNAV_ZENOH_MODE", "satellite")
    with pytest.raises(ConfigError, match="SOCNAV_ZENOH_MODE"):
        options_from_args(_parse([]))


def test_config_file_is_the_base_that_flags_override(tmp_path):
    config_file = tmp_path / "zenoh.json5"
    config_file.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7999"] } }')
    kept = ZenohOptions(mode=None, config_file=str(config_file)).to_config()
    assert json.loads(kept.get_json("mode")) == "client"
    config = ZenohOptions(mode="peer", config_file=str(config_file)).to_config()
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]


def test_decode_any_on_bus_payloads():
    for _, message in sample_messages():
        assert decode_any(message.to_msgpack()) == message


def test_bus_alive_reports_appear_and_vanish(processes, zenoh_hub):
    bus, endpoint = zenoh_hub
    watcher = processes.socnav("bus", "alive", "--count", "2", *connect_flags(endpoint))
    processes.wait_text(watcher, "# listening")
    token = bus.liveliness_token(keys.alive("planner-a"))
    first = json.loads(processes.lines(watcher, 1)[0])
    token.undeclare()
    assert processes.exit_code(watcher) == 0
    second = json.loads(processes.lines(watcher, 2)[1])
    assert first == {"key": "socnav/alive/planner-a", "alive": True}
    assert second == {"key": "socnav/alive/planner-a", "alive": False}


def test_mode_realtime_or_lockstep_is_an_alias_of_timing():
    from services.sim.node import build_parser
    from shared.bus import resolve_timing_alias

    args = build_parser("socnav sim").parse_args(["--scenario", "s.json", "--mode", "lockstep"])
    resolve_timing_alias(args)
    assert args.timing == "lockstep" and args.mode is None
    assert options_from_args(args).mode is None
    args = build_parser("socnav sim").parse_args(["--scenario", "s.json", "--mode", "client"])
    resolve_timing_alias(args)
    assert args.timing == "realtime" and args.mode == "client"


def test_ping_measures_round_trips_to_a_pong_process(processes, zenoh_hub):
    """`socnav bus pong` echoes probes; `socnav bus ping` (another process) times them."""
    _bus, endpoint = zenoh_hub
    pong = processes.socnav("bus", "pong", *connect_flags(endpoint))
    processes.wait_text(pong, "# listening")
    ping = processes.socnav("bus", "ping", "--count", "50", "--size", "128", "--timeout", "30",
                            *connect_flags(endpoint))
    assert processes.exit_code(ping, 120) == 0, ping.stderr.read()[-2000:]
    result = json.loads(processes.lines(ping, 1)[-1])
    assert result["probes"] == 50 and result["lost"] == 0
    assert 0.0 < result["min_ms"] <= result["median_ms"] <= result["p99_ms"] <= result["max_ms"]


def test_paced_probes_go_out_one_interval_apart(processes, zenoh_hub):
    """``interval`` paces the probes as a control loop sends (the bench's 20 Hz round trip)."""
    bus, endpoint = zenoh_hub
    pong = processes.socnav("bus", "pong", *connect_flags(endpoint))
    processes.wait_text(pong, "# listening")
    began = time.perf_counter()
    result = measure_round_trips(bus, 20, timeout=5.0, warmup=5, interval=0.03)
    assert time.perf_counter() - began >= 24 * 0.03
    assert result["probes"] == 20 and result["lost"] == 0 and result["median_ms"] > 0


def test_the_transport_lockstep_pace_waits_for_every_answer(processes, zenoh_hub):
    """Two ``socnav bus answer`` processes each answer a tick only once its four inputs are in;
    every tick of the loop is answered by both, and a name nobody answers under is named."""
    bus, endpoint = zenoh_hub
    names = ["first", "second"]
    for name in names:
        processes.wait_text(processes.socnav("bus", "answer", "--inputs", "4", "--name", name,
                                             *connect_flags(endpoint)), "# listening")
    assert wait_until(lambda: all(any(reply.ok is not None for reply in bus.session.liveliness().get(
        keys.alive(f"answer-{n}"), timeout=1)) for n in names), 30), "the answer processes never came alive"
    result = measure_lockstep_pace(bus, 4, names, 300, warmup=20)
    assert result["ticks"] == 300 and result["participants"] == 2 and result["ticks_per_s"] > 0
    with pytest.raises(SocnavError, match="not answered by third"):
        measure_lockstep_pace(bus, 4, [*names, "third"], 1, warmup=0, timeout=0.3)
    with pytest.raises(SocnavError, match="not answered by first, second"):
        measure_lockstep_pace(bus, 3, names, 1, warmup=0, timeout=0.3)  # they wait for a fourth


def test_an_answer_process_rejects_a_bad_input_count(processes, zenoh_hub):
    _bus, endpoint = zenoh_hub
    answer = processes.socnav("bus", "answer", "--inputs", "0", *connect_flags(endpoint))
    assert processes.exit_code(answer, 60) != 0
    assert "--inputs" in answer.stderr.read()


def test_ping_without_a_pong_reports_every_probe_lost(zenoh_hub):
    bus, _endpoint = zenoh_hub
    assert measure_round_trips(bus, 3, timeout=0.05, warmup=0) == {"probes": 3, "lost": 3}
