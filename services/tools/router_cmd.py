"""``socnav router --listen ENDPOINT``: a Zenoh router in a Python session, the hub of a stack.

Every other node of a stack connects to it as a client, so each message goes node -> router ->
node and every node reaches every other one from the start, without waiting for peers to find
each other. No ``zenohd`` is needed. Once it listens it prints one JSON line,
``{"router": [endpoints]}``, with the ports it actually bound (``tcp/127.0.0.1:0`` lets the OS
pick one, so a launcher never races for a free port); SIGINT/SIGTERM close it.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

import zenoh

from shared.bus import add_zenoh_arguments, options_from_args
from shared.errors import ConfigError
from shared.node import stop_event

log = logging.getLogger("socnav.router")


def bound_endpoints(session: zenoh.Session) -> list[str]:
    """The locators the session listens on, from its own admin space."""
    zid = str(session.info.zid())
    for reply in session.get(f"@/{zid}/router", timeout=10.0):
        if reply.ok is None:
            continue
        try:
            return list(json.loads(reply.ok.payload.to_string()).get("locators", []))
        except (ValueError, UnicodeDecodeError, AttributeError):
            continue
    return []


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_zenoh_arguments(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    if options.mode not in (None, "router"):
        raise ConfigError(f"--mode: a router runs in router mode, not {options.mode!r}")
    if not options.listen:
        raise ConfigError("--listen: a router needs an endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    options.mode = "router"
    stop = stop_event()
    config = options.to_config()
    config.insert_json5("adminspace", json.dumps({"enabled": True, "permissions": {"read": True, "write": False}}))
    try:
        session = zenoh.open(config)
    except Exception as exc:  # noqa: BLE001 - zenoh raises ZError with a message
        raise ConfigError(f"--listen: cannot open the router on {', '.join(options.listen)}: {exc}") from None
    try:
        endpoints = bound_endpoints(session) or options.listen
        log.info("router listening on %s", ", ".join(endpoints))
        sys.stdout.write(json.dumps({"router": endpoints}) + "\n")
        sys.stdout.flush()
        stop.wait()
    finally:
        session.close()
    return 0
