"""A stack file (``deploy/stacks/*.yaml``) started as OS processes, and ``socnav run --distributed``.

:class:`StackLauncher` starts the router of the stack on a free tcp/127.0.0.1 port (multicast
off) and waits until it listens, then every other node that runs with the given parameters, in
file order, as a client of the router. When the clock node (the sim) has finished the episode and
exited, the other nodes get SIGTERM, the reporting ones (the recorder) after the rest, the router
last. Children run in their own process groups and are always killed on any error or timeout.
Each child's output goes to ``DIR/<node>.log``.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

from services.planners import navigator
from shared import stack as stacks
from shared.errors import SocnavError

REPO = Path(__file__).resolve().parents[2]
"""The checkout (or installed tree) holding ``services/``, ``shared/`` and ``deploy/``."""
STACKS = REPO / "deploy" / "stacks"
"""The stack files."""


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
    ``connect`` becomes the endpoint it reports.
    """

    def __init__(self, stack: stacks.Stack, params: dict[str, Any], out: Path, log_level: str = "INFO",
                 extra: dict[str, list[str]] | None = None):
        self.stack, self.out, self.extra = stack, Path(out), extra or {}
        self.params = dict(params)
        if self.params.get("listen") is None:
            self.params["listen"] = "tcp/127.0.0.1:0"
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
