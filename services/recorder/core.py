"""Recorder core: Zenoh samples (key, payload bytes, receive time) -> MCAP records, no I/O of its own.

One channel per key (topic = the key, message encoding ``msgpack``), one ``jsonschema`` schema per
message type (``Type.json_schema()``, found by the payload's ``schema`` field). ``log_time`` is the
receive time (ns since the Unix epoch), ``publish_time`` the message's sim ``stamp`` (ns) and
``sequence`` its ``seq`` (mod 2**32). Chunks are zstd-compressed with CRCs and closed (and the
stream flushed) once they hold about ``chunk_seconds`` of log time or ``chunk_bytes`` of data, so
a killed recorder loses at most the open chunk.

The recorder records the bytes it received, unchanged: it needs only the envelope (``schema``,
``version``, ``stamp``) to file a message. A payload whose envelope cannot be read (not msgpack,
not a map, unknown schema or version, bad stamp) is *undecodable*: counted as dropped, not written.
``validate=True`` additionally decodes every body with its pydantic type (slower). Our own
encoder's canonical layout (``stamp`` first, ``schema``/``version`` last) is read with a few byte
compares; anything else goes through a full msgpack parse.
"""

from __future__ import annotations

import itertools
import json
import math
import struct
from dataclasses import dataclass, field
from collections.abc import Callable
from typing import IO, Iterator, NamedTuple

import msgpack
import zstandard
from mcap._chunk_builder import ChunkBuilder
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.exceptions import InvalidMagic
from mcap.reader import NonSeekingReader, SeekingReader, make_reader
from mcap.records import Channel as McapChannel
from mcap.records import Chunk
from mcap.records import Message as McapMessage
from mcap.records import Metadata as McapMetadata
from mcap.records import MessageIndex
from mcap.records import Schema as McapSchema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from shared.errors import DecodeError
from shared.messages import MESSAGE_TYPES_BY_SCHEMA, Message, check_size, decode_any, shown

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
PROFILE = ""
LIBRARY = "socnav-recorder"
DEFAULT_CHUNK_SECONDS = 1.0
DEFAULT_CHUNK_BYTES = 1 << 20
NS = 1_000_000_000
MAX_STAMP = 1.0e9
MAX_REJECTED_KEYS = 64
OTHER_KEYS = "socnav/**"
UNREADABLE = (McapError, ValueError, struct.error, zstandard.ZstdError)
"""What reading a damaged or foreign file through the mcap reader raises: its McapError (bad magic,
CRC or record length, a short read), ValueError (a record's text not UTF-8), a record cut short
(struct.error) or a chunk zstd cannot decompress. :func:`iter_recording` raises McapError for all."""

_STAMP_KEY = b"\xa5stamp\xcb"
_SCHEMA_KEY = b"\xa6schema"
_DOUBLE = struct.Struct(">d")


def _canonical_tail(message_type: type[Message]) -> bytes:
    """The bytes our encoder ends every message of this type with: schema and version entries."""
    return (_SCHEMA_KEY + msgpack.packb(message_type.schema_name())
            + msgpack.packb("version") + msgpack.packb(message_type.VERSION))


_TAILS: dict[bytes, type[Message]] = {_canonical_tail(t): t for t in MESSAGE_TYPES_BY_SCHEMA.values()}
_TAIL_WINDOW = max(len(tail) for tail in _TAILS)


class Envelope(NamedTuple):
    """What the recorder needs of a payload: its type, sim stamp (s) and seq."""

    message_type: type[Message]
    stamp: float
    seq: int


def _fast_envelope(payload: bytes) -> Envelope | None:
    """The envelope of a payload in our encoder's canonical layout, or None (use the slow path)."""
    if len(payload) < 32 or not 0x80 <= payload[0] <= 0x8F or payload[1:8] != _STAMP_KEY:
        return None
    start = payload.rfind(_SCHEMA_KEY, max(0, len(payload) - _TAIL_WINDOW))
    message_type = _TAILS.get(payload[start:]) if start >= 0 else None
    if message_type is None:
        return None
    stamp = _DOUBLE.unpack_from(payload, 8)[0]
    if not 0.0 <= stamp <= MAX_STAMP or payload[16:20] != b"\xa3seq":
        return None
    tag = payload[20]
    if tag < 0x80:
        seq = tag
    elif tag == 0xCC:
        seq = payload[21]
    elif tag == 0xCD:
        seq = int.from_bytes(payload[21:23], "big")
    elif tag == 0xCE:
        seq = int.from_bytes(payload[21:25], "big")
    elif tag == 0xCF:
        seq = int.from_bytes(payload[21:29], "big")
    else:
        return None
    return Envelope(message_type, stamp, seq)


def read_envelope(payload: bytes, validate: bool = False) -> Envelope:
    """The envelope of a payload; raises DecodeError when it cannot be read (see module doc)."""
    if not isinstance(payload, (bytes, bytearray)):
        raise DecodeError("Message", "payload", f"expected bytes, got {type(payload).__name__}", "malformed")
    check_size("Message", len(payload))
    if validate:
        message = decode_any(bytes(payload))
        return Envelope(type(message), message.stamp, message.seq)
    envelope = _fast_envelope(payload)
    if envelope is None:
        envelope = _slow_envelope(payload)
    if not (0.0 <= envelope.stamp <= MAX_STAMP):
        raise DecodeError(envelope.message_type.__name__, "stamp", f"not a sim time in [0, {MAX_STAMP:g}] s",
                          "out_of_range")
    return envelope


def _slow_envelope(payload: bytes) -> Envelope:
    try:
        data = msgpack.unpackb(payload, raw=False, use_list=False, strict_map_key=True)
    except Exception as exc:  # noqa: BLE001 - msgpack raises many types
        raise DecodeError("Message", "payload", f"not valid msgpack ({type(exc).__name__})", "malformed") from None
    if not isinstance(data, dict):
        raise DecodeError("Message", "payload", f"expected a map, got {type(data).__name__}", "envelope")
    schema = data.get("schema")
    message_type = MESSAGE_TYPES_BY_SCHEMA.get(schema) if isinstance(schema, str) else None
    if message_type is None:
        raise DecodeError("Message", "schema", f"unknown message schema {shown(schema, 80)}", "envelope")
    name = message_type.__name__
    if data.get("version") != message_type.VERSION or type(data.get("version")) is not int:
        raise DecodeError(name, "version", f"unknown schema version {shown(data.get('version'), 40)}", "envelope")
    stamp, seq = data.get("stamp"), data.get("seq")
    if type(stamp) not in (float, int) or not math.isfinite(stamp):
        raise DecodeError(name, "stamp", "missing or not a finite number", "wrong_type")
    if type(seq) is not int or seq < 0:
        raise DecodeError(name, "seq", "missing or not a non-negative integer", "wrong_type")
    return Envelope(message_type, float(stamp), seq)


_MESSAGE_HEADER = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log, publish
_MESSAGE_OPCODE = 0x05
_MESSAGE_FIXED_BYTES = 22


class _FastMessageIndex(MessageIndex):
    """A MessageIndex whose entries are written with one struct call (same bytes)."""

    def write(self, stream) -> None:
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(self.records) * 16)
        stream.write(struct.pack(f"<{2 * len(self.records)}Q", *itertools.chain.from_iterable(self.records)))
        stream.finish_record()


class FastChunkBuilder(ChunkBuilder):
    """The mcap library's ChunkBuilder with each Message record packed by one struct call.

    The library writes a Message record with seven small buffer writes (and each message index
    entry with two); that is most of its per-message cost. This subclass writes the same bytes
    (tests compare whole files with the stock builder) and leaves everything else to the
    library: chunk compression and CRCs, message indexes, statistics, summary, footer.
    """

    def add_message(self, message: McapMessage) -> None:
        self.append(message.channel_id, message.log_time, message.data, message.publish_time, message.sequence)

    def append(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        """add_message without building a record object first."""
        if self.num_messages == 0 or log_time < self.message_start_time:
            self.message_start_time = log_time
        if log_time > self.message_end_time:
            self.message_end_time = log_time
        index = self.message_indices.get(channel_id)
        if index is None:
            index = self.message_indices[channel_id] = _FastMessageIndex(channel_id, [])
        buffer = self.record_writer._buffer
        index.records.append((log_time, buffer.tell()))
        self.num_messages += 1
        buffer.write(_MESSAGE_HEADER.pack(_MESSAGE_OPCODE, _MESSAGE_FIXED_BYTES + len(data), channel_id,
                                          sequence, log_time, publish_time))
        buffer.write(data)


class FastAppend:
    """``Writer.add_message`` for a writer with a :class:`FastChunkBuilder`, minus its overhead.

    Updates the writer's statistics exactly as ``add_message`` does and appends to the chunk.
    It never closes a chunk by size: the caller must (``RecorderCore`` closes chunks at half the
    writer's ``chunk_size``).
    """

    def __init__(self, statistics, builder: FastChunkBuilder):
        self._statistics, self._per_channel, self._append = (statistics, statistics.channel_message_counts,
                                                             builder.append)

    def __call__(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        statistics = self._statistics
        if statistics.message_count == 0 or log_time < statistics.message_start_time:
            statistics.message_start_time = log_time
        if log_time > statistics.message_end_time:
            statistics.message_end_time = log_time
        self._per_channel[channel_id] += 1
        statistics.message_count += 1
        self._append(channel_id, log_time, data, publish_time, sequence)


def fast_append(writer: Writer) -> FastAppend | None:
    """Give a fresh (not yet started) Writer a FastChunkBuilder and return its FastAppend.

    None, leaving the library's own builder and ``add_message``, where the writer's private
    slots (mcap 1.6: ``__chunk_builder``, ``__statistics``, a BytesIO record buffer) are not as
    expected.
    """
    builder = getattr(writer, "_Writer__chunk_builder", None)
    statistics = getattr(writer, "_Writer__statistics", None)
    if type(builder) is not ChunkBuilder or builder.num_messages or builder.count or statistics is None:
        return None
    if statistics.message_count or not hasattr(statistics, "channel_message_counts"):
        return None
    fast = FastChunkBuilder()
    if not hasattr(fast.record_writer, "_buffer"):
        return None
    writer._Writer__chunk_builder = fast
    return FastAppend(statistics, fast)


@dataclass
class RecorderStats:
    dropped: int = 0
    chunks: int = 0
    last_error: str = ""
    rejected: dict[str, dict[str, int]] = field(default_factory=dict)
    """Undecodable payloads by key and ``DecodeError.kind``; past MAX_REJECTED_KEYS keys, under OTHER_KEYS."""


class RecorderCore:
    """Writes samples into an MCAP stream. Not thread-safe: one writer thread owns it.

    ``stream`` is a binary file opened for writing (the core flushes it whenever a chunk closes).
    ``fast_chunks`` uses :class:`FastChunkBuilder` and :class:`FastAppend` (same bytes, faster)
    where the library's internals allow.
    """

    def __init__(self, stream: IO[bytes], *, chunk_seconds: float = DEFAULT_CHUNK_SECONDS,
                 chunk_bytes: int = DEFAULT_CHUNK_BYTES, compression: CompressionType = CompressionType.ZSTD,
                 validate: bool = False, metadata: dict[str, str] | None = None, fast_chunks: bool = True):
        if not chunk_seconds > 0 or chunk_bytes <= 0:
            raise ValueError("chunk_seconds and chunk_bytes must be positive")
        self.validate = validate
        self.stats = RecorderStats()
        self._chunk_ns = int(chunk_seconds * NS)
        self._chunk_bytes = chunk_bytes
        self._writer = Writer(stream, chunk_size=2 * chunk_bytes, compression=compression,
                              enable_crcs=True, use_chunking=True)
        fast = fast_append(self._writer) if fast_chunks else None
        self.fast_chunks = fast is not None
        self._add_message = fast or self._writer.add_message
        self._writer.start(profile=PROFILE, library=LIBRARY)
        if metadata:
            self._writer.add_metadata("socnav", dict(metadata))
        self._schemas: dict[type[Message], int] = {}
        self._channels: dict[str, int] = {}
        self._counts: list[int] = [0]
        self._open_since: int | None = None
        self._open_bytes = 0
        self._finished = False

    def add(self, key: str, payload: bytes, receive_ns: int) -> bool:
        """Record one sample; False (and counted as dropped) when its payload is undecodable."""
        try:
            envelope = (_fast_envelope(payload) if not self.validate and type(payload) is bytes else None) \
                or read_envelope(payload, self.validate)
        except DecodeError as exc:
            stats = self.stats
            stats.dropped += 1
            stats.last_error = f"{key}: {exc}"
            by_kind = stats.rejected.get(key)
            if by_kind is None:
                by_kind = stats.rejected.setdefault(key if len(stats.rejected) < MAX_REJECTED_KEYS else OTHER_KEYS, {})
            by_kind[exc.kind] = by_kind.get(exc.kind, 0) + 1
            return False
        channel = self._channels.get(key)
        if channel is None:
            channel = self._channel(key, envelope.message_type)
        self._add_message(channel, receive_ns, payload, int(envelope.stamp * NS), envelope.seq & 0xFFFFFFFF)
        self._counts[channel] += 1
        if self._open_since is None:
            self._open_since = receive_ns
        self._open_bytes += len(payload) + 40
        if receive_ns - self._open_since >= self._chunk_ns or self._open_bytes >= self._chunk_bytes:
            self.close_chunk()
        return True

    def _channel(self, key: str, message_type: type[Message]) -> int:
        schema = self._schemas.get(message_type)
        if schema is None:
            data = json.dumps(message_type.json_schema(), separators=(",", ":")).encode()
            schema = self._schemas[message_type] = self._writer.register_schema(
                message_type.schema_name(), SCHEMA_ENCODING, data)
        channel = self._channels[key] = self._writer.register_channel(key, MESSAGE_ENCODING, schema)
        self._counts.append(0)
        return channel

    @property
    def written(self) -> int:
        return sum(self._counts)

    def counts(self) -> dict[str, int]:
        """Messages written per key (callable from another thread: it reads copies)."""
        channels, counts = dict(self._channels), list(self._counts)
        return {key: counts[channel] for key, channel in channels.items() if channel < len(counts)}

    def tick(self, now_ns: int) -> None:
        """Close the open chunk if it is older than the chunk period (call when idle)."""
        if self._open_since is not None and now_ns - self._open_since >= self._chunk_ns:
            self.close_chunk()

    def close_chunk(self) -> None:
        """Write the open chunk (if any) and flush the stream to the OS."""
        if self._open_since is not None:
            self.stats.chunks += 1
        self._writer.flush()
        self._open_since = None
        self._open_bytes = 0

    def finish(self) -> None:
        """Close the last chunk and write the summary, index and footer (idempotent)."""
        if self._finished:
            return
        self._finished = True
        if self._open_since is not None:
            self.stats.chunks += 1
        self._writer.finish()


# ----------------------------------------------------------------------------------------------
# Reading


class Recorded(NamedTuple):
    """One recorded message: topic (key), receive time and sim stamp (ns), raw payload."""

    topic: str
    log_time: int
    publish_time: int
    payload: bytes

    def decode(self) -> Message:
        return decode_any(self.payload)


def iter_recording(stream: IO[bytes], *, seeking: bool = True, validate_crcs: bool = True,
                   allow_truncated: bool = False, stats: dict | None = None) -> Iterator[Recorded]:
    """Every message of an MCAP stream in file order (seeking: log-time order).

    ``allow_truncated`` (non-seeking only) ends quietly at a cut-off tail, as a killed recorder
    leaves it; ``stats["truncated"]`` then says whether it was. CRC errors are always raised.
    """
    try:
        reader = (SeekingReader if seeking else NonSeekingReader)(stream, validate_crcs=validate_crcs)
    except struct.error:
        raise McapError("not an MCAP file (shorter than the magic it starts with)") from None
    if stats is not None:
        stats["truncated"] = False
    try:
        for _schema, channel, message in reader.iter_messages(log_time_order=seeking):
            yield Recorded(channel.topic, message.log_time, message.publish_time, message.data)
    except (EndOfFile, struct.error) as exc:
        if seeking or not allow_truncated:
            raise McapError(f"truncated MCAP file ({type(exc).__name__})") from None
        if stats is not None:
            stats["truncated"] = True
    except zstandard.ZstdError as exc:
        raise McapError(f"corrupt MCAP chunk ({exc})") from None


def read_recording(path, **options) -> list[Recorded]:
    """All messages of a recording file (see :func:`iter_recording` for the options)."""
    with open(path, "rb") as stream:
        return list(iter_recording(stream, **options))


@dataclass
class Salvage:
    """What reading a recording cut short kept: the bytes up to the end of its last complete
    record (a chunk, or a record between chunks) of the file's ``size``, and the messages there."""

    size: int
    kept_bytes: int = 0
    chunks: int = 0
    messages: int = 0
    error: str = ""
    metadata: list = field(default_factory=list)
    """The metadata records (``mcap.records.Metadata``) read before the cut."""

    @property
    def lost_bytes(self) -> int:
        return self.size - self.kept_bytes

    def describe(self, name: str) -> str:
        return (f"{name}: cut short ({self.error}): read {self.messages} messages in {self.chunks} complete "
                f"chunks, the first {self.kept_bytes} of {self.size} bytes; the last {self.lost_bytes} bytes "
                f"({100.0 * self.lost_bytes / max(1, self.size):.1f} %, from the record cut short on) are lost")


def is_complete(stream: IO[bytes]) -> bool:
    """Whether an MCAP stream ends with its footer and a summary the seeking reader can use."""
    start = stream.tell()
    try:
        return SeekingReader(stream, validate_crcs=True).get_summary() is not None
    except (*UNREADABLE, EndOfFile):
        return False
    finally:
        stream.seek(start)


def salvaged_messages(stream: IO[bytes], salvage: Salvage) -> Iterator[tuple[McapSchema | None, McapChannel,
                                                                                  McapMessage]]:
    """(schema, channel, message) of every complete chunk of a stream read from its start, in
    file order, up to where it was cut; ``salvage`` says what was kept. The file's head must be
    an MCAP file's (its magic); a CRC error inside a complete chunk is raised, not skipped."""
    reader = StreamReader(stream, emit_chunks=True, validate_crcs=True)
    schemas: dict[int, McapSchema] = {}
    channels: dict[int, McapChannel] = {}

    def filed(records) -> Iterator[tuple[McapSchema | None, McapChannel, McapMessage]]:
        for record in records:
            if isinstance(record, McapSchema):
                schemas[record.id] = record
            elif isinstance(record, McapChannel):
                channels[record.id] = record
            elif isinstance(record, McapMetadata):
                salvage.metadata.append(record)
            elif isinstance(record, McapMessage) and record.channel_id in channels:
                channel = channels[record.channel_id]
                salvage.messages += 1
                yield schemas.get(channel.schema_id), channel, record

    try:
        for record in reader.records:
            if isinstance(record, Chunk):
                inner = breakup_chunk(record, validate_crc=True)
                salvage.chunks += 1
                salvage.kept_bytes = stream.tell()
                yield from filed(inner)
            else:
                salvage.kept_bytes = stream.tell()
                yield from filed([record])
    except InvalidMagic:
        raise McapError("not an MCAP file (its first bytes are not the MCAP magic)") from None
    except CRCValidationError as exc:
        raise McapError(f"corrupt MCAP chunk ({exc})") from None
    except (EndOfFile, struct.error, McapError) as exc:
        salvage.error = "the file ends inside a record" if isinstance(exc, (EndOfFile, struct.error)) else str(exc)
    except zstandard.ZstdError as exc:   # a complete chunk that does not decompress: damage, not a cut
        raise McapError(f"corrupt MCAP chunk ({exc})") from None


class RecordingReader:
    """A recording's header, messages and metadata; one cut short (no footer, as a power loss or a
    full disk leaves it) is read up to its last complete chunk, in file order, and ``report(text)``
    says how much was lost (:class:`Salvage`, ``salvage``; None for a complete file)."""

    def __init__(self, stream: IO[bytes], report: Callable[[str], object] | None = None, name: str = "recording"):
        self.stream, self.report, self.name = stream, report, name
        self.start = stream.tell()
        self.complete = is_complete(stream)
        try:
            self.header = make_reader(stream).get_header()
        except (struct.error, EndOfFile):
            raise McapError("not an MCAP file (shorter than the magic and header it starts with)") from None
        stream.seek(self.start)
        self.salvage: Salvage | None = None

    def messages(self) -> Iterator[tuple[McapSchema | None, McapChannel, McapMessage]]:
        """(schema, channel, message) of every message, in log-time order (a cut one: file order)."""
        self.stream.seek(self.start)
        if self.complete:
            try:
                yield from make_reader(self.stream, validate_crcs=True).iter_messages(log_time_order=True)
            except zstandard.ZstdError as exc:
                raise McapError(f"corrupt MCAP chunk ({exc})") from None
            return
        size = self.stream.seek(0, 2) - self.start
        self.stream.seek(self.start)
        self.salvage = Salvage(size)
        yield from salvaged_messages(self.stream, self.salvage)
        if self.salvage.messages == 0:
            raise McapError(f"cut short before its first complete chunk: no message to read "
                            f"({self.salvage.error}, {size} bytes)")
        if self.report is not None:
            self.report(self.salvage.describe(self.name))

    def metadata(self) -> list:
        """The metadata records (a cut one's: those read by :meth:`messages`, so call it after)."""
        if not self.complete:
            return list(self.salvage.metadata) if self.salvage is not None else []
        self.stream.seek(self.start)
        return list(make_reader(self.stream).iter_metadata())


class RecordCopier:
    """Copies recorded messages into an mcap ``Writer`` as they were (times, sequence, channel
    metadata), registering each schema and channel once under the ids the writer gives them."""

    def __init__(self, writer: Writer):
        self.writer = writer
        self._schemas: dict[int, int] = {}
        self._channels: dict[int, int] = {}

    def add(self, schema: McapSchema | None, channel: McapChannel, message: McapMessage) -> None:
        if channel.id not in self._channels:
            schema_id = 0
            if schema is not None:
                if schema.id not in self._schemas:
                    self._schemas[schema.id] = self.writer.register_schema(schema.name, schema.encoding, schema.data)
                schema_id = self._schemas[schema.id]
            self._channels[channel.id] = self.writer.register_channel(channel.topic, channel.message_encoding,
                                                                      schema_id, dict(channel.metadata))
        self.writer.add_message(self._channels[channel.id], message.log_time, message.data, message.publish_time,
                                message.sequence)

    def add_metadata(self, records) -> None:
        for record in records:
            self.writer.add_metadata(record.name, dict(record.metadata))


def decode_recorded(channel: McapChannel, message: McapMessage, counts: dict) -> Message | None:
    """The socnav message of a recorded one; None for a channel that is not msgpack, or a payload
    that does not decode (counted in ``counts["undecodable"]``)."""
    if channel.message_encoding != MESSAGE_ENCODING:
        return None
    try:
        return decode_any(message.data)
    except DecodeError:
        counts["undecodable"] += 1
        return None


def recording_messages(stream: IO[bytes], report: Callable[[str], object] | None = None,
                       name: str = "recording") -> Iterator[tuple[McapSchema | None, McapChannel, McapMessage]]:
    """:meth:`RecordingReader.messages` of a stream."""
    yield from RecordingReader(stream, report, name).messages()


def read_salvaged(path, report: Callable[[str], object] | None = None) -> list[Recorded]:
    """All messages of a recording file, a cut-short one read up to its last complete chunk
    (:func:`recording_messages`; ``report`` says how much was lost)."""
    with open(path, "rb") as stream:
        return [Recorded(channel.topic, message.log_time, message.publish_time, message.data)
                for _schema, channel, message in recording_messages(stream, report, str(path))]


def recording_metadata(path) -> dict[str, str]:
    """The ``socnav`` metadata record of a recording ({} if none)."""
    with open(path, "rb") as stream:
        for record in make_reader(stream).iter_metadata():
            if record.name == "socnav":
                return dict(record.metadata)
    return {}
