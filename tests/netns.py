"""Other hosts for the tests: Linux network namespaces joined by veth pairs, and a probe.

:class:`Hosts` makes namespaces named ``sn<pid>-<host>`` (loopback up) joined pairwise by veth
pairs on 198.18.<n>.0/24 (RFC 2544's benchmarking range, nothing routes it), runs commands inside
them with ``ip netns exec``, cuts and restores a link, and on exit kills every process left in its
namespaces and deletes them (which deletes the veths too). Traffic goes only to those namespaces.
:func:`unavailable` says why namespaces cannot be had here (not root, no ``ip``, a kernel that
refuses); :func:`require` skips a test for that reason, or fails it under CI, where a skip would hide
that the tests across hosts never ran.

``python tests/netns.py probe --connect EP --robot ID`` joins a router as a client and prints one
JSON line per state, command and event of the robot with the monotonic receive time (the same clock
in every network namespace), so a test can time stops and resumes seen from the sim's host.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PREFIX = f"sn{os.getpid()}"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check,
                          stdin=subprocess.DEVNULL)


def unavailable() -> str | None:
    """Why network namespaces cannot be used here, or None when they can."""
    if sys.platform != "linux":
        return f"network namespaces are Linux only (this is {sys.platform})"
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    name = f"{PREFIX}-check"
    try:
        done = _ip("netns", "add", name, check=False)
    except FileNotFoundError:
        return "no `ip` command (iproute2) to make network namespaces"
    if done.returncode != 0:
        return f"the kernel refuses network namespaces: ip netns add: {done.stderr.strip()}"
    try:
        link = _ip("link", "add", f"{PREFIX}c0", "type", "veth", "peer", "name", f"{PREFIX}c1", check=False)
        if link.returncode != 0:
            return f"the kernel refuses veth pairs: {link.stderr.strip()}"
        _ip("link", "del", f"{PREFIX}c0", check=False)
    finally:
        _ip("netns", "del", name, check=False)
    return None


def require() -> None:
    """Return where network namespaces can be made; else skip the test with the reason why not, or
    under CI (the ``CI`` variable set, not 0/false) fail it (``helpers.skip_or_fail``)."""
    reason = unavailable()
    if reason is not None:
        from helpers import skip_or_fail  # here: the probe (this file as a script) does without them

        skip_or_fail(reason, "the network-namespace tests")


def remove_stale() -> None:
    """Delete the namespaces an earlier test run left behind (``sn<pid>-*`` of a pid that is gone)."""
    for line in _ip("netns", "list", check=False).stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        pid = name[2:].split("-", 1)[0]
        if name.startswith("sn") and "-" in name and pid.isdigit() and not Path(f"/proc/{pid}").exists():
            for stale in _ip("netns", "pids", name, check=False).stdout.split():
                try:
                    os.kill(int(stale), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", name, check=False)


class Hosts:
    """Network namespaces as hosts, joined by veth links: ``with Hosts(["a", "b"], [("a", "b")]) as h``."""

    def __init__(self, names: list[str], links: list[tuple[str, str]]):
        self.names, self.links = list(names), list(links)
        self.ns = {name: f"{PREFIX}-{name}" for name in names}
        self._addr: dict[tuple[str, str], str] = {}
        self._iface: dict[tuple[str, str], str] = {}

    def __enter__(self) -> "Hosts":
        remove_stale()
        try:
            for name in self.names:
                _ip("netns", "add", self.ns[name])
                _ip("-n", self.ns[name], "link", "set", "lo", "up")
            for n, (a, b) in enumerate(self.links):
                ia, ib = f"{PREFIX}{n}{a}"[:15], f"{PREFIX}{n}{b}"[:15]
                _ip("link", "add", ia, "netns", self.ns[a], "type", "veth", "peer", "name", ib, "netns", self.ns[b])
                for host, iface, last in ((a, ia, 1), (b, ib, 2)):
                    address = f"198.18.{n}.{last}"
                    _ip("-n", self.ns[host], "addr", "add", f"{address}/24", "dev", iface)
                    _ip("-n", self.ns[host], "link", "set", iface, "up")
                    peer = b if host == a else a
                    self._addr[(host, peer)] = address
                    self._iface[(host, peer)] = iface
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        for ns in self.ns.values():
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns, check=False)

    def address(self, host: str, seen_from: str) -> str:
        """``host``'s address on its link to ``seen_from``."""
        return self._addr[(host, seen_from)]

    def run_in(self, host: str, argv: list[str]) -> list[str]:
        """``argv`` run inside ``host``'s namespace."""
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def socnav(self, host: str, *args: str) -> list[str]:
        return self.run_in(host, [sys.executable, "-m", "services.cli", *args])

    def probe(self, host: str, connect: str, robot: str = "robotino") -> list[str]:
        return self.run_in(host, [sys.executable, str(Path(__file__).resolve()), "probe", "--connect", connect,
                                  "--robot", robot])

    def set_link(self, a: str, b: str, up: bool) -> float:
        """Take the a-b link down (both ends lose carrier) or up; the monotonic time just before."""
        before = time.monotonic()
        _ip("-n", self.ns[a], "link", "set", self._iface[(a, b)], "up" if up else "down")
        return before

    def pids(self, host: str) -> set[int]:
        """The processes running in ``host``'s namespace now."""
        return {int(pid) for pid in _ip("netns", "pids", self.ns[host], check=False).stdout.split()}


def read_probe(path: Path) -> list[dict]:
    """The complete JSON lines a probe has written so far."""
    lines = path.read_text(encoding="utf-8", errors="replace").split("\n")[:-1]
    return [json.loads(line) for line in lines if line.startswith("{")]


def _probe(connect: str, robot: str) -> int:
    sys.path.insert(0, str(REPO))
    from shared import keys
    from shared.bus import Bus, ZenohOptions
    from shared.messages import EpisodeEvent, RobotState, VelocityCommand

    lock = threading.Lock()

    def emit(record: dict) -> None:
        with lock:
            sys.stdout.write(json.dumps(record) + "\n")
            sys.stdout.flush()

    robot_keys = keys.RobotKeys(robot)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    with Bus.open(ZenohOptions(mode="client", connect=[connect], multicast=False)) as bus:
        bus.subscribe(robot_keys.state, RobotState, lambda _k, m: emit(
            {"t": time.monotonic(), "state": m.seq, "x": m.x, "y": m.y, "speed": (m.vx ** 2 + m.vy ** 2) ** 0.5}))
        bus.subscribe(robot_keys.cmd_vel, VelocityCommand, lambda _k, m: emit(
            {"t": time.monotonic(), "cmd": m.seq, "source": m.source}))
        bus.subscribe(robot_keys.events, EpisodeEvent, lambda _k, m: emit(
            {"t": time.monotonic(), "event": m.kind}))
        emit({"t": time.monotonic(), "ready": True})
        done.wait()
    return 0


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("action", choices=["probe"])
    parser.add_argument("--connect", required=True)
    parser.add_argument("--robot", default="robotino")
    arguments = parser.parse_args()
    sys.exit(_probe(arguments.connect, arguments.robot))
