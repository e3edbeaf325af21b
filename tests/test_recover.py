"""A recording cut anywhere still gives up what it holds: ``socnav replay``, ``export`` and
``demos-from-recordings`` read it up to its last complete chunk and say what was lost; ``socnav
recover`` rewrites it whole; the recorder on a full disk stops with an error that says so, its
status carries it, and its file reads up to the last chunk written."""

from __future__ import annotations

import io
import json
import os
import subprocess
import time

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from helpers import QUIET, REPO, Collector, connect_flags, hub, skip_or_fail, socnav
from services.recorder.core import RecorderCore, RecordingReader, is_complete, read_recording, read_salvaged
from services.cli import main as cli
from services.recorder.recover import recover
from shared import keys
from shared.messages import PedestrianState, Pedestrians, ServiceStatus

GOLDEN = REPO / "recordings" / "multi-5.mcap"
ROBOT = keys.RobotKeys()


def rechunked(chunk_bytes: int = 8192) -> bytes:
    """The golden's messages recorded again in small chunks (with its metadata), so a cut lands
    among many chunks as it does in a long recording."""
    buffer = io.BytesIO()
    core = RecorderCore(buffer, chunk_bytes=chunk_bytes, metadata={"scenario": "multi-5"})
    for record in read_recording(GOLDEN):
        core.add(record.topic, record.payload, record.log_time)
    core.finish()
    return buffer.getvalue()


def messages(reader: RecordingReader) -> list[tuple[str, int, bytes]]:
    return [(channel.topic, message.log_time, message.data) for _, channel, message in reader.messages()]


@pytest.mark.parametrize("fraction", [0.1, 1 / 3, 2 / 3, 0.999])
def test_a_cut_recording_reads_up_to_its_last_complete_chunk(fraction):
    whole = rechunked()
    cut = whole[:int(len(whole) * fraction)]
    everything = messages(RecordingReader(io.BytesIO(whole)))
    said = []
    reader = RecordingReader(io.BytesIO(cut), said.append, "cut.mcap")
    kept = messages(reader)
    assert not reader.complete and is_complete(io.BytesIO(whole))
    assert kept == everything[:len(kept)], "a prefix of the recording, nothing reordered or invented"
    salvage = reader.salvage
    assert salvage.kept_bytes <= len(cut) and salvage.lost_bytes == len(cut) - salvage.kept_bytes
    assert len(said) == 1 and "cut.mcap: cut short" in said[0] and f"read {len(kept)} messages" in said[0]
    assert f"the last {salvage.lost_bytes} bytes" in said[0]
    if fraction >= 1 / 3:   # past the first chunks: most of what was written before the cut is there
        assert len(kept) >= fraction * len(everything) - 60 and salvage.chunks >= 2
    if fraction == 0.999:   # only the index and footer are gone
        assert len(kept) == len(everything)
    assert [m.name for m in reader.metadata()] == ["socnav"]


def test_a_recording_cut_before_its_first_chunk_is_refused_naming_why():
    whole = rechunked()
    first = make_reader(io.BytesIO(whole)).get_summary().chunk_indexes[0]
    said = []
    with pytest.raises(McapError, match="cut short before its first complete chunk"):
        messages(RecordingReader(io.BytesIO(whole[:first.chunk_start_offset + first.chunk_length - 1]), said.append))
    assert not said
    with pytest.raises(McapError, match="not an MCAP file"):
        RecordingReader(io.BytesIO(whole[:3]))


def test_recover_rewrites_a_cut_recording_as_a_complete_file():
    whole = rechunked()
    cut = io.BytesIO(whole[:2 * len(whole) // 3])
    kept = messages(RecordingReader(cut))
    cut.seek(0)
    out = io.BytesIO()
    counts = recover(cut, out)
    fixed = out.getvalue()
    assert counts["messages"] == len(kept) and not counts["complete"] and counts["lost_bytes"] > 0
    assert is_complete(io.BytesIO(fixed))
    reader = make_reader(io.BytesIO(fixed), validate_crcs=True)
    assert reader.get_summary().statistics.message_count == len(kept)
    assert [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=False)] == kept
    assert [m.name for m in make_reader(io.BytesIO(fixed)).iter_metadata()] == ["socnav"]
    again = io.BytesIO()
    assert recover(io.BytesIO(whole), again)["complete"], "a complete file is copied whole"
    assert messages(RecordingReader(io.BytesIO(again.getvalue()))) == messages(RecordingReader(io.BytesIO(whole)))


def test_the_commands_read_a_cut_recording_and_say_what_was_lost(tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(rechunked()[:2 * len(rechunked()) // 3])
    kept = len(read_salvaged(cut))
    for argv in (["export", "--foxglove", str(cut), str(tmp_path / "fox.mcap")],
                 ["export", "--ros2", str(cut), str(tmp_path / "bag.mcap")],
                 ["demos-from-recordings", str(cut), "--outcome", "stopped", "--out", str(tmp_path / "demos.npz")],
                 ["recover", str(cut), str(tmp_path / "fixed.mcap")]):
        assert cli(argv) == 0, argv
        out, err = capsys.readouterr()
        assert f"{cut}: cut short" in err and f"read {kept} messages" in err, (argv, err)
    assert cli(["export", "--foxglove", str(cut), str(tmp_path / "f2.mcap")]) == 0
    assert json.loads(capsys.readouterr().out)["copied"] == kept
    with hub() as (_bus, endpoint):   # the replay command as a process, on a real bus
        done = socnav(*QUIET, "replay", str(cut), "--max-rate", *connect_flags(endpoint), timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1])["published"] == kept and "cut short" in done.stderr


@pytest.fixture
def small_disk(tmp_path):
    """A 256 KiB tmpfs, mounted for the test and unmounted after."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)], capture_output=True, text=True)
    if done.returncode != 0:
        skip_or_fail(f"cannot mount a tmpfs here: {done.stderr.strip()}", "the recorder's full-disk test")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def test_the_recorder_on_a_full_disk_stops_says_so_and_leaves_a_readable_file(processes, small_disk):
    out = small_disk / "session.mcap"
    rng = np.random.default_rng(0)   # values zstd cannot squeeze much: the disk fills in a second or two
    crowd = Pedestrians(stamp=0.0, seq=0, pedestrians=tuple(
        PedestrianState(id=i, x=float(x), y=float(y), vx=float(vx), vy=0.0, radius=0.3)
        for i, (x, y, vx) in enumerate(rng.uniform(-5, 5, (200, 3)))))
    with hub() as (bus, endpoint):
        statuses = Collector(bus, ROBOT.status("recorder"), ServiceStatus)
        recorder = processes.socnav(*QUIET, "recorder", "--out", str(out), "--chunk-bytes", "16384",
                                    *connect_flags(endpoint))
        assert statuses.wait_for(lambda s: True, 30), processes.text(recorder)[-2000:]
        publisher = bus.publisher(keys.PEDESTRIANS, Pedestrians)
        seq = 0
        deadline = time.monotonic() + 60
        while recorder.poll() is None and time.monotonic() < deadline:
            publisher.put(crowd.model_copy(update={"seq": seq, "stamp": seq * 0.05}))
            seq += 1
            time.sleep(0.001)
        code = processes.exit_code(recorder, 30)
        failed = statuses.wait_for(lambda s: s.error != "", 10)
    stderr = processes.text(recorder)
    assert code == 1 and "the disk is full" in stderr and "socnav recover" in stderr, stderr[-2000:]
    assert failed is not None and "the disk is full" in failed[1].error
    report = json.loads(processes.text(recorder, "stdout").strip().splitlines()[-1])
    assert "disk is full" in report["error"] and report["written"] > 0
    assert os.path.getsize(out) > 100_000
    said = []
    kept = read_salvaged(out, said.append)
    seqs = [r.decode().seq for r in kept if r.topic == keys.PEDESTRIANS]
    assert len(seqs) > 10 and seqs == list(range(seqs[0], seqs[0] + len(seqs))), "what was written, in order"
    assert said and "cut short" in said[0]
