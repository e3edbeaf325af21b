"""``socnav recorder``: records the bus (``socnav/**`` or ``--keys``) into an MCAP file.

The Zenoh callback only copies the sample (key, payload bytes, receive time) into a bounded
deque (an append, no lock of ours); one writer thread drains it and owns the :class:`~services.recorder.core.RecorderCore` (so a slow disk
never stalls Zenoh). A full queue drops the sample and counts it. Chunks close every ~1 s of data
(also when idle), so after a SIGKILL the file holds everything up to the last closed chunk
(readable with the non-seeking reader). SIGINT/SIGTERM drain the queue and finish the file
(summary, index, footer). The liveliness token ``socnav/alive/recorder`` (``--robot ID``: in that
robot's namespace, one per robot) is declared after the subscriber, so a sim started with
``--participants ...,recorder`` waits until recording works.
Reports messages written and dropped in the log (every ``--report`` s) and as one final JSON line
on stdout.
"""

from __future__ import annotations

import argparse
import collections
import errno
import json
import logging
import os
import sys
import threading
import time
from pathlib import Path

import zenoh

from services.recorder.core import (
    DEFAULT_CHUNK_BYTES,
    DEFAULT_CHUNK_SECONDS,
    MAX_REJECTED_KEYS,
    OTHER_KEYS,
    RecorderCore,
)
from shared import keys
from shared.bus import Bus, RateLimitedLog, acl_written_keys, add_zenoh_arguments, load_acl, options_from_args
from shared.cli import command_parser, name_value_pairs
from shared.errors import ConfigError
from shared.messages import MAX_PAYLOAD_BYTES, InputStatus
from shared.node import stop_event
from shared.status import StatusReporter, rejections

log = logging.getLogger("socnav.recorder")

SERVICE = "recorder"
DEFAULT_QUEUE = 100_000
IDLE_POLL = 0.002
STOP_POLL = 0.1
"""s: how often the main thread looks for a stop signal or a failed writer."""


def key_expressions(text: str) -> list[str]:
    """``--keys``: one key expression or several, comma-separated, none overlapping another (a
    message would be recorded twice); ConfigError naming the bad one."""
    exprs = [part.strip() for part in text.split(",") if part.strip()]
    if not exprs:
        raise ConfigError("--keys: no key expression given")
    parsed = []
    for expr in exprs:
        try:
            parsed.append(zenoh.KeyExpr(expr))
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError
            raise ConfigError(f"--keys: invalid key expression {expr!r}: {exc}") from None
    for i, a in enumerate(parsed):
        for b in parsed[i + 1:]:
            if a.intersects(b):
                raise ConfigError(f"--keys: {a} and {b} overlap: a message on both would be recorded twice")
    return exprs


class RecorderNode:
    """Subscribes to one or more key expressions (comma-separated, see :func:`key_expressions`) and
    feeds a writer thread through a bounded queue."""

    reads: tuple[str, ...] = ("**",)
    """In the stack files' vocabulary (``shared.topics``): every ``socnav/`` key (``--keys`` narrows it)."""
    writes: tuple[str, ...] = ()

    def __init__(self, bus: Bus, out: Path, key_expr: str = keys.ALL, *, queue_size: int = DEFAULT_QUEUE,
                 chunk_seconds: float = DEFAULT_CHUNK_SECONDS, chunk_bytes: int = DEFAULT_CHUNK_BYTES,
                 validate: bool = False, metadata: dict[str, str] | None = None,
                 robots: tuple[str, ...] = (keys.DEFAULT_ROBOT,)):
        self.bus, self.out, self.key_expr = bus, out, key_expr
        self.key_exprs = key_expressions(key_expr)
        self.queue: collections.deque = collections.deque()
        self.queue_size = queue_size
        self.overflow = 0
        self._stopping = threading.Event()
        self._overflow_lock = threading.Lock()
        self._limiter = RateLimitedLog()
        self.oversize: dict[str, dict[str, int]] = {}
        self._own_status = keys.RobotKeys(robots[0]).status(SERVICE)  # its counters, not recorded
        self._stream = open(out, "wb")
        self.core = RecorderCore(self._stream, chunk_seconds=chunk_seconds, chunk_bytes=chunk_bytes,
                                 validate=validate, metadata=metadata)
        self._logged_drops = 0
        self.error = ""
        """Set when the file cannot be written (a full disk): recording stopped, the file kept as it is."""
        self.failed = threading.Event()
        self._writer = threading.Thread(target=self._write_loop, name="recorder-writer", daemon=True)
        self._writer.start()
        self._subscribers = [bus.session.declare_subscriber(expr, self._on_sample) for expr in self.key_exprs]
        self.status = StatusReporter(bus, SERVICE, robots[0], extra=self.inputs, error=lambda: self.error)
        for robot in robots:  # a sim waits for the token in its robot's namespace
            bus.liveliness_token(keys.RobotKeys(robot).alive(SERVICE))

    def inputs(self) -> list[InputStatus]:
        """The status key's inputs: the key expression's totals, then every key that had a payload refused."""
        written = self.core.counts()
        with self._overflow_lock:
            refused = {key: dict(kinds) for key, kinds in self.oversize.items()}
        for key, kinds in list(self.core.stats.rejected.items()):
            merged = refused.setdefault(key, {})
            for kind, count in list(kinds.items()):
                merged[kind] = merged.get(kind, 0) + count
        exprs = [zenoh.KeyExpr(expr) for expr in self.key_exprs]

        def owner(key: str) -> int:
            """The expression a key came in on (the first for the bucket of other keys)."""
            if key != OTHER_KEYS:
                for i, expr in enumerate(exprs):
                    if expr.intersects(zenoh.KeyExpr(key)):
                        return i
            return 0

        totals: list[dict[str, int]] = [{} for _ in exprs]
        decoded = [0] * len(exprs)
        for key, kinds in refused.items():
            into = totals[owner(key)]
            for kind, count in kinds.items():
                into[kind] = into.get(kind, 0) + count
        for key, count in written.items():
            decoded[owner(key)] += count

        def entry(key: str, kinds: dict[str, int], decoded: int) -> InputStatus:
            rejected = sum(kinds.values())
            return InputStatus(key=key, received=decoded + rejected, decoded=decoded, rejected=rejected,
                               rejections=rejections(kinds))
        return [*(entry(expr, totals[i], decoded[i]) for i, expr in enumerate(self.key_exprs)),
                *(entry(key, kinds, written.get(key, 0)) for key, kinds in sorted(refused.items())
                  if key not in self.key_exprs)]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: copy and enqueue, nothing else."""
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        if key == self._own_status:
            return
        if len(sample.payload) > MAX_PAYLOAD_BYTES:  # refused by its length, before it is copied
            with self._overflow_lock:
                by_kind = self.oversize.setdefault(key if len(self.oversize) < MAX_REJECTED_KEYS else OTHER_KEYS, {})
                by_kind["oversize"] = by_kind.get("oversize", 0) + 1
            return
        if self.failed.is_set():
            return
        if len(self.queue) < self.queue_size:
            self.queue.append((key, sample.payload.to_bytes(), time.time_ns()))
        else:
            with self._overflow_lock:
                self.overflow += 1
                count = self.overflow
            if self._limiter.should_log(count):
                log.warning("queue full: dropped a sample on %s (%d so far)", sample.key_expr, count)

    def _write_loop(self) -> None:
        """Writer thread: drain the deque; when it is empty, close an old chunk and poll again. A
        write that fails (a full disk) stops recording: :attr:`error` says why, the file keeps the
        chunks written before it (readable up to the last complete one)."""
        try:
            self._drain()
        except OSError as exc:
            self.error = (f"cannot write {self.out.name}: {exc.strerror or exc}"
                          + (" (the disk is full)" if exc.errno == errno.ENOSPC else "") + "; recording stopped")
            log.error("%s: %s", self.error, self.hint)
            self.failed.set()
            self.queue.clear()

    @property
    def hint(self) -> str:
        return (f"{self.out} holds what was written up to its last complete chunk; "
                f"socnav recover {self.out} FIXED.mcap makes it a complete file")

    def _drain(self) -> None:
        core, pending = self.core, self.queue
        while True:
            try:
                while True:
                    if not core.add(*pending.popleft()):
                        self._log_dropped()
            except IndexError:
                pass
            if self._stopping.is_set() and not pending:
                return
            core.tick(time.time_ns())
            time.sleep(IDLE_POLL)

    def _log_dropped(self) -> None:
        count = self.core.stats.dropped
        if self._limiter.should_log(count):
            log.warning("undecodable payload, not recorded (%d so far): %s", count, self.core.stats.last_error)

    @property
    def oversized(self) -> int:
        """Payloads refused by their length alone."""
        with self._overflow_lock:
            return sum(sum(kinds.values()) for kinds in self.oversize.values())

    @property
    def dropped(self) -> int:
        return self.core.stats.dropped + self.overflow + self.oversized

    def report(self) -> dict:
        stats = self.core.stats
        return {"out": str(self.out), "written": self.core.written, "dropped": self.dropped,
                "undecodable": stats.dropped, "queue_overflow": self.overflow,
                "oversize": self.oversized,
                "chunks": stats.chunks, "keys": self.core.counts(), **({"error": self.error} if self.error else {})}

    def close(self) -> dict:
        """Stop receiving, drain the queue, finish the file; returns the final report."""
        for subscriber in self._subscribers:
            try:
                subscriber.undeclare()
            except Exception:  # noqa: BLE001 - the session may already be closing
                pass
        self._stopping.set()
        self._writer.join()
        self.status.close()
        if not self.failed.is_set():
            self.core.finish()
            self._stream.flush()
            os.fsync(self._stream.fileno())
        try:
            self._stream.close()
        except OSError:   # what a full disk kept in the buffer is lost; the file is what was written
            pass
        return self.report()


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--out", required=True, metavar="FILE.mcap", help="MCAP file to write")
    parser.add_argument("--keys", default=None, metavar="EXPR[,EXPR...]",
                        help=f"key expressions, comma-separated, not overlapping (default {keys.ALL})")
    parser.add_argument("--acl", default=None, metavar="FILE",
                        help="the secure profile's ACL (deploy/secure/acl.yaml): record every key expression it "
                             "lets some identity write, instead of --keys")
    parser.add_argument("--chunk-seconds", type=float, default=DEFAULT_CHUNK_SECONDS,
                        help=f"close a chunk after this much log time, s (default {DEFAULT_CHUNK_SECONDS})")
    parser.add_argument("--chunk-bytes", type=int, default=DEFAULT_CHUNK_BYTES,
                        help=f"... or this much data, bytes (default {DEFAULT_CHUNK_BYTES})")
    parser.add_argument("--queue", type=int, default=DEFAULT_QUEUE,
                        help=f"samples buffered between Zenoh and the writer (default {DEFAULT_QUEUE})")
    parser.add_argument("--validate", action="store_true",
                        help="decode every message body too (slower); invalid ones are dropped")
    parser.add_argument("--metadata", action="append", default=[], metavar="NAME=VALUE",
                        help="store in the file's 'socnav' metadata record (repeatable)")
    parser.add_argument("--report", type=float, default=10.0, help="log the counts every this many s")
    parser.add_argument("--robot", action="append", default=None, metavar="ID",
                        help=f"declare the liveliness token in this robot's namespace, so its sim waits for "
                             f"the recorder (repeatable, one recorder for many robots; default {keys.DEFAULT_ROBOT})")
    add_zenoh_arguments(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    if not (args.chunk_seconds > 0 and args.chunk_bytes > 0 and args.queue > 0):
        raise ConfigError("--chunk-seconds, --chunk-bytes and --queue must be positive")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    metadata = name_value_pairs(args.metadata, "--metadata")
    if args.acl is not None and args.keys is not None:
        raise ConfigError("--keys and --acl: give one (--acl records every key the ACL lets anyone write)")
    args.keys = ",".join(acl_written_keys(load_acl(args.acl))) if args.acl else (args.keys or keys.ALL)
    key_expressions(args.keys)
    stop = stop_event()
    with Bus.open(options_from_args(args)) as bus:
        node = RecorderNode(bus, out, args.keys, queue_size=args.queue, chunk_seconds=args.chunk_seconds,
                            chunk_bytes=args.chunk_bytes, validate=args.validate, metadata=metadata,
                            robots=tuple(args.robot or (keys.DEFAULT_ROBOT,)))
        log.info("recording %s into %s", args.keys, out)
        next_report = time.monotonic() + args.report
        while not stop.wait(STOP_POLL) and not node.failed.is_set():
            if time.monotonic() >= next_report:
                next_report += args.report
                log.info("recorded %d, dropped %d", node.core.written, node.dropped)
        if node.failed.is_set():
            node.status.publish()   # the error, on the status key, before the service goes
        report = node.close()
    sys.stdout.write(json.dumps(report) + "\n")
    sys.stdout.flush()
    if node.error:
        print(f"socnav recorder: {node.error}: {node.hint}", file=sys.stderr, flush=True)
        return 1
    log.info("finished %s: %d written, %d dropped", out, report["written"], report["dropped"])
    return 0
