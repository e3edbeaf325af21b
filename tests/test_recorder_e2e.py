"""The recorder as a real process: a recorded lockstep stack, SIGTERM, SIGKILL, bad payloads."""

from __future__ import annotations

import json
import os
import signal
import time

import jsonschema
import msgpack
import pytest
import zenoh
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader

from helpers import connect_flags, wait_alive, wait_until
from services.recorder.core import NS, iter_recording, read_recording, recording_metadata
from services.stack.launch import Launch, load_stack, program_launch
from services.stack.processes import kill_group
from services.stack.session import session_params
from shared import keys
from shared.bus import RELIABLE, Bus
from shared.examples import example_messages
from shared.messages import MESSAGE_TYPES_BY_SCHEMA, RobotState, decode_any
from shared.scenarios import generate, save

ROBOT = keys.RobotKeys()


def _final_report(processes, child, timeout: float = 20.0) -> dict:
    assert processes.exit_code(child, timeout) == 0, processes.text(child)[-2000:]
    return json.loads(processes.text(child, "stdout").strip().splitlines()[-1])


def _session(tmp_path, mcap_path, metadata=None, extra=None) -> Launch:
    """The recorded episode stack of ``tmp_path/scenario.json`` (sfm, lockstep), not yet started."""
    params = session_params(tmp_path / "scenario.json", tmp_path / "run", mcap_path, "sfm", metadata=metadata)
    return program_launch(load_stack("episode"), params, tmp_path / "run", "WARNING", extra)


def test_recorded_lockstep_stack_holds_every_key_with_the_right_counts(tmp_path):
    scenario = generate("crowd", 1, 3)[0].model_copy(update={"time_limit": 6.0})
    save([scenario], tmp_path / "scenario.json")
    mcap_path = tmp_path / "session.mcap"
    with _session(tmp_path, mcap_path, {"scenario": scenario.name}) as run:
        deadline = time.monotonic() + 60
        run.start(deadline)
        assert run.here == ["router", "recorder", "sim", "pedestrians", "local-planner"]
        report = run.finish(deadline)["recorder"]
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    ticks, resends = metrics["ticks"], metrics["stats"]["resends"]
    assert ticks == 120 and resends == 0 and report["dropped"] == 0

    for seeking in (True, False):
        with open(mcap_path, "rb") as stream:
            records = list(iter_recording(stream, seeking=seeking, validate_crcs=True))
        counts = {}
        for record in records:
            counts[record.topic] = counts.get(record.topic, 0) + 1
        assert counts == report["keys"]
    assert counts[ROBOT.state] == counts[ROBOT.goal] == counts[keys.OBSTACLES] == ticks + 1
    assert counts[keys.CLOCK] == counts[ROBOT.cmd_vel] == ticks and counts[ROBOT.events] == 2
    seqs = [decode_any(r.payload).seq for r in records if r.topic == keys.PEDESTRIANS]
    # pedestrians answer tick k with seq k+1 (tick 0 also with seq 0): each seq once; seq 0 is also
    # announced before the clock starts, which the recorder may or may not have been up to hear
    assert sorted(s for s in seqs if s > 0) == list(range(1, ticks + 1))
    assert seqs.count(0) >= 1
    assert report["written"] == len(records)

    with open(mcap_path, "rb") as stream:
        seeking_reader = SeekingReader(stream, validate_crcs=True)
        summary = seeking_reader.get_summary()
        assert summary.statistics.message_count == len(records) and summary.chunk_indexes
        validators = {}
        for schema, channel, message in seeking_reader.iter_messages():
            assert channel.message_encoding == "msgpack" and schema.encoding == "jsonschema"
            validator = validators.setdefault(schema.name, jsonschema.Draft202012Validator(json.loads(schema.data)))
            validator.validate(msgpack.unpackb(message.data))
            assert message.publish_time == round(decode_any(message.data).stamp * NS)
    assert set(validators) == set(MESSAGE_TYPES_BY_SCHEMA) - {"socnav.Path", "socnav.Notice"}
    with open(mcap_path, "rb") as stream:
        assert sum(1 for _ in NonSeekingReader(stream, validate_crcs=True).iter_messages()) == len(records)
    assert recording_metadata(mcap_path) == {"scenario": scenario.name}


def _publisher_and_recorder(processes, zenoh_hub, tmp_path, *extra: str):
    """A recorder process connected to the test's router session; (bus, recorder, file)."""
    bus, endpoint = zenoh_hub
    mcap_path = tmp_path / "rec.mcap"
    recorder = processes.socnav("--log-level", "INFO", "recorder", "--out", str(mcap_path), "--report", "0.1",
                                *extra, *connect_flags(endpoint))
    wait_alive(bus, "recorder")
    return bus, recorder, mcap_path


def _publish_for(bus: Bus, seconds: float, rate_hz: float) -> list[tuple[int, float]]:
    """Publish RobotState seq 0, 1, ... at rate_hz for `seconds`; returns (seq, wall time sent)."""
    publisher = bus.publisher(ROBOT.state, RobotState, RELIABLE)
    template = example_messages()[0][1]
    sent, start = [], time.monotonic()
    seq = 0
    while time.monotonic() - start < seconds:
        publisher.put(template.model_copy(update={"seq": seq, "stamp": seq / rate_hz}))
        sent.append((seq, time.monotonic()))
        seq += 1
        time.sleep(max(0.0, start + seq / rate_hz - time.monotonic()))  # the publishing rate, not a wait
    return sent


def _sigkill_while_publishing(processes, zenoh_hub, tmp_path) -> tuple[list[tuple[int, float]], list[int], float]:
    """The recorder SIGKILLed after 3.5 s of states at 200 Hz: its file holds a gap-free prefix of
    them, read without the summary (which it never wrote). (sent, seqs in the file, kill time)."""
    bus, recorder, mcap_path = _publisher_and_recorder(processes, zenoh_hub, tmp_path)
    sent = _publish_for(bus, 3.5, 200.0)
    os.killpg(recorder.pid, signal.SIGKILL)
    killed_at = time.monotonic()
    recorder.wait(timeout=10)
    stats = {}
    with open(mcap_path, "rb") as stream:
        seqs = [decode_any(r.payload).seq for r in iter_recording(stream, seeking=False, allow_truncated=True,
                                                                 stats=stats)]
    assert len(seqs) > 0 and seqs == list(range(len(seqs))), "a gap-free prefix of what was sent"
    assert stats["truncated"]
    with pytest.raises(McapError):
        list(iter_recording(open(mcap_path, "rb"), seeking=True))
    return sent, seqs, killed_at


def test_sigkill_leaves_a_gap_free_prefix(processes, zenoh_hub, tmp_path):
    _sigkill_while_publishing(processes, zenoh_hub, tmp_path)


@pytest.mark.slow  # a bound on wall time (chunks close by it), which a loaded machine stretches
def test_sigkill_loses_at_most_the_open_chunk(processes, zenoh_hub, tmp_path):
    sent, seqs, killed_at = _sigkill_while_publishing(processes, zenoh_hub, tmp_path)
    lost = len(sent) - len(seqs)
    last_sent_time = dict(sent)
    oldest_lost = last_sent_time[len(seqs)] if lost else killed_at
    print(f"SIGKILL: sent {len(sent)}, recovered {len(seqs)}, lost {lost} "
          f"({killed_at - oldest_lost:.2f} s before the kill)")
    assert killed_at - oldest_lost <= 1.5


def test_sigterm_finishes_the_file_and_bad_payloads_are_counted(processes, zenoh_hub, tmp_path):
    bus, recorder, mcap_path = _publisher_and_recorder(processes, zenoh_hub, tmp_path)
    raw = bus.session.declare_publisher(ROBOT.state, congestion_control=zenoh.CongestionControl.BLOCK)
    for junk in (b"junk", msgpack.packb({"schema": "socnav.Unknown"}), b""):
        raw.put(junk)
    sent = _publish_for(bus, 0.5, 200.0)
    processes.wait_text(recorder, f"recorded {len(sent)}, dropped 3")
    os.killpg(recorder.pid, signal.SIGTERM)
    report = _final_report(processes, recorder)
    assert report["written"] == len(sent) and report["undecodable"] == 3 and report["dropped"] == 3
    records = read_recording(mcap_path, seeking=True, validate_crcs=True)
    assert [decode_any(r.payload).seq for r in records] == [seq for seq, _ in sent]
    with open(mcap_path, "rb") as stream:
        summary = SeekingReader(stream, validate_crcs=True).get_summary()
    assert summary.statistics.message_count == len(sent)


def test_keys_selects_what_is_recorded(processes, zenoh_hub, tmp_path):
    bus, recorder, mcap_path = _publisher_and_recorder(processes, zenoh_hub, tmp_path, "--keys", "socnav/*/state")
    for key, message in example_messages():
        bus.publisher(key, type(message), RELIABLE).put(message)
    processes.wait_text(recorder, "recorded 1, dropped 0")
    os.killpg(recorder.pid, signal.SIGTERM)
    report = _final_report(processes, recorder)
    assert report["keys"] == {ROBOT.state: 1}
    assert [r.topic for r in read_recording(mcap_path)] == [ROBOT.state]


def test_recorder_rejects_bad_flags(processes, tmp_path):
    child = processes.socnav("recorder", "--out", str(tmp_path / "x.mcap"), "--keys", "socnav/**/a**b")
    assert child.wait(timeout=20) == 2 and "--keys" in child.stderr.read()


def _sigkill_mid_run_of_the_stack(tmp_path) -> tuple[list, dict, float]:
    """The recorder of a lockstep episode SIGKILLed a few chunks in: the sim, pedestrians and planner
    go on to the end, and the file keeps a gap-free prefix of every key. (records, metrics, kill time)."""
    scenario = generate("crowd", 1, 3)[0].model_copy(update={"time_limit": 40.0})
    save([scenario], tmp_path / "scenario.json")
    mcap_path = tmp_path / "session.mcap"
    # the episode lasts only ~1-2 s of wall time: chunks of 0.25 s
    with _session(tmp_path, mcap_path, extra={"recorder": ["--chunk-seconds", "0.25"]}) as run:
        run.start(time.monotonic() + 30)
        sim = run.children["sim"]

        def some_chunks() -> bool:
            if mcap_path.exists() and mcap_path.stat().st_size >= 20_000:
                return True
            assert sim.poll() is None, "the episode ended before a few chunks were written"
            return False

        assert wait_until(some_chunks, 30, 0.05), "no chunks written within 30 s"
        time.sleep(0.15)  # the kill lands this far into the next, open chunk: part of what is tested
        kill_group(run.children["recorder"], signal.SIGKILL)
        killed_at = time.time()
        assert sim.wait(timeout=90) == 0
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    stats = {}
    with open(mcap_path, "rb") as stream:
        records = list(iter_recording(stream, seeking=False, allow_truncated=True, stats=stats))
    states = [decode_any(r.payload).seq for r in records if r.topic == ROBOT.state]
    answers = [decode_any(r.payload).seq for r in records if r.topic == ROBOT.cmd_vel]
    assert stats["truncated"] and states == list(range(len(states))) and answers == list(range(len(answers)))
    assert 0 < len(states) < metrics["ticks"]
    print(f"stack SIGKILL: recovered {len(records)} messages ({len(states)} of {metrics['ticks'] + 1} states)")
    return records, metrics, killed_at


@pytest.mark.slow  # 6 s; test_sigkill_leaves_a_gap_free_prefix, a recorder SIGKILLed mid-stream, is the default tier's
def test_sigkill_of_the_recorder_mid_run_of_the_stack(tmp_path):
    _sigkill_mid_run_of_the_stack(tmp_path)


@pytest.mark.slow  # a bound on wall time (chunks close by it), which a loaded machine stretches
def test_sigkill_of_the_recorder_mid_run_loses_at_most_the_open_chunk(tmp_path):
    records, metrics, killed_at = _sigkill_mid_run_of_the_stack(tmp_path)
    unrecorded = killed_at - max(r.log_time for r in records) / NS
    print(f"the last {unrecorded:.2f} s before the kill (~{unrecorded * metrics['ticks_per_s']:.0f} ticks at "
          f"{metrics['ticks_per_s']:.0f} ticks/s) were in the open chunk")
    assert unrecorded <= 0.25 + 0.5
