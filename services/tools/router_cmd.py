"""``socnav router --listen ENDPOINT``: a Zenoh router in a Python session, the hub of a stack.

Every other node of a stack connects to it as a client, so each message goes node -> router ->
node and every node reaches every other one from the start, without waiting for peers to find
each other. No ``zenohd`` is needed. Once it listens it prints one JSON line,
``{"router": [endpoints]}``, with the ports it actually bound (``tcp/127.0.0.1:0`` lets the OS
pick one, so a launcher never races for a free port); SIGINT/SIGTERM close it.

Secure profile (``deploy/secure/``): with ``--tls-ca/--tls-cert/--tls-key`` it listens on ``tls/``
only and admits only clients with a certificate its CA signed; ``--acl deploy/secure/acl.yaml``
adds Zenoh's access control by certificate name (default deny). It then also keeps a guard report
from its own routing state: which identity (the certificate name of each link) declared a publisher
on a key the ACL does not let it write, e.g. a client with the pedestrians' certificate publishing
``cmd_vel``. It also reads Zenoh's own log (:class:`ZenohLog`): every connection refused in the TLS
handshake (no certificate, or one another CA signed) and every message the ACL denied at ingress
(a publication or a subscription, by identity and key). Each is logged and counted, and the report
is the JSON answer to a query on ``socnav-diag/router/guard`` (``socnav bus`` tools, the
``monitor`` identity).

``--make-certs DIR`` first makes the secure profile's certificates in DIR where they are missing
(``socnav certs make --out DIR``: the CA is reused, present certificates kept), so that a first
``docker compose up`` needs no set-up step: the other services wait for their certificate files.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import logging
import os
import re
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import zenoh

from shared import keys
from shared.bus import Bus, RateLimitedLog, add_zenoh_arguments, load_acl, options_from_args, writable_keys
from shared.cli import command_parser
from shared.node import stop_event

log = logging.getLogger("socnav.router")

GUARD_KEY = f"{keys.ROOT}-diag/router/guard"
"""Where the router answers with its guard report (outside ``socnav/**``: never recorded)."""
GUARD_PERIOD = 0.2
"""Seconds between two reads of the router's publisher declarations."""
ZENOH_LOG_FILTER = "warn,zenoh::net::routing::interceptor::access_control=trace"
"""Zenoh's log as the guard reads it: warnings (the refused handshakes among them) and the ACL's
decisions (``RUST_LOG``, when set, replaces it)."""
LOG_PIPE_BYTES = 1 << 20
"""The pipe Zenoh's log goes into, enlarged from Linux's 64 KiB (a few hundred lines)."""
LOG_CHUNK_BYTES = 1 << 16
LOG_BACKLOG_BYTES = 64 << 20
"""Zenoh's log read but not yet parsed, at most; what arrives past it is dropped and counted."""
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_LINE = re.compile(r"^\S+\s+(?P<level>[A-Z]+)\s+.*?(?P<target>[a-z_]+(?:::[a-z_]+)+): (?P<text>.*)$")
_HINT = re.compile(r"\. Hint: .*$")
_DENIED = re.compile(r"Using cached result: (?P<zid>[0-9a-f]+) is unauthorized to (?P<action>[A-Za-z /]+?) "
                     r"\(ingress\) on (?P<key>\S+)")
_UNKNOWN = re.compile(r"(?P<zid>[0-9a-f]+) did not match any configured ACL subject")


def may_write(writable: dict[str, list[zenoh.KeyExpr]], identity: str | None, key: str,
              default_allow: bool = False) -> bool:
    """Whether the identity may ``put`` on ``key`` (:func:`writable_keys`); an identity no subject
    names gets the default permission."""
    exprs = writable.get(identity or "")
    if exprs is None:
        return default_allow
    return any(expr.includes(zenoh.KeyExpr(key)) for expr in exprs)


class Guard:
    """Publisher declarations the ACL denies, read from the router's admin space (who declared a
    publisher on which key) and its links (the certificate name each client presented)."""

    def __init__(self, bus: Bus, acl: dict):
        self.bus = bus
        self.default_allow = acl.get("default_permission") == "allow"
        self.writable = writable_keys(acl)
        self.zid = str(bus.session.info.zid())
        self._lock = threading.Lock()
        self.identities: dict[str, str | None] = {}
        """Every link's certificate name by zid, also of links gone since."""
        self.denied: dict[tuple[str, str], dict] = {}
        self.denied_declarations = 0
        self.refused_connections = 0
        self.refused_reasons: Counter[str] = Counter()
        self.denied_messages: dict[tuple[str, str, str], dict] = {}
        self.denied_message_count = 0
        self.unknown_identities = 0
        self._log_limit = RateLimitedLog()
        self.log_counts: Callable[[], dict[str, int]] | None = None
        """What its :class:`ZenohLog` read and dropped (``ZenohLog.counts``), once it has one."""

    def identity(self, zid: str) -> str | None:
        """The certificate name of link ``zid`` (looked up afresh when not seen yet)."""
        with self._lock:
            if zid in self.identities:
                return self.identities[zid]
        links = {str(link.zid): link.auth_identifier for link in self.bus.session.info.links()}
        with self._lock:
            self.identities.update(links)
            return self.identities.get(zid)

    def refused(self, reason: str) -> None:
        """A connection refused in the TLS handshake, for ``reason`` (Zenoh's words)."""
        with self._lock:
            self.refused_connections += 1
            self.refused_reasons[reason] += 1
            count = self.refused_connections
        if self._log_limit.should_log(count):
            log.warning("refused a connection in the TLS handshake: %s (%d so far)", reason, count)

    def denied_message(self, zid: str, action: str, key: str) -> None:
        """A message the ACL denied at ingress: ``action`` (Zenoh's word, e.g. Put, Declare
        Subscriber) on ``key`` from link ``zid``."""
        identity = self.identity(zid)
        with self._lock:
            self.denied_message_count += 1
            entry = self.denied_messages.setdefault(
                (zid, action, key), {"identity": identity, "zid": zid, "action": action, "key": key, "count": 0})
            entry["count"] += 1
            first = entry["count"] == 1
            count = self.denied_message_count
        if first:
            log.warning("denied: %s (zid %s) may not %s on %s (%d denied messages so far)",
                        identity or "an unknown identity", zid, action.lower(), key, count)

    def unknown_identity(self) -> None:
        """A client whose certificate name no ACL subject lists (everything it does is denied)."""
        with self._lock:
            self.unknown_identities += 1

    def poll(self) -> None:
        """One look at the links and the publisher declarations; new denied ones are logged."""
        identities = {str(link.zid): link.auth_identifier for link in self.bus.session.info.links()}
        prefix = f"@/{self.zid}/router/publisher/"
        seen = set()
        for reply in self.bus.session.get(prefix + "**", timeout=5.0):
            if reply.ok is None:
                continue
            key = str(reply.ok.key_expr)[len(prefix):]
            try:
                clients = json.loads(reply.ok.payload.to_string()).get("clients", [])
            except (ValueError, UnicodeDecodeError):
                continue
            for zid in clients:
                identity = identities.get(zid)
                if may_write(self.writable, identity, key, self.default_allow):
                    continue
                seen.add((zid, key))
                with self._lock:
                    if (zid, key) in self.denied:
                        continue
                    self.denied_declarations += 1
                    self.denied[(zid, key)] = {"identity": identity, "zid": zid, "key": key, "since": time.time()}
                    count = self.denied_declarations
                log.warning("denied publisher: %s (zid %s) declared a publisher on %s, which the ACL does not "
                            "let it write (%d so far)", identity or "an unknown identity", zid, key, count)
        with self._lock:
            self.identities.update(identities)
            for gone in set(self.denied) - seen:
                self.denied[gone].setdefault("until", time.time())

    def report(self) -> dict:
        with self._lock:
            return {"router": self.zid, "identities": dict(self.identities),
                    "denied_publisher_declarations": self.denied_declarations,
                    "denied_publishers": [dict(entry) for entry in self.denied.values()],
                    "refused_connections": self.refused_connections,
                    "refused_reasons": dict(self.refused_reasons),
                    "denied_messages": self.denied_message_count,
                    "denied": [dict(entry) for entry in self.denied_messages.values()],
                    "unknown_identities": self.unknown_identities,
                    "zenoh_log": self.log_counts() if self.log_counts is not None else None}

    def run(self, stop: threading.Event) -> None:
        while not stop.wait(GUARD_PERIOD):
            try:
                self.poll()
            except Exception:  # noqa: BLE001 - a failed look is retried; the router keeps routing
                log.exception("guard: reading the router's state failed")


class ZenohLog:
    """Zenoh's own log, read back by the router: the Rust library writes it on file descriptor 1,
    which is turned into a pipe (Python's ``sys.stdout`` keeps the real one, so the endpoints line
    is unchanged). A refused TLS handshake and an ACL denial go to the :class:`Guard`; other
    warnings and errors to the router's log, the rest (the ACL's allowed decisions) nowhere.

    Zenoh writes a line for each decision of the ACL, two for every sample it routes, from the very
    threads that route them: had the pipe filled, every message of the stack would have waited for
    this reader. So routing never waits for it: the pipe's end Zenoh writes on never blocks (a line
    that does not fit is Zenoh's logger's to drop, and it says so on stderr), one thread only moves
    what arrives into memory, and another parses it (``handle``, by default :meth:`line`). Past
    :data:`LOG_BACKLOG_BYTES` not yet parsed, what arrives is dropped and counted."""

    def __init__(self, handle: Callable[[str], None] | None = None):
        self.guard: Guard | None = None
        """Set once the router's session is open; lines before it count for nothing."""
        self.handle = handle or self.line
        self.lines = 0
        self.dropped_lines = 0
        self._backlog: deque[bytes] = deque()
        self._backlog_bytes = 0
        self._closed = False
        self._cond = threading.Condition()
        self._drop_log = RateLimitedLog()

    def start(self) -> None:
        real_stdout = os.dup(1)
        read_end, write_end = os.pipe()
        try:
            fcntl.fcntl(write_end, fcntl.F_SETPIPE_SZ, LOG_PIPE_BYTES)
        except OSError:  # above /proc/sys/fs/pipe-max-size: the default size serves, the backlog absorbs
            pass
        os.set_blocking(write_end, False)
        sys.stdout.flush()
        os.dup2(write_end, 1)
        os.close(write_end)
        sys.stdout = os.fdopen(real_stdout, "w", buffering=1, encoding="utf-8")
        zenoh.init_log_from_env_or(ZENOH_LOG_FILTER)
        threading.Thread(target=self._drain, args=(read_end,), name="router-zenoh-log-drain", daemon=True).start()
        threading.Thread(target=self._parse, name="router-zenoh-log", daemon=True).start()

    def counts(self) -> dict[str, int]:
        with self._cond:
            return {"lines": self.lines, "dropped_lines": self.dropped_lines, "backlog_bytes": self._backlog_bytes}

    def _drain(self, fd: int) -> None:
        """Move what the pipe holds into the backlog, and nothing else (no logging, no Zenoh)."""
        while chunk := os.read(fd, LOG_CHUNK_BYTES):
            with self._cond:
                if self._backlog_bytes + len(chunk) > LOG_BACKLOG_BYTES:
                    self.dropped_lines += max(1, chunk.count(b"\n"))
                else:
                    self._backlog.append(chunk)
                    self._backlog_bytes += len(chunk)
                self._cond.notify()
        with self._cond:
            self._closed = True
            self._cond.notify()

    def _parse(self) -> None:
        partial = b""
        reported_drops = 0
        while True:
            with self._cond:
                while not self._backlog and not self._closed:
                    self._cond.wait()
                if not self._backlog:
                    return
                chunk = self._backlog.popleft()
                self._backlog_bytes -= len(chunk)
                dropped = self.dropped_lines
            if dropped > reported_drops:
                reported_drops = dropped
                if self._drop_log.should_log(dropped):
                    log.warning("guard: %d lines of Zenoh's log dropped unread (over %d MiB behind)",
                                dropped, LOG_BACKLOG_BYTES >> 20)
            *whole, partial = (partial + chunk).split(b"\n")
            if len(partial) > LOG_CHUNK_BYTES:  # no line is that long: not a log line, dropped
                partial = b""
            with self._cond:
                self.lines += len(whole)
            for raw in whole:
                try:
                    self.handle(raw.decode("utf-8", "replace"))
                except Exception:  # noqa: BLE001 - one odd line must not end the reading
                    log.exception("guard: reading Zenoh's log line %r failed", raw[:200])

    def line(self, raw: str) -> None:
        """One line of Zenoh's log."""
        match = _LINE.match(_ANSI.sub("", raw).strip())
        if match is None:
            return
        level, target, text = match["level"], match["target"], match["text"]
        if self.guard is None:
            if level in ("WARN", "ERROR"):
                log.warning("zenoh: %s: %s", target, _HINT.sub("", text))
        elif target.startswith("zenoh_link_tls") and level in ("WARN", "ERROR"):
            self.guard.refused(_HINT.sub("", text))
        elif (denied := _DENIED.search(text)) is not None:
            self.guard.denied_message(denied["zid"], denied["action"], denied["key"])
        elif _UNKNOWN.search(text) is not None:
            self.guard.unknown_identity()
        elif level in ("WARN", "ERROR"):
            log.warning("zenoh: %s: %s", target, _HINT.sub("", text))


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    add_zenoh_arguments(parser)
    parser.add_argument("--acl", default=None, metavar="FILE",
                        help="Zenoh access control (YAML), e.g. deploy/secure/acl.yaml (env SOCNAV_ZENOH_ACL)")
    parser.add_argument("--make-certs", default=None, metavar="DIR",
                        help="first make the secure profile's certificates in DIR where missing (socnav certs make)")
    return parser


def run(args: argparse.Namespace, zenoh_log: ZenohLog | None = None) -> int:
    """The router until SIGINT/SIGTERM; ``zenoh_log`` reads Zenoh's log under an ACL (a new
    :class:`ZenohLog` when None)."""
    acl_file = args.acl or os.environ.get("SOCNAV_ZENOH_ACL") or None
    options = replace(options_from_args(args), acl_file=acl_file)
    if args.make_certs:
        from services.tools.certs_cmd import make_default  # cryptography only for a router that makes them

        written = make_default(Path(args.make_certs), *([Path(acl_file)] if acl_file else []))
        log.info("certificates in %s: %s", args.make_certs,
                 f"made {', '.join(written)}" if written else "all present, none made")
    stop = stop_event()
    if acl_file:
        zenoh_log = zenoh_log or ZenohLog()
        zenoh_log.start()
    with Bus.open_router(options) as bus:
        guard = None
        if acl_file:
            guard = zenoh_log.guard = Guard(bus, load_acl(acl_file))
            guard.log_counts = zenoh_log.counts
            queryable = bus.session.declare_queryable(
                GUARD_KEY, lambda query: query.reply(GUARD_KEY, json.dumps(guard.report())))
            threading.Thread(target=guard.run, args=(stop,), name="router-guard", daemon=True).start()
        endpoints = bus.endpoints() or options.listen
        log.info("router listening on %s%s", ", ".join(endpoints), " (access control on)" if acl_file else "")
        sys.stdout.write(json.dumps({"router": endpoints}) + "\n")
        sys.stdout.flush()
        stop.wait()
        if guard is not None:
            queryable.undeclare()
            log.info("guard: %s", json.dumps(guard.report()))
    return 0
