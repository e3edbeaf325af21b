"""``socnav compose``: several services in one OS process, on one Zenoh session.

Like a ROS 2 component container: each ``--service 'NAME ARGS...'`` is a service's own command
line (``sim``, ``pedestrians``, ``local-planner``, ``global-planner``), run on its own thread with
its own node, keys, liveliness token and failure handling, unchanged. What they share is the
session, so a message between two of them is delivered inside the process, without a socket
and the thread wake-ups on both ends of one: the state -> command path of a composed sim and
local planner costs the callback, not the network (``socnav bench control``). Everything else
still sees them as separate services on the bus, and any of them can be moved back out. The
Zenoh flags are the process's (one session) and must not appear in a service's arguments. The
process ends when its first service ends (the sim after its episode, or one that failed); the
others are stopped, and the exit status is that first service's. ``--cpu-latency 0`` keeps the
CPUs from halting while it runs (:func:`shared.node.cpu_latency_request`), as a real-time
deployment tunes its host.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import shlex
import threading

from shared.bus import Bus, add_zenoh_arguments, end_process, options_from_args
from shared.cli import command_parser
from shared.errors import ConfigError, SocnavError
from shared.node import cpu_latency_request, stop_event

log = logging.getLogger("socnav.compose")

SERVICES = {"sim": "services.sim.node", "pedestrians": "services.pedestrians.node",
            "local-planner": "services.local_planner.node", "global-planner": "services.global_planner.node"}
"""The services that can share a process, by command name."""
ZENOH_FLAGS = ("--mode", "--connect", "--listen", "--config", "-c", "--no-multicast", "--tls-ca", "--tls-cert",
               "--tls-key")


def _raise(message: str):
    raise ConfigError(message)


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--service", action="append", required=True, metavar="'NAME ARGS...'",
                        help=f"one service's command line, quoted (repeat; NAME one of {', '.join(SERVICES)})")
    parser.add_argument("--cpu-latency", type=int, default=None, metavar="US",
                        help="hold a PM QoS request (/dev/cpu_dma_latency) that no CPU take longer than US "
                             "microseconds to wake while the process runs (0: never halt; needs root)")
    add_zenoh_arguments(parser)
    return parser


def parse_service(text: str) -> tuple[str, object, argparse.Namespace]:
    """(name, module, its parsed arguments) of one ``--service`` value; ConfigError names it."""
    words = shlex.split(text)
    if not words or words[0] not in SERVICES:
        raise ConfigError(f"--service {text!r}: the first word must be a service: {', '.join(SERVICES)}")
    name = words[0]
    flags = [w for w in words[1:] if w.split("=")[0] in ZENOH_FLAGS]
    if flags:
        raise ConfigError(f"--service {text!r}: {flags[0]} is the process's Zenoh flag (one session): "
                          "give it to socnav compose")
    module = importlib.import_module(SERVICES[name])
    parser = module.build_parser(f"socnav compose --service {name}")
    parser.error = _raise  # raise instead of exiting, so the error can name the --service
    try:
        return name, module, parser.parse_args(words[1:])
    except ConfigError as exc:
        raise ConfigError(f"--service {text!r}: {exc}") from None


def run(args: argparse.Namespace) -> int:
    services = [parse_service(text) for text in args.service]
    names = [name for name, _, _ in services]
    if len(set(names)) != len(names):
        raise ConfigError(f"--service: each service at most once per process, got {', '.join(names)}")
    stop = stop_event()
    finished: list[tuple[str, int]] = []
    lock = threading.Lock()

    def serve(name: str, module, service_args: argparse.Namespace, bus: Bus) -> None:
        code = 1
        try:
            code = int(module.run(service_args, bus=bus, stop=stop) or 0)
        except SocnavError as exc:
            log.error("%s: %s", name, exc)
        except Exception:
            log.exception("%s failed", name)
        finally:
            with lock:
                finished.append((name, code))
            stop.set()

    with cpu_latency_request(args.cpu_latency), Bus.open(options_from_args(args)) as bus:
        threads = [threading.Thread(target=serve, args=(name, module, service_args, bus), name=name, daemon=True)
                   for name, module, service_args in services]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    first, code = finished[0]
    log.info("%s ended first (status %d); stopped %s", first, code, ", ".join(n for n, _ in finished[1:]) or "none")
    end_process(code)
    return code
