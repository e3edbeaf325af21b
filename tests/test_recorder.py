"""Recorder core: MCAP layout, undecodable payloads, ~1 s chunks, CRC detection, truncated files."""

from __future__ import annotations

import io
import json

import jsonschema
import msgpack
import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader, make_reader
from mcap.stream_reader import CRCValidationError
from mcap.writer import CompressionType

from services.recorder.core import (
    NS,
    RecorderCore,
    _fast_envelope,
    _slow_envelope,
    iter_recording,
    read_envelope,
)
from shared.errors import DecodeError
from shared.examples import example_messages
from shared.messages import MESSAGE_TYPES_BY_SCHEMA, decode_any

T0 = 1_700_000_000 * NS


def _record(samples, **options) -> bytes:
    buffer = io.BytesIO()
    core = RecorderCore(buffer, **options)
    for key, payload, ns in samples:
        core.add(key, payload, ns)
    core.finish()
    return buffer.getvalue()


def _examples(repeat: int = 1, gap_ns: int = 1_000_000):
    pairs = example_messages()
    return [(key, message.to_msgpack(), T0 + (i * len(pairs) + j) * gap_ns)
            for i in range(repeat) for j, (key, message) in enumerate(pairs)]


@pytest.mark.parametrize("reader_type", [SeekingReader, NonSeekingReader])
def test_one_channel_per_key_msgpack_jsonschema_and_times(reader_type):
    samples = _examples(repeat=3)
    data = _record(samples)
    reader = reader_type(io.BytesIO(data), validate_crcs=True)
    got = [(schema, channel, message) for schema, channel, message in reader.iter_messages()]
    assert len(got) == len(samples)
    by_key = {}
    for (schema, channel, message), (key, payload, ns) in zip(sorted(got, key=lambda g: g[2].log_time), samples):
        assert channel.topic == key and channel.message_encoding == "msgpack"
        assert message.data == payload and message.log_time == ns
        decoded = decode_any(message.data)
        assert message.publish_time == round(decoded.stamp * NS) and message.sequence == decoded.seq
        assert schema.encoding == "jsonschema" and schema.name == decoded.schema_name()
        jsonschema.validate(msgpack.unpackb(message.data), json.loads(schema.data))
        by_key.setdefault(key, set()).add(channel.id)
    assert all(len(ids) == 1 for ids in by_key.values())


def test_summary_and_index_are_written():
    samples = _examples(repeat=5)
    summary = make_reader(io.BytesIO(_record(samples)), validate_crcs=True).get_summary()
    assert summary is not None and summary.statistics.message_count == len(samples)
    assert len(summary.channels) == len(example_messages()) and len(summary.schemas) == len(MESSAGE_TYPES_BY_SCHEMA)
    assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
    assert all(sum(1 for _ in c.message_index_offsets) for c in summary.chunk_indexes)


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
def test_the_fast_chunk_builder_writes_the_same_bytes_as_the_librarys_own(compression):
    """Several chunks, every message type, log times out of order within a chunk."""
    samples = _examples(repeat=40, gap_ns=7_000_000)
    samples[3], samples[4] = samples[4], samples[3]
    samples.append(("socnav/late", samples[0][1], T0 - NS))
    fast = RecorderCore(io.BytesIO(), compression=compression)
    assert fast.fast_chunks
    assert not RecorderCore(io.BytesIO(), fast_chunks=False).fast_chunks
    with_fast = _record(samples, compression=compression)
    stock = _record(samples, compression=compression, fast_chunks=False)
    assert with_fast == stock
    summary = make_reader(io.BytesIO(stock), validate_crcs=True).get_summary()
    assert len(summary.chunk_indexes) >= 2 and summary.statistics.message_start_time == T0 - NS


def test_fast_envelope_equals_full_parse_for_every_type():
    for _key, message in example_messages():
        payload = message.to_msgpack()
        assert _fast_envelope(payload) == _slow_envelope(payload)
        assert read_envelope(payload, validate=True) == _fast_envelope(payload)


def test_undecodable_payloads_are_dropped_and_a_reordered_map_is_kept():
    message = example_messages()[0][1]
    reordered = msgpack.packb(dict(reversed(list(message.to_dict().items()))))
    bad = [b"", b"\xc1garbage", msgpack.packb([1, 2]), msgpack.packb({"schema": "socnav.Nope", "version": 1}),
           msgpack.packb({**message.to_dict(), "stamp": -1.0}), msgpack.packb({**message.to_dict(), "version": 9}),
           message.to_msgpack()[:-3]]
    buffer = io.BytesIO()
    core = RecorderCore(buffer)
    assert core.add("socnav/robotino/state", reordered, T0)
    for i, payload in enumerate(bad):
        assert not core.add("socnav/robotino/state", payload, T0 + i + 1), payload
    core.finish()
    assert core.written == 1 and core.stats.dropped == len(bad) and core.stats.last_error
    assert [r.payload for r in iter_recording(io.BytesIO(buffer.getvalue()))] == [reordered]
    with pytest.raises(DecodeError):
        read_envelope(b"\x80", validate=False)


def test_chunks_close_after_about_one_second_of_log_time():
    key, message = example_messages()[0]
    payload = message.to_msgpack()
    samples = [(key, payload, T0 + i * NS // 20) for i in range(20 * 5)]  # 20 Hz for 5 s
    summary = make_reader(io.BytesIO(_record(samples)), validate_crcs=True).get_summary()
    spans = [(c.message_end_time - c.message_start_time) / NS for c in summary.chunk_indexes]
    assert len(spans) == 5 and all(0.9 <= s <= 1.0 for s in spans[:-1]), spans


def test_chunks_also_close_by_size():
    samples = _examples(repeat=400, gap_ns=1000)  # 3200 messages within 3.2 ms
    summary = make_reader(io.BytesIO(_record(samples, chunk_bytes=64 * 1024))).get_summary()
    assert len(summary.chunk_indexes) >= 5


def test_idle_tick_closes_the_open_chunk_and_flushes():
    buffer = io.BytesIO()
    core = RecorderCore(buffer)
    key, payload, ns = _examples()[0]
    core.add(key, payload, ns)
    before = len(buffer.getvalue())
    core.tick(ns + NS // 2)
    assert len(buffer.getvalue()) == before
    core.tick(ns + NS)
    assert len(buffer.getvalue()) > before
    records = list(iter_recording(io.BytesIO(buffer.getvalue()), seeking=False, allow_truncated=True))
    assert [r.payload for r in records] == [payload]


def _first_chunk(data: bytes):
    return make_reader(io.BytesIO(data)).get_summary().chunk_indexes[0]


def test_a_corrupted_byte_in_a_chunk_is_detected_by_crc_validation():
    data = bytearray(_record(_examples(repeat=20), compression=CompressionType.NONE))
    chunk = _first_chunk(bytes(data))
    data[chunk.chunk_start_offset + chunk.chunk_length - 20] ^= 0x01  # a byte of message data in the chunk
    assert sum(1 for _ in iter_recording(io.BytesIO(bytes(data)), validate_crcs=False)) == 20 * len(example_messages())
    for seeking in (True, False):
        with pytest.raises(CRCValidationError):
            list(iter_recording(io.BytesIO(bytes(data)), seeking=seeking, validate_crcs=True))


def test_a_corrupted_compressed_chunk_is_detected():
    data = bytearray(_record(_examples(repeat=20)))
    chunk = _first_chunk(bytes(data))
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0x40
    for seeking in (True, False):
        with pytest.raises(CRCValidationError):
            list(iter_recording(io.BytesIO(bytes(data)), seeking=seeking, validate_crcs=True))


def test_a_cut_off_file_yields_every_closed_chunk_with_the_non_seeking_reader():
    key, message = example_messages()[0]
    buffer = io.BytesIO()
    core = RecorderCore(buffer)
    for i in range(70):  # 20 Hz for 3.5 s: three closed chunks of 21 messages (0 s .. 1 s), one open
        core.add(key, message.model_copy(update={"seq": i}).to_msgpack(), T0 + i * NS // 20)
    data = buffer.getvalue()  # no finish(): what a SIGKILL leaves
    stats = {}
    records = list(iter_recording(io.BytesIO(data), seeking=False, allow_truncated=True, stats=stats))
    assert [decode_any(r.payload).seq for r in records] == list(range(63)) and core.stats.chunks == 3
    cut = data[:len(data) // 2]  # a write cut inside a chunk
    count = len(list(iter_recording(io.BytesIO(cut), seeking=False, allow_truncated=True, stats=stats)))
    assert count in (21, 42) and stats["truncated"]
    with pytest.raises(McapError, match="truncated MCAP file"):
        list(iter_recording(io.BytesIO(cut), seeking=False))


def test_several_key_expressions_are_recorded_and_overlapping_ones_refused():
    from services.recorder.node import key_expressions
    from shared.errors import ConfigError

    assert key_expressions("socnav/*/state, socnav/*/events") == ["socnav/*/state", "socnav/*/events"]
    for bad, named in (("socnav/**,socnav/*/state", "overlap"), ("socnav/a//b", "socnav/a//b"), (" , ", "no key")):
        with pytest.raises(ConfigError, match=named):
            key_expressions(bad)


def test_under_the_acl_the_recorder_subscribes_to_every_key_someone_may_write():
    """A subscriber on socnav/** is forwarded to no publisher whose rules do not hold all of it, so
    under the ACL the recorder subscribes to each written key expression (the sim's events reached
    it only when another node subscribed to them exactly)."""
    from services.recorder.node import key_expressions
    from services.stack.launch import ACL
    from shared.bus import acl_written_keys, load_acl

    written = acl_written_keys(load_acl(str(ACL)))
    assert {"socnav/*/events", "socnav/*/cmd_vel", "socnav/*/state", "socnav/status/sim"} <= set(written)
    assert key_expressions(",".join(written)) == written  # none overlaps another
