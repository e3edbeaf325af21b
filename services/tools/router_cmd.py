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

from shared.bus import Bus, add_zenoh_arguments, options_from_args
from shared.cli import command_parser
from shared.node import stop_event

log = logging.getLogger("socnav.router")


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    add_zenoh_arguments(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    stop = stop_event()
    with Bus.open_router(options) as bus:
        endpoints = bus.endpoints() or options.listen
        log.info("router listening on %s", ", ".join(endpoints))
        sys.stdout.write(json.dumps({"router": endpoints}) + "\n")
        sys.stdout.flush()
        stop.wait()
    return 0
