"""A stack file (``deploy/stacks/*.yaml``) started as OS processes, and ``socnav run --distributed``.

:class:`StackLauncher` starts the router of the stack on a free tcp/127.0.0.1 port (multicast
off) and waits until it listens, then every other node that runs with the given parameters, in
file order, as a client of the router. When the clock node (the sim) has finished the episode and
exited, the other nodes get SIGTERM, the reporting ones (the recorder) after the rest, the router
last. Children run in their own process groups and are always killed on any error or timeout.
Each child's output goes to ``DIR/<node>.log``.

:class:`Launch` is ``socnav launch STACK.yaml``: the same nodes supervised for a user, on one host
or, with ``only``/``skip``, the part of a stack one host runs: output prefixed by node, restart
policies, an ordered shutdown on the episode's end, a failed node or a signal, and the episode's
outcome as the exit status (:data:`OUTCOME_STATUS`).
"""

from __future__ import annotations

import collections
import json
import math
import os
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from services.planners import navigator
from services.stack.params import check_params, resolve_planners
from shared import keys
from shared import stack as stacks
from shared.bus import load_acl
from shared.errors import SocnavError

REPO = Path(__file__).resolve().parents[2]
"""The checkout (or installed tree) holding ``services/``, ``shared/`` and ``deploy/``."""
STACKS = REPO / "deploy" / "stacks"
"""The stack files."""
ACL = REPO / "deploy" / "secure" / "acl.yaml"
"""The secure profile's access control: who may do what, by certificate name."""
MONITOR = "monitor"
"""The identity of read-only tools in the secure profile (the launcher's observer)."""
CERTS = "certs"
"""The stack parameter naming a certificate directory (``socnav certs make``): the secure profile."""


def acl_identities(path: Path = ACL) -> list[str]:
    """Every certificate name an ACL file's subjects list, in file order."""
    acl = load_acl(str(path))
    return list(dict.fromkeys(name for subject in acl["subjects"] for name in subject.get("cert_common_names", [])))


def secure_options(certs, identity: str) -> dict[str, str]:
    """The :class:`ZenohOptions` TLS fields of one identity of a certificate directory."""
    certs = Path(str(certs))
    return {"tls_ca": str(certs / "ca.pem"), "tls_cert": str(certs / f"{identity}.pem"),
            "tls_key": str(certs / f"{identity}.key")}


PATH_PARAMS = ("scenario", "out", "recording", "certs")
"""Stack parameters that name a file or directory of the caller's. Nodes run in the checkout (the
stack files' own paths, such as deploy/secure/acl.yaml, are relative to it), so these are made
absolute from the caller's working directory before any node starts."""


def absolute_paths(params: dict[str, Any]) -> dict[str, Any]:
    """``params`` with every set :data:`PATH_PARAMS` entry absolute (relative to the working directory)."""
    return {name: str(Path(value).resolve()) if name in PATH_PARAMS and value not in (None, "") else value
            for name, value in params.items()}


def default_listen(params: dict[str, Any]) -> str:
    """A loopback port the OS picks: ``tls/`` in the secure profile (``certs`` set), else ``tcp/``."""
    if params.get(CERTS) is not None:
        certs = Path(str(params[CERTS]))
        if not (certs / "ca.pem").is_file():
            raise stacks.StackError(f"params.{CERTS}: {certs} holds no ca.pem (make it with "
                                    f"`socnav certs make --out {certs}`)")
        return "tls/127.0.0.1:0"
    return "tcp/127.0.0.1:0"


def load_stack(name: str) -> stacks.Stack:
    """``deploy/stacks/<name>.yaml`` of the checkout."""
    path = STACKS / f"{name}.yaml"
    if not path.is_file():
        raise stacks.StackError(f"{path}: no such stack file (an installed copy without the checkout?)")
    return stacks.load(path)


class DistributedRunError(SocnavError):
    """The distributed episode did not complete (a service failed or the run timed out)."""


def kill_group(child: subprocess.Popen, sig: int) -> None:
    """Send ``sig`` to a child's whole process group (it runs in a session of its own)."""
    try:
        os.killpg(child.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def kill_all(children, timeout: float = 5.0) -> None:
    """SIGKILL every child still running (its whole process group) and reap them all."""
    children = list(children)
    for child in children:
        if child.poll() is None:
            kill_group(child, signal.SIGKILL)
    for child in children:
        try:
            child.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pass


def _tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


class ServiceGroup:
    """The ``socnav`` service processes of one run.

    Each child runs in its own process group with its output in ``DIR/<name>.log`` (stdout may be
    captured instead); leaving the ``with`` block kills every child still alive and closes the logs,
    so no process outlives the run, whatever happened.
    """

    def __init__(self, out: Path, log_level: str = "INFO"):
        self.out, self.log_level = out, log_level
        self.children: dict[str, subprocess.Popen] = {}
        self._logs: list = []

    def start(self, name: str, args: list[str], capture_stdout: bool = False) -> subprocess.Popen:
        log_file = open(self.out / f"{name}.log", "w", encoding="utf-8")
        self._logs.append(log_file)
        child = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "--log-level", self.log_level, *args],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE if capture_stdout else log_file,
            stderr=log_file, env=dict(os.environ, PYTHONUNBUFFERED="1"), cwd=REPO,
            start_new_session=True, text=True)
        self.children[name] = child
        return child

    def wait_for(self, main: str, deadline: float) -> None:
        """Wait until ``main`` exits with code 0; any other child exiting first is an error."""
        child = self.children[main]
        while child.poll() is None:
            for name, other in self.children.items():
                if name != main and other.poll() is not None:
                    raise DistributedRunError(f"{name} exited with code {other.returncode} during the "
                                              f"episode:\n{self.tail(name)}")
            if time.monotonic() > deadline:
                raise DistributedRunError("the episode did not finish in time")
            time.sleep(0.05)
        if child.returncode != 0:
            raise DistributedRunError(f"{main} exited with code {child.returncode}:\n{self.tail(main)}")

    def stop(self, names: list[str], deadline: float) -> None:
        """SIGTERM the named children and wait (bounded) for them to finish cleanly."""
        for name in names:
            kill_group(self.children[name], signal.SIGTERM)
        for name in names:
            try:
                self.children[name].wait(timeout=max(1.0, min(10.0, deadline - time.monotonic())))
            except subprocess.TimeoutExpired:
                pass

    def tail(self, name: str) -> str:
        return _tail(self.out / f"{name}.log")

    def __enter__(self) -> "ServiceGroup":
        return self

    def __exit__(self, *exc: object) -> None:
        kill_all(self.children.values())
        for log_file in self._logs:
            log_file.close()


def wait_listening(router: subprocess.Popen, deadline: float, name: str = "router",
                   tail: Callable[[], str] = lambda: "") -> list[str]:
    """Wait for a ``socnav router`` child's ready line on its stdout (a pipe); returns the
    endpoints it listens on, which clients started from now on reach at once."""
    while True:
        ready, _, _ = select.select([router.stdout], [], [], 0.05)
        line = router.stdout.readline().strip() if ready else ""
        if line:
            try:
                return list(json.loads(line)["router"])
            except (ValueError, KeyError, TypeError):
                raise DistributedRunError(f"{name} printed {line!r}, not its endpoints") from None
        if router.poll() is not None:
            raise DistributedRunError(f"{name} exited with code {router.returncode}:\n{tail()}")
        if time.monotonic() > deadline:
            raise DistributedRunError(f"{name} did not start listening in time")


class StackLauncher:
    """One run of a stack as processes: ``with StackLauncher(...) as run: run.start(d); run.finish(d)``.

    ``extra`` appends arguments to a node's command (e.g. a test's ``--chunk-seconds``). When
    ``params`` leave ``listen`` unset the router listens on a loopback port the OS picks, and
    ``connect`` becomes the endpoint it reports. ``planner`` is a navigator name
    (``services.stack.params``).
    """

    def __init__(self, stack: stacks.Stack, params: dict[str, Any], out: Path, log_level: str = "INFO",
                 extra: dict[str, list[str]] | None = None):
        self.stack, self.out, self.extra = stack, Path(out), extra or {}
        self.params, _ = resolve_planners(stack, absolute_paths(params))
        if self.params.get("listen") is None:
            self.params["listen"] = default_listen(self.params)
        self.nodes = stack.active(self.params)
        self.group = ServiceGroup(self.out, log_level)

    @property
    def connect(self) -> str:
        """The router's endpoint, for an observer joining as a client (once :meth:`start` ran)."""
        return str(self.params["connect"])

    def command(self, name: str) -> list[str]:
        return self.stack.argv(name, self.params) + list(self.extra.get(name, []))

    def start(self, deadline: float, nodes: list[str] | None = None) -> None:
        """Start the router (if not yet) and wait until it listens, then ``nodes`` (default: the rest)."""
        router = self.stack.zenoh.router
        if router not in self.group.children:
            child = self.group.start(router, self.command(router), capture_stdout=True)
            endpoints = wait_listening(child, deadline, router, lambda: self.group.tail(router))
            if self.params.get("connect") is None:
                self.params["connect"] = endpoints[0]
        for name in nodes if nodes is not None else self.nodes:
            if name not in self.group.children:
                self.group.start(name, self.command(name), capture_stdout=self.stack.nodes[name].report)

    def finish(self, deadline: float) -> dict[str, Any]:
        """Wait for the clock node, stop the rest; returns each reporting node's JSON report."""
        stack, group = self.stack, self.group
        group.wait_for(stack.clock, deadline)
        last = [name for name in self.nodes if stack.nodes[name].report]
        group.stop([name for name in self.nodes if name not in (stack.clock, stack.zenoh.router, *last)],
                   deadline)
        reports = {}
        for name in last:
            child = group.children[name]
            kill_group(child, signal.SIGTERM)
            report, _ = child.communicate(timeout=max(5.0, deadline - time.monotonic()))
            if child.returncode != 0:
                raise DistributedRunError(f"{name} exited with code {child.returncode}:\n{group.tail(name)}")
            try:
                reports[name] = json.loads(report.strip().splitlines()[-1])
            except (IndexError, ValueError):
                raise DistributedRunError(f"{name} printed no JSON report:\n{group.tail(name)}") from None
        group.stop([stack.zenoh.router], deadline)
        return reports

    def __enter__(self) -> "StackLauncher":
        self.out.mkdir(parents=True, exist_ok=True)
        self.group.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.group.__exit__(*exc)


def run_stack(stack: stacks.Stack, params: dict[str, Any], out_dir, timeout: float = 300.0,
              log_level: str = "INFO", extra: dict[str, list[str]] | None = None) -> dict[str, Any]:
    """Run a stack until its clock node exits; returns the reporting nodes' reports.

    Raises DistributedRunError when a node fails or ``timeout`` (s, wall clock) passes; no child
    process outlives the call.
    """
    deadline = time.monotonic() + timeout
    with StackLauncher(stack, params, Path(out_dir), log_level, extra) as run:
        run.start(deadline)
        return run.finish(deadline)


def navigator_params(planner: str, global_planner: str | None = None) -> dict[str, Any]:
    """The ``episode`` stack's planner parameters for a navigator name (``services.planners``): the
    local planner, its global planner (or None) and the name the sim's metrics give what drives."""
    spec = navigator(planner, global_planner)
    return {"planner": spec.local_planner, "global_planner": spec.global_planner, "navigator": spec.name}


def run_distributed(scenario_file, scenario_name: str | None, planner: str, out_dir,
                    timeout: float = 300.0, log_level: str = "INFO", dt: float | None = None,
                    global_planner: str | None = None) -> dict[str, Any]:
    """Run one scenario as the ``episode`` stack in lockstep; returns the sim's metrics.json as a dict.

    ``planner`` is a navigator name (a local planner, or a composite naming its global planner too);
    with a global planner a ``socnav global-planner`` process joins and the local planner waits for
    its path of every tick (``--path``).

    Raises DistributedRunError when a service fails, the scenario is bad or ``timeout`` (s,
    wall clock for the whole run) passes; no child process outlives the call.
    """
    out = Path(out_dir)
    metrics_path = out / "metrics.json"
    if metrics_path.exists():
        metrics_path.unlink()
    run_stack(load_stack("episode"),
              {"scenario": scenario_file, "scenario_name": scenario_name, "timing": "lockstep", "dt": dt,
               "out": out, **navigator_params(planner, global_planner)}, out, timeout, log_level)
    try:
        return json.loads(metrics_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DistributedRunError(f"sim wrote no readable {metrics_path}: {exc}") from None


# ----------------------------------------------------------------------------------------------
# socnav launch: a stack's nodes as supervised local processes


OUTCOME_STATUS = {"success": 0, "collision": 3, "timeout": 4, "stopped": 5}
"""``socnav launch``'s exit status for each episode outcome; 1 is a failed node or a run that
ended without an outcome, 2 a bad stack or parameter, 128 + N a stop by signal N (130: Ctrl-C)."""
FAILED = 1
RESTART_DELAY = (0.5, 8.0)
"""A restarted node waits 0.5 s, doubling per restart up to 8 s."""
MAX_RESTARTS = 5
"""Restarts in a row before the run fails; a node that ran ``STABLE`` s before it exited counts afresh."""
STABLE = 30.0
USAGE = 2
"""The exit status of a usage error (bad input): run again the same way it fails the same way, so
no restart policy restarts it."""
GRACE = 5.0
"""Seconds a node gets after SIGTERM before SIGKILL."""
OUTCOME_WAIT = 3.0
"""Seconds to wait for the outcome event after the clock node exited cleanly."""


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """SIGTERM the child when the launcher dies, however it dies (Linux prctl PR_SET_PDEATHSIG)."""
    try:
        _LIBC.prctl(1, signal.SIGTERM)
    except Exception:  # noqa: BLE001 - best effort, not every platform has prctl
        pass


try:
    import ctypes
    _LIBC = ctypes.CDLL(None, use_errno=True)
except OSError:  # pragma: no cover
    _LIBC = None


class Output:
    """Lines from many threads to one stream, each whole and prefixed by its source."""

    def __init__(self, stream, width: int):
        self.stream, self.width = stream, width
        self._lock = threading.Lock()

    def line(self, source: str, text: str) -> None:
        with self._lock:
            try:
                self.stream.write(f"{source:<{self.width}} | {text.rstrip()}\n")
                self.stream.flush()
            except (OSError, ValueError):  # a closed stdout (`| head`): keep draining the children
                pass


class NodeProcess:
    """One node of a launch: its ``socnav`` process (started again on restart), whose stdout and
    stderr go, line by line and prefixed by the node's name, to the launcher's output (and to
    ``DIR/<node>.log``)."""

    def __init__(self, name: str, argv: list[str], node: stacks.Node, output: Output, log_level: str,
                 log_dir: Path | None, on_line: Callable[[str], None] | None = None):
        self.name, self.argv, self.node = name, argv, node
        self.output, self.log_level, self.log_dir, self.on_line = output, log_level, log_dir, on_line
        self.child: subprocess.Popen | None = None
        self.restarts = 0
        self.restart_at: float | None = None
        self.started_at = 0.0
        self.done = False
        """Exited cleanly and not to be restarted."""
        self.tail: collections.deque[str] = collections.deque(maxlen=40)
        self.pids: list[int] = []
        self._reader: threading.Thread | None = None
        self._log = open(log_dir / f"{name}.log", "a", encoding="utf-8") if log_dir else None  # noqa: SIM115

    def start(self) -> None:
        self.restart_at = None
        self.started_at = time.monotonic()
        self.child = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "--log-level", self.log_level, *self.argv],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            errors="replace", env=dict(os.environ, PYTHONUNBUFFERED="1"), cwd=REPO, start_new_session=True,
            preexec_fn=_die_with_parent if _LIBC is not None else None)  # noqa: PLW1509 - one libc call
        self.pids.append(self.child.pid)
        self.output.line("launch", f"started {self.name} (pid {self.child.pid}): socnav {' '.join(self.argv)}")
        self._reader = threading.Thread(target=self._read, args=(self.child,), name=f"{self.name}-output",
                                        daemon=True)
        self._reader.start()

    def _read(self, child: subprocess.Popen) -> None:
        for line in child.stdout:
            self.tail.append(line.rstrip("\n"))
            self.output.line(self.name, line)
            if self._log is not None:
                self._log.write(line)
                self._log.flush()
            if self.on_line is not None:
                self.on_line(line)

    @property
    def running(self) -> bool:
        return self.child is not None and self.child.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.child is None else self.child.poll()

    def signal(self, sig: int) -> None:
        if self.running:
            kill_group(self.child, sig)

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the process to end (and its output to be read); True if it did."""
        if self.child is None:
            return True
        try:
            self.child.wait(timeout=max(0.0, timeout))
        except subprocess.TimeoutExpired:
            return False
        if self._reader is not None:
            self._reader.join(timeout=2.0)
        return True

    def report(self) -> dict | None:
        """The JSON report a reporting node printed last, if any."""
        for line in reversed(self.tail):
            try:
                value = json.loads(line)
            except ValueError:
                continue
            if isinstance(value, dict):
                return value
        return None

    def close(self) -> None:
        if self.child is not None:
            if self.child.poll() is None:  # never signal a reaped pid's group: it may be reused
                kill_group(self.child, signal.SIGKILL)
            self.wait(5.0)
            if self.child.stdout is not None:
                self.child.stdout.close()
        if self._log is not None:
            self._log.close()


class Launch:
    """A stack's nodes as supervised local processes: ``socnav launch STACK.yaml``.

    The nodes that run here are the ones active with ``params`` (``when``), narrowed by ``only``
    and ``skip``; a node left out still counts for the sim's ``--participants`` (it runs on another
    host, which connects to this one's router or the one ``connect`` names). The router starts first
    (when it runs here) and the others once it listens; each node's output goes to ``output``, line
    by line, prefixed by its name. A node that exits is restarted by its policy (``on-failure``:
    when its code is not 0, ``unless-stopped``: always; after a delay that doubles from 0.5 s to
    8 s, at most ``max_restarts`` times in a row: one that ran :data:`STABLE` s counts afresh),
    except a usage error (exit :data:`USAGE`), which fails the run at once, and the clock node:
    its exit ends the episode. The parameters are checked before anything starts
    (``services.stack.params``: ``planner`` is a navigator name). A node that exits non-zero
    without a restart fails the run. The launcher follows the robot's ``events`` as a client of the router (and prints
    the services' notices, ``events/<service>``, which never end a run); the clock node's clean exit (or, when it runs elsewhere, the outcome event), a failure, ``stop``
    (a signal) or ``timeout`` end the run, and every node is stopped in order (the clock node first,
    the reporting ones after the rest, the router last), SIGKILL after ``grace`` s. :meth:`run`
    returns the exit status (:data:`OUTCOME_STATUS`).
    """

    def __init__(self, stack: stacks.Stack, params: dict[str, Any], *, only: list[str] | None = None,
                 skip: list[str] = (), output=None, log_level: str = "INFO", log_dir: Path | None = None,
                 max_restarts: int = MAX_RESTARTS, grace: float = GRACE):
        self.stack, self.max_restarts, self.grace = stack, max_restarts, grace
        self.params, self.navigator = resolve_planners(stack, absolute_paths(params))
        for flag, names in (("--only", only or []), ("--skip", skip)):
            for name in names:
                if name not in stack.nodes:
                    raise stacks.StackError(f"{flag}: {name!r} is not a node of {stack.source} "
                                            f"(known: {', '.join(stack.nodes)})")
        active = stack.active(self.params)
        for name in only or []:
            if name not in active:
                raise stacks.StackError(f"--only: {name} does not run with these parameters "
                                        f"(its when parameter {stack.nodes[name].when} is unset)")
        self.here = [name for name in active if (only is None or name in only) and name not in skip]
        self.elsewhere = [name for name in active if name not in self.here]
        if not self.here:
            raise stacks.StackError(f"{stack.source}: no node left to run here")
        router = stack.zenoh.router
        if router in self.here and self.params.get("listen") is None:
            self.params["listen"] = default_listen(self.params)
        values = stack.resolve(self.params)
        self.certs = values.get(CERTS)
        if self.certs is not None:
            for name in ("listen", "connect"):
                if values.get(name) is not None and not str(values[name]).startswith("tls/"):
                    raise stacks.StackError(f"params.{name}: {values[name]}: with {CERTS} set (the secure "
                                            "profile) the router is reached on a tls/ endpoint only")
        self.robot = str(values.get("robot") or keys.DEFAULT_ROBOT)
        probe = dict(self.params)
        if router in self.here and values.get("connect") is None:
            probe["connect"] = default_listen(self.params)  # the router's endpoint, known once it listens
        for name in self.here:  # every command expands before anything starts
            stack.argv(name, probe)
        check_params(stack, self.params, self.here)
        width = max(len(name) for name in [*self.here, "launch"])
        self.output = Output(output if output is not None else sys.stdout, width)
        self.log_level = log_level
        self.log_dir = Path(log_dir) if log_dir is not None else None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        self.nodes: dict[str, NodeProcess] = {}
        self.outcome: str | None = None
        self.status_reason = ""
        self._endpoints: list[str] | None = None
        self._ready = threading.Event()
        self._outcome_seen = threading.Event()
        self._observer_stop = threading.Event()
        self._observer: threading.Thread | None = None

    def say(self, text: str) -> None:
        self.output.line("launch", text)

    # Router and observer ------------------------------------------------------------------------

    def _router_line(self, line: str) -> None:
        if self._ready.is_set():
            return
        try:
            endpoints = json.loads(line)["router"]
        except (ValueError, KeyError, TypeError):
            return
        self._endpoints = [str(e) for e in endpoints]
        self._ready.set()

    def _start_router(self, deadline: float) -> bool:
        router = self.stack.zenoh.router
        node = self._node(router, on_line=self._router_line)
        node.start()
        while not self._ready.wait(0.05):
            if not node.running or time.monotonic() > deadline:
                self.status_reason = (f"{router} exited with code {node.returncode}" if not node.running
                                      else f"{router} did not start listening in time")
                return False
        endpoints = self._endpoints or []
        self.say(f"{router} listening on {', '.join(endpoints)}")
        listen = str(self.params["listen"])
        if endpoints and listen.endswith(":0"):  # a restarted router must come back on the same port
            self.params["listen"] = listen[:-2] + ":" + endpoints[0].rsplit(":", 1)[-1]
            node.argv = self.stack.argv(router, self.params)
        if self.params.get("connect") is None:
            loopback = [e for e in endpoints if e.split("/", 1)[-1].startswith("127.0.0.1:")]
            self.params["connect"] = (loopback or endpoints)[0]
        return True

    def _observe(self) -> None:
        """Follow the robot's events as a client of the router (retrying until it is reachable)."""
        from shared.bus import Bus, ZenohOptions
        from shared.messages import EpisodeEvent, Notice

        def on_event(_key: str, event: EpisodeEvent) -> None:
            if event.kind == "started":
                self.say(f"episode {event.scenario} started")
                return
            if self.outcome is None:
                self.outcome = event.kind
                self.say(f"episode {event.scenario}: {event.kind}" + (f" ({event.detail})" if event.detail else ""))
                self._outcome_seen.set()

        def on_notice(_key: str, notice: Notice) -> None:
            self.say(f"{notice.service}: {notice.kind}" + (f" ({notice.detail})" if notice.detail else ""))

        tls = secure_options(self.certs, MONITOR) if self.certs is not None else {}
        options = ZenohOptions(mode="client", connect=[str(self.params["connect"])],
                               multicast=self.stack.zenoh.multicast, **tls)
        while not self._observer_stop.is_set():
            try:
                bus = Bus.open(options)
            except Exception:  # noqa: BLE001 - the router (maybe on another host) is not up yet
                self._observer_stop.wait(0.5)
                continue
            with bus:
                robot_keys = keys.RobotKeys(self.robot)
                bus.subscribe(robot_keys.events, EpisodeEvent, on_event)
                bus.subscribe(robot_keys.notices, Notice, on_notice)
                self._observer_stop.wait()
            return

    # Nodes --------------------------------------------------------------------------------------

    def _node(self, name: str, on_line=None) -> NodeProcess:
        node = self.nodes.get(name)
        if node is None:
            node = self.nodes[name] = NodeProcess(name, self.stack.argv(name, self.params), self.stack.nodes[name],
                                                  self.output, self.log_level, self.log_dir, on_line)
        return node

    def _outcome_from_files(self) -> bool:
        """The outcome from the sim's metrics.json (``out``), when its event was not heard."""
        out = self.params.get("out")
        try:
            self.outcome = json.loads((Path(str(out)) / "metrics.json").read_text(encoding="utf-8"))["outcome"]
        except (TypeError, OSError, ValueError, KeyError):
            return False
        self.say(f"outcome {self.outcome} (from {out}/metrics.json; its event was not heard)")
        return True

    def _restart_or_fail(self, node: NodeProcess, code: int) -> str | None:
        """Schedule a restart by the node's policy; returns why the run fails, or None."""
        policy = node.node.restart
        if code == USAGE:
            return f"{node.name} exited with code {USAGE}, a usage error (its output says which): not restarted"
        if policy == "unless-stopped" or (policy == "on-failure" and code != 0):
            if time.monotonic() - node.started_at >= STABLE:
                node.restarts = 0
            if node.restarts >= self.max_restarts:
                return f"{node.name} exited with code {code} after {node.restarts} restarts"
            delay = min(RESTART_DELAY[1], RESTART_DELAY[0] * 2 ** node.restarts)
            node.restarts += 1
            node.restart_at = time.monotonic() + delay
            self.say(f"{node.name} exited with code {code}; restart {node.restarts} of {self.max_restarts} "
                     f"in {delay:.1f} s (restart: {policy})")
            return None
        if code != 0:
            return f"{node.name} exited with code {code} (restart: {policy})"
        node.done = True
        self.say(f"{node.name} finished (code 0, restart: {policy})")
        return None

    def run(self, stop: threading.Event | None = None, timeout: float | None = None,
            signalled: Callable[[], int | None] = lambda: None) -> int:
        """Start, supervise, stop; the exit status. ``signalled()`` gives the signal that set ``stop``."""
        stop = stop or threading.Event()
        deadline = math.inf if timeout is None else time.monotonic() + timeout
        stack, router = self.stack, self.stack.zenoh.router
        self.say(f"stack {stack.name}: here {', '.join(self.here)}"
                 + (f"; elsewhere {', '.join(self.elsewhere)}" if self.elsewhere else "")
                 + f"; robot {self.robot}"
                 + (f"; navigator {self.navigator.name}: {self.navigator.parts()}" if self.navigator else ""))
        status: int | None = None
        try:
            if router in self.here and not self._start_router(min(deadline, time.monotonic() + 30.0)):
                status = FAILED
            else:
                self._observer = threading.Thread(target=self._observe, name="launch-observer", daemon=True)
                self._observer.start()
                for name in self.here:
                    if name not in self.nodes:
                        self._node(name).start()
                status = self._supervise(stop, deadline, signalled)
        finally:
            self._shutdown(stop)
        if status == FAILED:
            self.say(f"failed: {self.status_reason}")
        elif status in OUTCOME_STATUS.values():
            self.say(f"done: {self.outcome} (exit status {status})")
        else:
            self.say(f"stopped: {self.status_reason} (exit status {status})")
        return status

    def _supervise(self, stop: threading.Event, deadline: float, signalled) -> int:
        clock_here = self.stack.clock in self.here
        while True:
            if stop.is_set():
                sig = signalled() or signal.SIGINT
                self.status_reason = f"signal {sig}"
                return 128 + sig
            if time.monotonic() > deadline:
                self.status_reason = "the run did not finish in time"
                return FAILED
            if not clock_here and self._outcome_seen.is_set():
                return OUTCOME_STATUS.get(self.outcome, FAILED)
            for node in self.nodes.values():
                if node.running or node.done:
                    continue
                if node.restart_at is not None:
                    if time.monotonic() >= node.restart_at:
                        node.start()
                    continue
                code = node.returncode
                if node.name == self.stack.clock:
                    if code != 0:
                        self.status_reason = f"{node.name} exited with code {code}"
                        return FAILED
                    if not self._outcome_seen.wait(OUTCOME_WAIT) and not self._outcome_from_files():
                        self.status_reason = f"{node.name} exited but no outcome was heard"
                        return FAILED
                    return OUTCOME_STATUS.get(self.outcome, FAILED)
                failure = self._restart_or_fail(node, code)
                if failure is not None:
                    self.status_reason = failure
                    return FAILED
            stop.wait(0.05)

    def _shutdown(self, stop: threading.Event) -> None:
        """SIGTERM in order (clock, the rest, reporting nodes, router), SIGKILL after the grace."""
        stack = self.stack
        reporting = [n for n in self.nodes if stack.nodes[n].report]
        order = [[n for n in self.nodes if n == stack.clock],
                 [n for n in self.nodes if n not in (stack.clock, stack.zenoh.router, *reporting)],
                 reporting, [n for n in self.nodes if n == stack.zenoh.router]]
        try:
            for group in order:
                if group and group[-1] == stack.zenoh.router:
                    self._stop_observer()
                nodes = [self.nodes[n] for n in group]
                for node in nodes:
                    node.restart_at = None
                    node.signal(signal.SIGTERM)
                began = time.monotonic()
                for node in nodes:  # polled, so a second Ctrl-C (grace 0) ends the wait at once
                    while not node.wait(0.1) and time.monotonic() - began < self.grace:
                        pass
                    if not node.wait(0.0):
                        self.say(f"{node.name} did not stop within {self.grace:.0f} s: SIGKILL")
                        node.signal(signal.SIGKILL)
                        node.wait(5.0)
                for node in nodes:
                    if stack.nodes[node.name].report and node.child is not None:
                        report = node.report()
                        if report is not None:
                            self.say(f"{node.name} report: {json.dumps(report)}")
        finally:
            self._stop_observer()
            for node in self.nodes.values():
                node.close()

    def _stop_observer(self) -> None:
        """Close the observer's session before the process ends (a session closed by the
        interpreter's exit can abort it)."""
        self._observer_stop.set()
        if self._observer is not None:
            self._observer.join(timeout=10.0)
