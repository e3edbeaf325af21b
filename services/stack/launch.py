"""A stack file (``deploy/stacks/*.yaml``) started as OS processes: the one supervisor.

:class:`Launch` runs the nodes of a stack that run here (every active one, or with
``only``/``skip`` the part one host runs): the router first on a port the OS picks (multicast off)
and, once it listens, the others as its clients, in file order. It supervises them (restart
policies, a failure ends the run), stops them in order when the clock node (the sim) has ended
the episode, and never lets a child outlive it. ``socnav launch STACK.yaml`` (:meth:`Launch.run`:
output prefixed by node, the episode's outcome as the exit status, :data:`OUTCOME_STATUS`) and
every program's run (:func:`program_launch`, :func:`run_stack`, ``socnav run --distributed``
through :func:`run_distributed`, demo, goldens, bench, the tests) are the same class, processes
and commands. Each node's process is a :class:`services.stack.processes.NodeProcess`.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any, Callable, TextIO

from services.planners import navigator
from services.stack.acl import MONITOR
from services.stack.observer import EpisodeObserver
from services.stack.params import check_params, resolve_planners
from services.stack.processes import NodeProcess, Output
from shared import keys
from shared import stack as stacks
from shared.bus import check_listener, load_acl
from shared.errors import SocnavError
from shared.outcomes import STOPPED, Outcome

REPO = Path(__file__).resolve().parents[2]
"""The checkout (or installed tree) holding ``services/``, ``shared/`` and ``deploy/``."""
DEPLOY = REPO / "deploy" if (REPO / "deploy").is_dir() else Path("deploy").resolve()
"""deploy/ beside the packages (a checkout), else in the working directory (an installed wheel,
as in the image, which keeps it in its working directory /opt/socnav)."""
STACKS = DEPLOY / "stacks"
"""The stack files."""
ACL = DEPLOY / "secure" / "acl.yaml"
"""The secure profile's access control: who may do what, by certificate name."""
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


OUTCOME_STATUS = {Outcome.SUCCESS: 0, Outcome.COLLISION: 3, Outcome.TIMEOUT: 4, STOPPED: 5}
"""``socnav launch``'s exit status for each episode outcome; 1 is a failed node or a run that
ended without an outcome, 2 a bad stack or parameter, 128 + N a stop by signal N (130: Ctrl-C)."""
FAILED = 1
ENDED = 0
"""The status of a run whose clock node exited cleanly when no observer heard the outcome."""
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
ROUTER_WAIT = 30.0
"""Seconds the router gets to print the endpoints it listens on."""


class Launch:
    """A stack's nodes as supervised local processes: ``socnav launch STACK.yaml``, and every run of
    a stack a program makes (``socnav run --distributed``, demo, goldens, bench, the tests).

    The nodes that run here are the ones active with ``params`` (``when``), narrowed by ``only``
    and ``skip``; a node left out still counts for the sim's ``--participants`` (it runs on another
    host, which connects to this one's router or the one ``connect`` names). The parameters are
    checked before anything starts (``services.stack.params``: ``planner`` is a navigator name).
    The router starts first (when it runs here; ``listen`` unset: a loopback port the OS picks,
    and ``connect`` the endpoint it reports) and the others once it listens; each node's output
    goes, line by line and prefixed by its name, to ``output`` (a stream, or None) and to
    ``log_dir/<node>.log``; ``extra`` appends arguments to a node's command. A router's plain
    ``listen`` endpoint beyond loopback is refused unless ``insecure`` (which passes ``--insecure``
    to it; ``shared.bus``).

    A node that exits is restarted by its policy (``on-failure``: when its code is not 0,
    ``unless-stopped``: always; after a delay that doubles from 0.5 s to 8 s, at most
    ``max_restarts`` times in a row: one that ran :data:`STABLE` s counts afresh), except a usage
    error (exit :data:`USAGE`), which fails the run at once, and the clock node: its exit ends the
    episode. A node that exits non-zero without a restart fails the run; with ``max_restarts`` 0
    (a program's run) so does any node that exits but one whose code 0 its policy would not
    restart. With ``observe`` the launcher follows the robot's ``events`` as
    a client of the router (:class:`EpisodeObserver`). The clock node's clean exit (or, when it
    runs elsewhere, the outcome event), a failure, ``stop`` (a signal) or the deadline end the
    run, and every node is stopped in order (the clock node first, the reporting ones after the
    rest, the router last), SIGKILL after ``grace`` s.

    ``socnav launch`` calls :meth:`run`, which returns the exit status (:data:`OUTCOME_STATUS`);
    a program uses ``with Launch(...) as run: run.start(deadline); reports = run.finish(deadline)``
    (see :func:`program_launch`), which raise DistributedRunError with the failing node's output.
    """

    def __init__(self, stack: stacks.Stack, params: dict[str, Any], *, only: list[str] | None = None,
                 skip: list[str] = (), output: TextIO | None = None, log_level: str = "INFO",
                 log_dir: Path | None = None, max_restarts: int = MAX_RESTARTS, grace: float = GRACE,
                 extra: dict[str, list[str]] | None = None, observe: bool = True, insecure: bool = False):
        self.stack, self.max_restarts, self.grace, self.observe = stack, max_restarts, grace, observe
        self.extra = {name: list(args) for name, args in (extra or {}).items()}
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
        """The nodes that run here, in file order."""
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
        if router in self.here and values.get("listen") is not None:
            check_listener(str(values["listen"]), "--param listen", insecure)
            if insecure:
                self.extra.setdefault(router, []).append("--insecure")
        self.robot = str(values.get("robot") or keys.DEFAULT_ROBOT)
        probe = dict(self.params)
        if router in self.here and values.get("connect") is None:
            probe["connect"] = default_listen(self.params)  # the router's endpoint, known once it listens
        for name in self.here:  # every command expands before anything starts
            stack.argv(name, probe)
        check_params(stack, self.params, self.here)
        width = max(len(name) for name in [*self.here, "launch"])
        self.output = Output(output, width)
        self.log_level = log_level
        self.log_dir = Path(log_dir) if log_dir is not None else None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        self.processes: dict[str, NodeProcess] = {}
        """The nodes started so far, by name."""
        self.status: int | None = None
        """The run's status once it ended (:data:`OUTCOME_STATUS`, :data:`FAILED`, 128 + N)."""
        self.status_reason = ""
        self.failed: str | None = None
        """The node whose exit failed the run, if one did."""
        self._observer: EpisodeObserver | None = None
        self._outcome: str | None = None
        self._endpoints: list[str] | None = None
        self._ready = threading.Event()
        self._stopped = False

    def say(self, text: str) -> None:
        self.output.line("launch", text)

    @property
    def outcome(self) -> str | None:
        """The episode's outcome: heard on ``events``, or read from the sim's metrics.json."""
        heard = self._observer.outcome if self._observer is not None else None
        return heard if heard is not None else self._outcome

    @property
    def connect(self) -> str:
        """The router's endpoint, for an observer joining as a client (once :meth:`start` ran)."""
        return str(self.params["connect"])

    @property
    def children(self) -> dict[str, subprocess.Popen]:
        """Each started node's current process, by name."""
        return {name: node.child for name, node in self.processes.items() if node.child is not None}

    def tail(self, name: str) -> str:
        """The end of a node's output."""
        node = self.processes.get(name)
        return "" if node is None else node.last_lines()

    def argv(self, name: str) -> list[str]:
        """A node's ``socnav`` arguments with the current parameters (and its ``extra``)."""
        return self.stack.argv(name, self.params) + self.extra.get(name, [])

    # Starting -----------------------------------------------------------------------------------

    def start(self, deadline: float = math.inf, nodes: list[str] | None = None) -> None:
        """Start the router (when it runs here, if not yet) and wait until it listens, then the
        observer and ``nodes`` (default: every node that runs here). Raises DistributedRunError
        when the router fails to come up."""
        router = self.stack.zenoh.router
        if (router in self.here and router not in self.processes
                and not self._start_router(min(deadline, time.monotonic() + ROUTER_WAIT))):
            self.failed = router
            raise DistributedRunError(self._failure())
        if self.observe and self._observer is None:
            tls = secure_options(self.certs, MONITOR) if self.certs is not None else {}
            from shared.bus import ZenohOptions

            options = ZenohOptions(mode="client", connect=[self.connect], multicast=self.stack.zenoh.multicast, **tls)
            self._observer = EpisodeObserver(options, self.robot, self.say)
            self._observer.start()
        for name in self.here if nodes is None else nodes:
            if name not in self.processes:
                self._node(name).start()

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
            node.argv = self.argv(router)
        if self.params.get("connect") is None:
            loopback = [e for e in endpoints if e.split("/", 1)[-1].startswith("127.0.0.1:")]
            self.params["connect"] = (loopback or endpoints)[0]
        return True

    def _node(self, name: str, on_line=None) -> NodeProcess:
        node = self.processes.get(name)
        if node is None:
            node = self.processes[name] = NodeProcess(name, self.argv(name), self.stack.nodes[name].restart,
                                                      self.output, self.log_level, self.log_dir, REPO, on_line)
        return node

    # Supervising --------------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None, timeout: float | None = None,
            signalled: Callable[[], int | None] = lambda: None) -> int:
        """Start, supervise, stop; the exit status. ``signalled()`` gives the signal that set ``stop``."""
        deadline = math.inf if timeout is None else time.monotonic() + timeout
        self.say(f"stack {self.stack.name}: here {', '.join(self.here)}"
                 + (f"; elsewhere {', '.join(self.elsewhere)}" if self.elsewhere else "")
                 + f"; robot {self.robot}"
                 + (f"; navigator {self.navigator.name}: {self.navigator.parts()}" if self.navigator else ""))
        try:
            try:
                self.start(deadline)
            except DistributedRunError:
                self.status = FAILED
            else:
                self.supervise(stop, deadline, signalled)
        finally:
            self._shutdown()
        status = self.status
        if status == FAILED:
            self.say(f"failed: {self.status_reason}")
        elif status in OUTCOME_STATUS.values():
            self.say(f"done: {self.outcome} (exit status {status})")
        else:
            self.say(f"stopped: {self.status_reason} (exit status {status})")
        return status

    def supervise(self, stop: threading.Event | None = None, deadline: float = math.inf,
                  signalled: Callable[[], int | None] = lambda: None) -> int:
        """Restart, or fail on, the nodes that exit until the run ends; its status (also :attr:`status`)."""
        if self.status is None:
            self.status = self._supervise(stop or threading.Event(), deadline, signalled)
        return self.status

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
            if not clock_here and self._observer is not None and self._observer.seen.is_set():
                return OUTCOME_STATUS.get(self.outcome, FAILED)
            for node in self.processes.values():
                if node.running or node.done:
                    continue
                if node.restart_at is not None:
                    if time.monotonic() >= node.restart_at:
                        node.start()
                    continue
                code = node.returncode
                if node.name == self.stack.clock:
                    ended = self._clock_exited(code)
                    if isinstance(ended, int):
                        return ended
                    failure = ended
                else:
                    failure = self._restart_or_fail(node, code)
                if failure is not None:
                    self.status_reason, self.failed = failure, node.name
                    return FAILED
            stop.wait(0.05)

    def _clock_exited(self, code: int) -> int | str:
        """The run's status once the clock node exited, or why it failed."""
        clock = self.stack.clock
        if code != 0:
            return f"{clock} exited with code {code}"
        if self._observer is None:
            return ENDED
        if not self._observer.seen.wait(OUTCOME_WAIT) and not self._outcome_from_files():
            return f"{clock} exited but no outcome was heard"
        return OUTCOME_STATUS.get(self.outcome, FAILED)

    def _outcome_from_files(self) -> bool:
        """The outcome from the sim's metrics.json (``out``), when its event was not heard."""
        out = self.params.get("out")
        try:
            self._outcome = json.loads((Path(str(out)) / "metrics.json").read_text(encoding="utf-8"))["outcome"]
        except (TypeError, OSError, ValueError, KeyError):
            return False
        self.say(f"outcome {self._outcome} (from {out}/metrics.json; its event was not heard)")
        return True

    def _restart_or_fail(self, node: NodeProcess, code: int) -> str | None:
        """Schedule a restart by the node's policy; returns why the run fails, or None."""
        policy = node.restart
        if code == USAGE:
            return f"{node.name} exited with code {USAGE}, a usage error (its output says which): not restarted"
        if policy == "unless-stopped" or (policy == "on-failure" and code != 0):
            if time.monotonic() - node.started_at >= STABLE:
                node.restarts = 0
            if node.restarts >= self.max_restarts:
                return (f"{node.name} exited with code {code} after {node.restarts} restarts" if self.max_restarts
                        else f"{node.name} exited with code {code} during the episode (no restarts)")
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

    def _failure(self) -> str:
        """Why the run failed, with the end of the failing node's output."""
        tail = self.tail(self.failed) if self.failed is not None else ""
        return f"{self.status_reason}:\n{tail}" if tail else self.status_reason

    # Stopping -----------------------------------------------------------------------------------

    def finish(self, deadline: float) -> dict[str, Any]:
        """Supervise until the run ends, stop every node; each reporting node's JSON report. Raises
        DistributedRunError when a node failed, a reporting one printed no report or the deadline passed."""
        self.supervise(deadline=deadline)
        self._shutdown(report_deadline=deadline)
        if self.status == FAILED:
            raise DistributedRunError(self._failure())
        reports = {}
        for name, node in self.processes.items():
            if not self.stack.nodes[name].report:
                continue
            if node.returncode != 0:
                raise DistributedRunError(f"{name} exited with code {node.returncode}:\n{node.last_lines()}")
            report = node.report()
            if report is None:
                raise DistributedRunError(f"{name} printed no JSON report:\n{node.last_lines()}")
            reports[name] = report
        return reports

    def _shutdown(self, report_deadline: float | None = None) -> None:
        """SIGTERM in order (clock, the rest, reporting nodes, router), SIGKILL after the grace
        (for the reporting nodes, at ``report_deadline`` when that is later); once."""
        if self._stopped:
            return
        self._stopped = True
        stack, names = self.stack, list(self.processes)
        reporting = [n for n in names if stack.nodes[n].report]
        order = [[n for n in names if n == stack.clock],
                 [n for n in names if n not in (stack.clock, stack.zenoh.router, *reporting)],
                 reporting, [n for n in names if n == stack.zenoh.router]]
        try:
            for group in order:
                if group and group[-1] == stack.zenoh.router:
                    self._stop_observer()
                nodes = [self.processes[n] for n in group]
                for node in nodes:
                    node.restart_at = None
                    node.signal(signal.SIGTERM)
                began = time.monotonic()
                for node in nodes:  # polled, so a second Ctrl-C (grace 0) ends the wait at once
                    grace = self.grace
                    if report_deadline is not None and node.name in reporting:
                        grace = max(grace, report_deadline - began)
                    while not node.wait(0.1) and time.monotonic() - began < grace:
                        pass
                    if not node.wait(0.0):
                        self.say(f"{node.name} did not stop within {grace:.0f} s: SIGKILL")
                        node.signal(signal.SIGKILL)
                        node.wait(5.0)
                for node in nodes:
                    if node.name in reporting and node.child is not None:
                        report = node.report()
                        if report is not None:
                            self.say(f"{node.name} report: {json.dumps(report)}")
        finally:
            self._stop_observer()
            for node in self.processes.values():
                node.close()

    def _stop_observer(self) -> None:
        if self._observer is not None:
            self._observer.stop()

    def __enter__(self) -> "Launch":
        return self

    def __exit__(self, *exc: object) -> None:
        self._shutdown()


def program_launch(stack: stacks.Stack, params: dict[str, Any], out: Path, log_level: str = "INFO",
                   extra: dict[str, list[str]] | None = None) -> Launch:
    """A stack's run as a program makes it: every active node here, their output only in
    ``out/<node>.log``, no restarts (a node that exits fails the run) and no observer."""
    return Launch(stack, params, log_dir=Path(out), log_level=log_level, extra=extra, max_restarts=0,
                  observe=False)


def run_stack(stack: stacks.Stack, params: dict[str, Any], out_dir, timeout: float = 300.0,
              log_level: str = "INFO", extra: dict[str, list[str]] | None = None) -> dict[str, Any]:
    """Run a stack until its clock node exits; returns the reporting nodes' reports.

    Raises DistributedRunError when the parameters are refused, a node fails or ``timeout`` (s,
    wall clock) passes; no child process outlives the call.
    """
    deadline = time.monotonic() + timeout
    try:
        run = program_launch(stack, params, Path(out_dir), log_level, extra)
    except stacks.StackError as exc:
        raise DistributedRunError(str(exc)) from None
    with run:
        run.start(deadline)
        return run.finish(deadline)


def navigator_params(planner: str, global_planner: str | None = None) -> dict[str, Any]:
    """The ``episode`` stack's planner parameters for a navigator name (``services.planners``; with
    ``global_planner`` for a local planner alone): the names as given, checked here, resolved by
    the launcher as ``planner=NAME`` is everywhere, so the label the sim's metrics give follows
    from what drives (``services.stack.params``)."""
    navigator(planner, global_planner)
    return {"planner": planner, "global_planner": global_planner}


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
