"""``socnav launch STACK.yaml``: a stack's nodes as local processes, for machines without containers.

The same nodes, commands and parameters as ``docker compose`` (both come from the stack file):
the router first (``listen`` unset: a loopback port the OS picks), then every other node that runs
with the given ``--param NAME=VALUE`` as a client of it. The parameters are checked before anything
starts: ``planner`` is a navigator, as ``--planner`` is everywhere (``planner=cnp`` runs the global
CNP and ``cnp-switch-fallback``; ``socnav planners`` lists them), and the name metrics.json gives
what drives follows from it. Each node's output is printed line by line, prefixed by its name
(``--logs DIR`` also keeps ``DIR/<node>.log``). A node that exits is restarted by its ``restart``
policy (``on-failure``, ``unless-stopped``; the delay doubles from 0.5 s to 8 s, ``--max-restarts``
times in a row at most, a node that ran 30 s counting afresh), except after a usage error (exit
status 2: it would fail the same way again); one that fails otherwise stops the run. The sim is never
restarted: its exit (or, when it runs elsewhere, the outcome it publishes) ends the episode, as
``compose up --abort-on-container-exit --exit-code-from sim`` does. Ctrl-C (SIGINT) or SIGTERM stops
every node in order (sim, the others, the recorder, the router; SIGKILL after ``--grace`` s, or at a
second Ctrl-C).

Exit status: the episode's outcome: 0 success, 3 collision, 4 timeout, 5 stopped (``--max-ticks``),
1 a node failed or the run ended without an outcome, 2 a bad stack file or parameter, 130 Ctrl-C.

Other hosts: every host launches the same stack file with the same parameters and picks its nodes
with ``--only`` / ``--skip``; a node left out still counts as a participant the sim waits for. The
host with the router sets ``listen`` (e.g. ``tls/0.0.0.0:7447`` with ``--secure DIR``), the others
leave the router out and set ``connect`` (e.g. ``tls/HOST:7447``, with the same DIR's certificates);
a node started before the router listens fails and is restarted by its policy until it connects::

    socnav launch deploy/stacks/episode.yaml --secure certs --param scenario=S.json --param timing=realtime \\
        --param listen=tls/0.0.0.0:7447 --skip local-planner              # on the laptop
    socnav launch deploy/stacks/episode.yaml --secure certs --param scenario=S.json --param timing=realtime \\
        --param connect=tls/LAPTOP:7447 --only local-planner              # on the robot

A plain ``listen`` beyond loopback (``tcp/0.0.0.0:7447``) admits anyone who reaches the host and is
refused unless ``--insecure`` says the network is trusted (then passed to the router).

A list parameter (its default is a list, e.g. ``metadata``, ``peers``) takes one item per
``--param``; ``NAME=`` alone makes a list empty and any other parameter unset.

Secure profile: ``--secure DIR`` (the same as ``--param certs=DIR``, for a stack with a ``certs``
parameter) runs every node over mutual TLS with its own certificate from DIR (``socnav certs make
--out DIR``) and the router with ``deploy/secure/acl.yaml``; the router listens on ``tls/`` (by
default a loopback port the OS picks) and the launcher follows the events as ``monitor``.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from services.stack.launch import CERTS, GRACE, MAX_RESTARTS, Launch
from shared import stack as stacks
from shared.cli import command_parser
from shared.errors import ConfigError


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("file", metavar="STACK.yaml", help="a stack file, e.g. deploy/stacks/episode.yaml")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="a stack parameter (repeatable; see `socnav stack check FILE`)")
    parser.add_argument("--only", default=None, metavar="NODE,...", help="run only these nodes here")
    parser.add_argument("--skip", default="", metavar="NODE,...",
                        help="do not run these nodes here (they run on another host)")
    parser.add_argument("--secure", default=None, metavar="DIR",
                        help="mutual TLS and the ACL with the certificates in DIR (socnav certs make): --param certs=DIR")
    parser.add_argument("--insecure", action="store_true",
                        help="let the router listen on a plain tcp/ endpoint beyond loopback (anyone who reaches "
                             "it can drive the robot; --secure DIR instead)")
    parser.add_argument("--logs", default=None, metavar="DIR", help="also write each node's output to DIR/<node>.log")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="stop everything after S s of wall time (exit status 1)")
    parser.add_argument("--max-restarts", type=int, default=MAX_RESTARTS,
                        help=f"restarts of a node in a row before the run fails (default {MAX_RESTARTS})")
    parser.add_argument("--grace", type=float, default=GRACE,
                        help=f"seconds between SIGTERM and SIGKILL at shutdown (default {GRACE:g})")
    return parser


def parse_params(stack: stacks.Stack, items: list[str]) -> dict:
    """``--param NAME=VALUE`` items: a list parameter collects its items, any other takes one value."""
    given: dict = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ConfigError(f"--param: expected NAME=VALUE, got {item!r}")
        if isinstance(stack.params.get(name), list):
            given.setdefault(name, [])
            if value:
                given[name].append(value)
        elif name in given:
            raise ConfigError(f"--param: {name} given twice (not a list parameter)")
        else:
            given[name] = value if value else None
    stack.resolve(given)  # undeclared names are errors naming the file
    return given


def _names(text: str | None) -> list[str] | None:
    return None if text is None else [name.strip() for name in text.split(",") if name.strip()]


def run(args: argparse.Namespace) -> int:
    if args.max_restarts < 0 or args.grace <= 0 or (args.timeout is not None and args.timeout <= 0):
        raise ConfigError("--max-restarts must be >= 0, --grace and --timeout positive")
    stack = stacks.load(args.file)
    params = parse_params(stack, args.param)
    if args.secure is not None:
        if CERTS not in stack.params:
            raise ConfigError(f"--secure: {stack.source} has no {CERTS} parameter (no secure profile)")
        if params.get(CERTS) not in (None, args.secure):
            raise ConfigError(f"--secure: {args.secure} and --param {CERTS}={params[CERTS]} disagree")
        params[CERTS] = args.secure
    launch = Launch(stack, params, only=_names(args.only), skip=_names(args.skip) or [], output=sys.stdout,
                    log_level=logging.getLevelName(logging.getLogger().getEffectiveLevel()),
                    log_dir=Path(args.logs) if args.logs else None, max_restarts=args.max_restarts,
                    grace=args.grace, insecure=args.insecure)
    stop = threading.Event()
    received: list[int] = []

    def handler(signum, _frame) -> None:
        received.append(signum)
        if len(received) > 1:
            launch.grace = 0.0  # a second Ctrl-C: no more waiting
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return launch.run(stop, args.timeout, signalled=lambda: received[0] if received else None)
