"""docker-compose.yml brought up for real: the image built with the engine that
``deploy/container-engine.sh`` finds (docker, else podman; ``.ci/run`` prepares podman on a fresh
machine), ``compose up`` on deploy/scenarios/one-obstacle.json with the recorder until the sim
reports the outcome, the health checks run, the recording it left read back, and ``down``. The
stack is the secure one with no set-up step (the router makes the certificates in a new volume);
outsiders try it from the host meanwhile. The open profile, docker-compose.open.yml, answers on
the host's loopback only.

Skipped with the reason where no engine can be had, except under CI (the CI variable set and not
0/false), where a skip would hide a broken deployment and is a failure instead. The measured
figures (build, up to the first command, episode, down) are printed on stderr."""

from __future__ import annotations

import json
import os
import re
import shlex
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from helpers import REPO, in_ci, skip_or_fail, socnav, wait_until
from outsiders import ROBOT, SOURCE, WRONG_NAMES, attack, state_is_published
from services.recorder.core import read_recording
from services.recorder.episodes import split_episodes
from services.stack.launch import secure_options
from services.tools.router_cmd import GUARD_KEY
from shared.bus import Bus, ZenohOptions
from shared.errors import UnavailableError

ENGINE = REPO / "deploy" / "container-engine.sh"
COMPOSE_FILE = REPO / "docker-compose.yml"
OPEN_COMPOSE_FILE = REPO / "docker-compose.open.yml"
UP_TIMEOUT = 300.0
OUTCOME = re.compile(r"socnav\.sim: episode (\S+): (\w+) after (\d+) ticks in ([0-9.]+) s")


def _report(config: pytest.Config, text: str) -> None:
    """Figures for the CI log, past pytest's capture."""
    with config.pluginmanager.getplugin("capturemanager").global_and_fixture_disabled():
        sys.stderr.write(f"\n[compose] {text}\n")
        sys.stderr.flush()


@pytest.fixture(scope="module")
def engine() -> tuple[str, list[str]]:
    """(engine, compose command line) from ``container-engine.sh env``; skip, or fail in CI."""
    done = subprocess.run(["bash", str(ENGINE), "env"], capture_output=True, text=True, timeout=180)
    if done.returncode != 0:
        lines = done.stderr.strip().splitlines()
        skip_or_fail(lines[-1] if lines else "no container engine", "the compose test")
    values = dict(line.split("=", 1) for line in done.stdout.splitlines() if "=" in line)
    return values["engine"], shlex.split(values["compose"])


@pytest.fixture(scope="module")
def image(engine, pytestconfig) -> str:
    """socnav:latest built from this tree (layers cached: only what changed is redone)."""
    start = time.monotonic()
    done = subprocess.run(["bash", str(ENGINE), "build"], capture_output=True, text=True, timeout=3000)
    seconds = time.monotonic() - start
    assert done.returncode == 0, f"image build failed:\n{done.stdout[-4000:]}\n{done.stderr[-4000:]}"
    size = subprocess.run([engine[0], "image", "inspect", "socnav:latest", "--format", "{{.Size}}"],
                          capture_output=True, text=True).stdout.strip()
    _report(pytestconfig, f"{engine[0]}: image built in {seconds:.1f} s, {int(size) / 1e9:.2f} GB" if size.isdigit()
            else f"{engine[0]}: image built in {seconds:.1f} s")
    return "socnav:latest"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Stack:
    """One compose project: ``up`` read line by line with arrival times, then ``down``."""

    def __init__(self, engine: tuple[str, list[str]], project: str, env: dict[str, str], profiles: list[str],
                 compose_file: Path = COMPOSE_FILE):
        self.engine, self.compose = engine
        self.project, self.env = project, env
        self.base = [*self.compose, "-p", project, "-f", str(compose_file)]
        for profile in profiles:
            self.base += ["--profile", profile]
        self.lines: list[tuple[float, str]] = []
        self.started = 0.0

    def up(self, *extra: str) -> subprocess.Popen:
        self.started = time.monotonic()
        child = subprocess.Popen([*self.base, "up", *extra], cwd=REPO, env=self.env, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True, errors="replace", start_new_session=True)

        def read() -> None:
            for line in child.stdout:
                self.lines.append((time.monotonic() - self.started, line.rstrip()))

        threading.Thread(target=read, daemon=True).start()
        return child

    def first(self, pattern: str) -> tuple[float, re.Match] | None:
        regex = re.compile(pattern)
        for at, line in list(self.lines):
            match = regex.search(line)
            if match:
                return at, match
        return None

    def wait_for(self, pattern: str, timeout: float, child: subprocess.Popen):
        """The first line matching ``pattern`` (as ``first``), waiting up to ``timeout`` s; None if none
        came, or none before ``child`` exited."""
        ended = wait_until(lambda: self.first(pattern) or child.poll() is not None, timeout, 0.1)
        return ended and self.first(pattern)

    def containers(self) -> dict[str, str]:
        """service -> container name (both compose tools label the containers alike)."""
        done = subprocess.run([self.engine, "ps", "--filter", f"label=com.docker.compose.project={self.project}",
                               "--format", '{{.Names}} {{index .Labels "com.docker.compose.service"}}'],
                              capture_output=True, text=True, timeout=60)
        return {service: name for name, service in (line.split() for line in done.stdout.splitlines() if " " in line)}

    def health(self, container: str) -> str:
        """podman without systemd runs a health check only when asked; docker runs them itself."""
        if self.engine == "podman":
            done = subprocess.run(["podman", "healthcheck", "run", container], capture_output=True, text=True,
                                  timeout=60)
            return "healthy" if done.returncode == 0 else f"unhealthy: {(done.stdout + done.stderr).strip()}"
        done = subprocess.run(["docker", "inspect", container, "--format", "{{.State.Health.Status}}"],
                              capture_output=True, text=True, timeout=60)
        return done.stdout.strip()

    def down(self) -> float:
        """``down``, the project's volumes too (the certificates' volume is the test's own)."""
        start = time.monotonic()
        subprocess.run([*self.base, "down", "-v", "-t", "10"], cwd=REPO, env=self.env, capture_output=True,
                       timeout=300)
        return time.monotonic() - start

    def log(self, tail: int | None = 8000) -> str:
        """The services' output so far (its last ``tail`` characters; None: all of it)."""
        text = "\n".join(line for _, line in self.lines if "systemd" not in line)
        return text if tail is None else text[-tail:]


def _episode(engine, tmp_path: Path, profiles: list[str], *up: str, health: bool = False,
             compose_file: Path = COMPOSE_FILE, env_extra: dict[str, str] | None = None,
             during: Callable[["Stack", int], object] | None = None) -> dict:
    """One ``compose up`` until the sim's outcome and compose's own exit, then ``down``; the
    figures, the log, the recordings folder, and what ``during(stack, port)`` returned (called
    once the first command reached the sim)."""
    recordings = tmp_path / "recordings"
    recordings.mkdir()
    recordings.chmod(0o777)  # the services run as uid 1000 in the image
    port = _free_port()
    env = dict(os.environ, SOCNAV_RECORDINGS=str(recordings), SOCNAV_PORT=str(port),
               SOCNAV_SCENARIO="one-obstacle.json", **(env_extra or {}))
    name = f"socnav-test-{os.getpid()}-{compose_file.stem.replace('.', '-')}-{'-'.join(profiles) or 'default'}"
    stack = Stack(engine, name, env, profiles, compose_file)
    child = stack.up(*up, "--abort-on-container-exit", "--exit-code-from", "sim")
    result: dict = {"recordings": recordings, "health": {}}
    try:
        first = stack.wait_for(r"socnav\.sim: cmd_vel from (\S+): driving", 180, child)
        assert first, f"no command reached the sim:\n{stack.log()}"
        if health:
            for service, container in sorted(stack.containers().items()):
                result["health"][service] = stack.health(container)
        if during is not None:
            result["during"] = during(stack, port)
        outcome = stack.wait_for(OUTCOME.pattern, UP_TIMEOUT, child)
        assert outcome, f"the sim reported no outcome:\n{stack.log()}"
        result["code"] = child.wait(timeout=120)
        ended = time.monotonic() - stack.started
    finally:
        if child.poll() is None:
            child.kill()
        result["down"] = stack.down()
    (at_outcome, match), log = outcome, stack.log()
    result.update(first=first[0], driver=first[1].group(1), scenario=match.group(1), outcome=match.group(2),
                  ticks=int(match.group(3)), episode=float(match.group(4)), after=ended - at_outcome,
                  total=ended, log=log, full_log=stack.log(tail=None))
    return result


def _figures(engine, run: dict) -> str:
    return (f"{engine[0]}: up to the first command {run['first']:.1f} s (driver {run['driver']}); episode "
            f"{run['scenario']} {run['outcome']} in {run['episode']:.2f} s ({run['ticks']} ticks); up returned "
            f"{run['after']:.1f} s after the outcome ({run['total']:.1f} s in all); down {run['down']:.1f} s")


def _outsiders(tmp_path: Path) -> Callable[["Stack", int], dict]:
    """The outsiders of tests/outsiders.py against a running stack's published port, with the stack's
    own certificates copied out of the router's container (the CA that signs the wrong names) and
    another CA's; then the router's guard report and a state heard as the monitor (the control)."""
    certs, stranger = tmp_path / "stack-certs", tmp_path / "stranger"

    def run(stack: "Stack", port: int) -> dict:
        copied = subprocess.run([stack.engine, "cp", f"{stack.containers()['router']}:/certs", str(certs)],
                                capture_output=True, text=True, timeout=60)
        assert copied.returncode == 0, copied.stderr
        made = socnav("certs", "make", "--out", str(certs), "--name", "intruder", timeout=60)
        assert made.returncode == 0 and json.loads(made.stdout)["written"] == ["intruder"], made.stderr
        assert socnav("certs", "make", "--out", str(stranger), timeout=60).returncode == 0
        result = attack(port, certs, stranger)
        monitor = ZenohOptions(mode="client", connect=[f"tls/127.0.0.1:{port}"], multicast=False,
                               **secure_options(certs, "monitor"))
        with Bus.open(monitor) as bus:
            heard = state_is_published(bus)
            report = {}
            for reply in bus.session.get(GUARD_KEY, timeout=5.0):
                if reply.ok is not None:
                    report = json.loads(reply.ok.payload.to_string())
        return {"attack": result, "monitor_heard": heard, "guard": report}

    return run


@pytest.mark.timeout(3600)
def test_compose_up_runs_an_episode_over_mutual_tls_records_it_keeps_outsiders_out_and_comes_down(
        engine, image, tmp_path, pytestconfig):
    """``compose up`` with no set-up step: the router makes the certificates in the project's new
    volume, every service waits for its own and connects over mutual TLS under the ACL, the planner
    drives and the recorder records. Meanwhile outsiders on the host try the published port: none
    connects without a certificate of the stack's CA, none with a wrong name hears a state or gets a
    command through, and the router's guard counts each refusal."""
    run = _episode(engine, tmp_path, ["record"], health=True, during=_outsiders(tmp_path))
    health = run["health"]
    _report(pytestconfig, f"{_figures(engine, run)}; health {health}")
    assert run["code"] == 0, f"compose up exited {run['code']} (the sim's status):\n{run['log']}"
    assert run["outcome"] == "success" and run["driver"] == "sfm", run["log"]
    log = run["full_log"]
    assert "router listening on tls/" in log and "certificates in /certs: made router, " in log, run["log"]
    assert {"router", "sim", "pedestrians", "local-planner", "global-planner", "recorder"} <= set(health), health
    if engine[0] == "podman":
        assert all(status == "healthy" for status in health.values()), health
    else:
        assert not any(status == "unhealthy" for status in health.values()), health

    outsiders, report = run["during"]["attack"], run["during"]["guard"]
    _report(pytestconfig, f"outsiders: refused {outsiders.refused}; states heard {outsiders.states_heard} "
                          f"(the monitor {run['during']['monitor_heard']}); commands sent {outsiders.commands_sent}; "
                          f"guard: {report.get('refused_connections')} refused connections "
                          f"{report.get('refused_reasons')}, {report.get('denied_messages')} denied messages, "
                          f"{report.get('denied_publisher_declarations')} denied publishers")
    assert all(outsiders.refused.values()) and len(outsiders.refused) == 3, outsiders.refused
    assert run["during"]["monitor_heard"] >= 5, "the control: the stack's own monitor hears the state"
    assert outsiders.states_heard == dict.fromkeys(WRONG_NAMES, 0), outsiders.states_heard
    assert report["refused_connections"] >= 3, report
    denied = {(entry["identity"], entry["action"], entry["key"]) for entry in report["denied"]}
    assert all((name, "Declare Subscriber", ROBOT.state) in denied for name in WRONG_NAMES), report
    assert SOURCE not in log, "an outsider's command reached a service"

    recordings = run["recordings"]
    metrics = json.loads((recordings / "episode" / "metrics.json").read_text())
    assert metrics["outcome"] == "success" and metrics["timing"] == "realtime", metrics
    records = read_recording(recordings / "session.mcap")
    kinds = [r.decode().kind for r in records if r.topic.endswith("/events")]
    assert kinds[-1] == "success", kinds
    episode = split_episodes(records)[-1]
    assert episode.outcome == "success" and episode.scenario == run["scenario"], (episode.outcome, episode.scenario)
    assert len(episode.seqs) >= 100 and len(episode.commands) >= 100 and episode.paths, \
        (len(episode.seqs), len(episode.commands), len(episode.paths))
    commands = [r.decode() for r in records if r.topic == ROBOT.cmd_vel]
    assert commands and all(c.source != SOURCE for c in commands), "an outsider's command was recorded"


def _global_address() -> str | None:
    """An IPv4 address of this host other than loopback (``ip -4 addr``), or None."""
    done = subprocess.run(["ip", "-o", "-4", "addr", "show", "scope", "global"], capture_output=True, text=True,
                          timeout=30)
    found = re.findall(r"inet (\d+\.\d+\.\d+\.\d+)/", done.stdout)
    return found[0] if found else None


def _plain_session_opens(host: str, port: int) -> bool:
    try:
        Bus.open(ZenohOptions(mode="client", connect=[f"tcp/{host}:{port}"], multicast=False)).close()
        return True
    except UnavailableError:
        return False


@pytest.mark.timeout(1200)
def test_the_open_profile_answers_on_the_hosts_loopback_only(engine, image, tmp_path, pytestconfig):
    """docker-compose.open.yml's router (plain tcp/, no ACL): a plain session reaches it at 127.0.0.1
    and not at the host's other address (the secure stack publishes on every address: TLS guards it)."""
    address = _global_address()
    if address is None:
        skip_or_fail("this host has no address beyond loopback to try", "the open profile's test")
    port = _free_port()
    stack = Stack(engine, f"socnav-test-{os.getpid()}-open", dict(os.environ, SOCNAV_PORT=str(port)), [],
                  OPEN_COMPOSE_FILE)
    try:
        assert stack.up("-d", "router").wait(timeout=300) == 0, stack.log()
        on_loopback = wait_until(lambda: _plain_session_opens("127.0.0.1", port), 60, 0.5)
        elsewhere = _plain_session_opens(address, port)
    finally:
        down = stack.down()
    _report(pytestconfig, f"open profile: a plain session at 127.0.0.1:{port} "
                          f"{'connected' if on_loopback else 'did not connect'}, at {address}:{port} "
                          f"{'connected' if elsewhere else 'was refused'}; down {down:.1f} s")
    assert on_loopback, "the open profile's router answers on the host's loopback"
    assert not elsewhere, f"the open profile's port answered on {address}"


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_the_alt_planner_profile_drives_instead_of_the_local_planner(engine, image, tmp_path, pytestconfig):
    run = _episode(engine, tmp_path, ["alt-planner"], "--scale", "local-planner=0")
    _report(pytestconfig, _figures(engine, run))
    assert run["code"] == 0 and run["outcome"] == "success", run["log"]
    assert run["driver"] == "dwa" and "cmd_vel from sfm" not in run["full_log"], run["log"]
    assert not (run["recordings"] / "session.mcap").exists()  # no recorder without its profile


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_episodes_loop_only_when_asked(engine, image, tmp_path, pytestconfig):
    """SOCNAV_RESTART=always: the sim starts the next episode by itself (the others stay up) until
    ``down``; detached, since a compose tool may not re-attach a restarted container's log."""
    recordings = tmp_path / "recordings"
    recordings.mkdir()
    recordings.chmod(0o777)
    env = dict(os.environ, SOCNAV_RECORDINGS=str(recordings), SOCNAV_PORT=str(_free_port()), SOCNAV_RESTART="always")
    stack = Stack(engine, f"socnav-test-{os.getpid()}-loop", env, [])
    try:
        assert stack.up("-d").wait(timeout=300) == 0, stack.log()
        sim = stack.containers()["sim"]
        seen = {"log": "", "outcomes": []}

        def two_episodes() -> bool:
            done = subprocess.run([engine[0], "logs", sim], capture_output=True, text=True, timeout=60)
            seen["log"] = done.stdout + done.stderr
            seen["outcomes"] = OUTCOME.findall(seen["log"])
            return len(seen["outcomes"]) >= 2

        wait_until(two_episodes, 240, 1.0)
        log, outcomes = seen["log"], seen["outcomes"]
        restarts = subprocess.run([engine[0], "inspect", sim, "--format", "{{.RestartCount}}"],
                                  capture_output=True, text=True, timeout=60).stdout.strip()
    finally:
        down = stack.down()
    _report(pytestconfig, f"{engine[0]}: looping: {[(o[1], float(o[3])) for o in outcomes]}, sim restarted "
                          f"{restarts} times; down {down:.1f} s")
    assert [o[1] for o in outcomes[:2]] == ["success", "success"], log[-4000:]
    assert restarts.isdigit() and int(restarts) >= 1, restarts


def test_no_engine_is_a_skip_outside_ci_and_a_failure_in_it(monkeypatch):
    for value, expected in (("", False), ("0", False), ("false", False), ("no", False), ("true", True),
                            ("1", True)):
        monkeypatch.setenv("CI", value)
        assert in_ci() is expected, value
        outcome = pytest.fail.Exception if expected else pytest.skip.Exception
        with pytest.raises(outcome, match="no container engine") as raised:
            skip_or_fail("no container engine", "the compose test")
        assert ("CI is set, so the compose test may not be skipped" in str(raised.value)) is expected, value
    monkeypatch.delenv("CI")
    assert not in_ci()
