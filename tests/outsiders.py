"""Outsiders against a secure router (tests/test_secure.py for processes, tests/test_compose.py for the
compose stack): sessions with no certificate, with one of another CA, and with valid certificates of
the wrong name, each trying to subscribe to the robot's state and to drive it on ``cmd_vel``."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from helpers import Collector, wait_until
from services.stack.launch import secure_options
from shared.bus import CONTROL, Bus, ZenohOptions
from shared.errors import UnavailableError
from shared.keys import RobotKeys
from shared.messages import RobotState, VelocityCommand

ROBOT = RobotKeys()
WRONG_NAMES = ("intruder", "sim")
"""Valid certificates of the stack's CA: a name no ACL subject lists, and the sim's, which may
write the state but neither read it nor command the robot."""
SOURCE = "outsider"
"""The ``source`` of every command an outsider sends (a command that got through would say so)."""
COMMANDS = 150
"""Commands each outsider with a certificate sends, at 100 Hz at most (1.5 s or more)."""


@dataclass
class Attack:
    """What each outsider got: sessions refused at the handshake, and for the ones that connected,
    the states they heard and the commands they sent."""

    refused: dict[str, bool] = field(default_factory=dict)
    states_heard: dict[str, int] = field(default_factory=dict)
    commands_sent: dict[str, int] = field(default_factory=dict)


def attack(port: int, certs: Path, stranger: Path, host: str = "127.0.0.1") -> Attack:
    """Every outsider against the router at ``tls/HOST:PORT`` (``certs``: the stack's directory, whose
    CA signed ``intruder``; ``stranger``: a directory of another CA), the wrong names subscribed to
    the state while each publishes :data:`COMMANDS` commands."""
    result = Attack()
    endpoint = f"tls/{host}:{port}"
    strangers = {
        "plain tcp, no certificate": ZenohOptions(mode="client", connect=[f"tcp/{host}:{port}"], multicast=False),
        "tls without a certificate": ZenohOptions(mode="client", connect=[endpoint], multicast=False,
                                                  tls_ca=str(certs / "ca.pem")),
        "a certificate of another CA": ZenohOptions(mode="client", connect=[endpoint], multicast=False,
                                                    **{**secure_options(stranger, "local-planner"),
                                                       "tls_ca": str(certs / "ca.pem")}),
    }
    for what, options in strangers.items():
        try:
            Bus.open(options).close()
            result.refused[what] = False
        except UnavailableError:
            result.refused[what] = True
    buses = [Bus.open(ZenohOptions(mode="client", connect=[endpoint], multicast=False, **secure_options(certs, name)))
             for name in WRONG_NAMES]
    try:
        heard = {name: 0 for name in WRONG_NAMES}
        lock = threading.Lock()

        def count(name: str):
            def on_sample(_sample: zenoh.Sample) -> None:
                with lock:
                    heard[name] += 1
            return on_sample

        publishers = {}
        for name, bus in zip(WRONG_NAMES, buses):
            bus.session.declare_subscriber(ROBOT.state, count(name))
            publishers[name] = bus.publisher(ROBOT.cmd_vel, VelocityCommand, CONTROL)
        sent = dict.fromkeys(WRONG_NAMES, 0)
        for seq in range(COMMANDS):
            for name, publisher in publishers.items():
                publisher.put(VelocityCommand(stamp=seq * 0.01, seq=seq, vx=0.8, vy=0.0, omega=1.0, source=SOURCE))
                sent[name] += 1
            time.sleep(0.01)  # the outsiders' 100 Hz pace, not a wait for anything
        with lock:
            result.states_heard = dict(heard)
        result.commands_sent = sent
    finally:
        for bus in buses:
            bus.close()
    return result


def state_is_published(bus: Bus, timeout: float = 30.0) -> int:
    """States a legitimate reader hears, waiting up to ``timeout`` s for five (the attack's control)."""
    states = Collector(bus, ROBOT.state, RobotState)
    wait_until(lambda: len(states.messages()) >= 5, timeout)
    return len(states.messages())
