"""docker-compose.yml brought up for real: the image built with the engine that
``deploy/container-engine.sh`` finds (docker, else podman; ``.ci/run`` prepares podman on a fresh
machine), ``compose up`` on deploy/scenarios/one-obstacle.json with the recorder until the sim
reports the outcome, the health checks run, the recording it left read back, and ``down``.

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
from pathlib import Path

import pytest

from helpers import REPO, in_ci, skip_or_fail, wait_until
from services.recorder.core import read_recording
from services.recorder.episodes import split_episodes

ENGINE = REPO / "deploy" / "container-engine.sh"
COMPOSE_FILE = REPO / "docker-compose.yml"
SECURE_COMPOSE_FILE = REPO / "docker-compose.secure.yml"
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
        start = time.monotonic()
        subprocess.run([*self.base, "down", "-t", "10"], cwd=REPO, env=self.env, capture_output=True, timeout=300)
        return time.monotonic() - start

    def log(self, tail: int | None = 8000) -> str:
        """The services' output so far (its last ``tail`` characters; None: all of it)."""
        text = "\n".join(line for _, line in self.lines if "systemd" not in line)
        return text if tail is None else text[-tail:]


def _episode(engine, tmp_path: Path, profiles: list[str], *up: str, health: bool = False,
             compose_file: Path = COMPOSE_FILE, env_extra: dict[str, str] | None = None) -> dict:
    """One ``compose up`` until the sim's outcome and compose's own exit, then ``down``; the
    figures, the log, and the recordings folder."""
    recordings = tmp_path / "recordings"
    recordings.mkdir()
    recordings.chmod(0o777)  # the services run as uid 1000 in the image
    env = dict(os.environ, SOCNAV_RECORDINGS=str(recordings), SOCNAV_PORT=str(_free_port()),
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


@pytest.mark.timeout(3600)
def test_compose_up_runs_an_episode_records_it_and_comes_down(engine, image, tmp_path, pytestconfig):
    run = _episode(engine, tmp_path, ["record"], health=True)
    health = run["health"]
    _report(pytestconfig, f"{_figures(engine, run)}; health {health}")
    assert run["code"] == 0, f"compose up exited {run['code']} (the sim's status):\n{run['log']}"
    assert run["outcome"] == "success" and run["driver"] == "sfm", run["log"]
    assert {"router", "sim", "pedestrians", "local-planner", "global-planner", "recorder"} <= set(health), health
    if engine[0] == "podman":
        assert all(status == "healthy" for status in health.values()), health
    else:
        assert not any(status == "unhealthy" for status in health.values()), health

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


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_the_secure_compose_stack_reaches_the_goal_over_mutual_tls_and_the_acl(engine, image, tmp_path,
                                                                               pytestconfig):
    """docker-compose.secure.yml with the certificates of ``socnav certs make`` (keys readable by
    the services' user, uid 1000, as the README says): every service connects over mutual TLS to a router that
    enforces the ACL, the planner drives, and the recorder records the episode. Slow (30 s): the
    same stack over mutual TLS and the ACL runs as processes in tests/test_secure.py."""
    certs = tmp_path / "certs"
    done = subprocess.run([sys.executable, "-m", "services.cli", "certs", "make", "--out", str(certs)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    for path in certs.glob("*.key"):  # readable by the services' user (uid 1000); test keys only
        path.chmod(0o644)
    run = _episode(engine, tmp_path, ["record"], compose_file=SECURE_COMPOSE_FILE,
                   env_extra={"SOCNAV_CERTS": str(certs)})
    _report(pytestconfig, f"secure: {_figures(engine, run)}")
    assert run["code"] == 0 and run["outcome"] == "success" and run["driver"] == "sfm", run["log"]
    assert "router listening on tls/" in run["full_log"], run["log"]
    episode = split_episodes(read_recording(run["recordings"] / "session.mcap"))[-1]
    assert episode.outcome == "success" and len(episode.commands) >= 100, (episode.outcome, len(episode.commands))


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
