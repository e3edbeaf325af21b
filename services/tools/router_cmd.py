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
``cmd_vel``. Each such declaration is logged and counted, and the report is the JSON answer to a
query on ``socnav-diag/router/guard`` (``socnav bus`` tools, the ``monitor`` identity).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from dataclasses import replace

import zenoh

from shared import keys
from shared.bus import Bus, add_zenoh_arguments, load_acl, options_from_args, writable_keys
from shared.cli import command_parser
from shared.node import stop_event

log = logging.getLogger("socnav.router")

GUARD_KEY = f"{keys.ROOT}-diag/router/guard"
"""Where the router answers with its guard report (outside ``socnav/**``: never recorded)."""
GUARD_PERIOD = 0.2
"""Seconds between two reads of the router's publisher declarations."""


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
        self.denied: dict[tuple[str, str], dict] = {}
        self.denied_declarations = 0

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
            self.identities = identities
            for gone in set(self.denied) - seen:
                self.denied[gone].setdefault("until", time.time())

    def report(self) -> dict:
        with self._lock:
            return {"router": self.zid, "identities": dict(self.identities),
                    "denied_publisher_declarations": self.denied_declarations,
                    "denied_publishers": [dict(entry) for entry in self.denied.values()]}

    def run(self, stop: threading.Event) -> None:
        while not stop.wait(GUARD_PERIOD):
            try:
                self.poll()
            except Exception:  # noqa: BLE001 - a failed look is retried; the router keeps routing
                log.exception("guard: reading the router's state failed")


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    add_zenoh_arguments(parser)
    parser.add_argument("--acl", default=None, metavar="FILE",
                        help="Zenoh access control (YAML), e.g. deploy/secure/acl.yaml (env SOCNAV_ZENOH_ACL)")
    return parser


def run(args: argparse.Namespace) -> int:
    acl_file = args.acl or os.environ.get("SOCNAV_ZENOH_ACL") or None
    options = replace(options_from_args(args), acl_file=acl_file)
    stop = stop_event()
    with Bus.open_router(options) as bus:
        guard = None
        if acl_file:
            guard = Guard(bus, load_acl(acl_file))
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
