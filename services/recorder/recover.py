"""``socnav recover IN OUT``: a recording cut short (a power loss, a full disk, a killed recorder)
rewritten as a complete MCAP file, as ``mcap recover`` does: every message of its complete chunks
with its schema, channel, times and sequence, and its metadata, then the index and footer a
seeking reader needs. Says on stderr how much was lost; a complete IN is copied whole.

Prints one JSON line: ``out``, ``messages``, ``complete`` (whether IN was), ``lost_bytes``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import IO

from mcap.writer import CompressionType, Writer

from services.recorder.core import DEFAULT_CHUNK_BYTES, LIBRARY, UNREADABLE, RecordCopier, RecordingReader
from shared.cli import atomic_output, command_parser, output_file, warn
from shared.errors import ConfigError


def recover(source: IO[bytes], target: IO[bytes], report=None, name: str = "IN") -> dict:
    """Write the complete form of the recording ``source`` into ``target``; returns the counts."""
    reader = RecordingReader(source, report, name)
    writer = Writer(target, chunk_size=DEFAULT_CHUNK_BYTES, compression=CompressionType.ZSTD, enable_crcs=True)
    writer.start(profile=reader.header.profile, library=reader.header.library or LIBRARY)
    copier = RecordCopier(writer)
    count = 0
    for schema, channel, message in reader.messages():
        copier.add(schema, channel, message)
        count += 1
    copier.add_metadata(reader.metadata())
    writer.finish()
    return {"messages": count, "complete": reader.complete,
            "lost_bytes": reader.salvage.lost_bytes if reader.salvage is not None else 0}


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("input", metavar="IN", help="MCAP recording, complete or cut short")
    parser.add_argument("output", metavar="OUT", help="complete MCAP file to write")
    return parser


def run(args: argparse.Namespace) -> int:
    source, target = Path(args.input), output_file(args.output, "OUT")
    if source.resolve() == target.resolve():
        raise ConfigError("OUT: must differ from IN")
    try:
        src = open(source, "rb")
    except OSError as exc:
        raise ConfigError(f"IN: cannot read {source}: {exc.strerror or exc}") from None
    with src:
        try:
            with atomic_output(target) as tmp, open(tmp, "wb") as dst:
                counts = recover(src, dst, warn, str(source))
        except UNREADABLE as exc:
            raise ConfigError(f"IN: {source} is not a readable MCAP file: {exc}") from None
    sys.stdout.write(json.dumps({"out": str(target), **counts}) + "\n")
    return 0
