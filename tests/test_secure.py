"""The secure profile (deploy/secure/): mutual TLS between every node and the router, and Zenoh's ACL
by certificate name. Real certificates made by ``socnav certs make`` in tmp_path, real processes,
real Zenoh sessions on loopback, multicast off."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import stat
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from helpers import QUIET, Collector, launched_pids, socnav, wait_until
from outsiders import COMMANDS, WRONG_NAMES, attack
from services import cli
from services.recorder.core import read_recording
from services.recorder.episodes import split_episodes
from services.stack.launch import ACL, REPO, STACKS, acl_identities, load_stack, program_launch, secure_options
from services.tools.router_cmd import GUARD_KEY, may_write
from shared import scenarios
from shared.bus import CONTROL, RELIABLE, Bus, ZenohOptions, load_acl, writable_keys
from shared.errors import ConfigError, UnavailableError
from shared.keys import RobotKeys
from shared.messages import EpisodeEvent, Notice, RobotState, VelocityCommand, decode_any

EPISODE = str(STACKS / "episode.yaml")
ROBOT = RobotKeys()
SERVICES = ("sim", "pedestrians", "local-planner", "global-planner", "recorder", "monitor")


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """The CA and every identity's certificate, plus ``intruder``: valid, signed by the CA, named in no
    ACL subject."""
    out = tmp_path_factory.mktemp("certs")
    done = socnav("certs", "make", "--out", str(out), "--name", "intruder", timeout=60)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["identities"] == ["router", *SERVICES, "intruder"]
    return out


@pytest.fixture(scope="module")
def scenario(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("scenario") / "crowd.json"
    scenarios.save([scenarios.generate("crowd", 1, 3)[0]], path)
    return path


def _client(certs: Path, identity: str | None, endpoint: str) -> ZenohOptions:
    tls = secure_options(certs, identity) if identity else {"tls_ca": str(certs / "ca.pem")}
    return ZenohOptions(mode="client", connect=[endpoint], multicast=False, **tls)


def _tls_flags(certs: Path, identity: str) -> list[str]:
    """The ``--tls-ca/--tls-cert/--tls-key`` flags of one identity of a certificate directory."""
    return [arg for flag, value in secure_options(certs, identity).items() for arg in (f"--{flag.replace('_', '-')}", value)]


def _guard(certs: Path, endpoint: str) -> dict:
    """The router's guard report, asked for as the read-only ``monitor``."""
    with Bus.open(_client(certs, "monitor", endpoint)) as bus:
        for reply in bus.session.get(GUARD_KEY, timeout=5.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_string())
    raise AssertionError("the router did not answer on " + GUARD_KEY)


def test_certs_make_one_certificate_per_identity_signed_by_the_ca_with_private_keys(certs):
    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    for name in ("router", *SERVICES, "intruder"):
        cert = x509.load_pem_x509_certificate((certs / f"{name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert cert.issuer == ca.subject
        cert.verify_directly_issued_by(ca)
        assert stat.S_IMODE(os.stat(certs / f"{name}.key").st_mode) == 0o600, name
    sans = x509.load_pem_x509_certificate((certs / "router.pem").read_bytes()).extensions.get_extension_for_class(
        x509.SubjectAlternativeName).value
    assert {"localhost", "router"} <= set(sans.get_values_for_type(x509.DNSName))
    assert acl_identities(ACL) == list(SERVICES)
    again = socnav("certs", "make", "--out", str(certs), timeout=60)
    assert again.returncode == 0 and json.loads(again.stdout)["written"] == [], "existing certificates are kept"


def test_the_acl_lets_each_identity_write_only_its_own_keys():
    """deploy/secure/acl.yaml as the issue states it: only the local planner drives (cmd_vel), only the
    sim writes the world it owns, the recorder and the monitor write nothing."""
    writable = writable_keys(load_acl(str(ACL)))
    other = RobotKeys("alpha")
    owned = {"sim": [ROBOT.state, ROBOT.goal, ROBOT.events, ROBOT.obstacles, ROBOT.clock,
                     other.state, other.obstacles, other.clock],
             "pedestrians": [ROBOT.pedestrians, other.pedestrians],
             "local-planner": [ROBOT.cmd_vel, other.cmd_vel, ROBOT.notice("local-planner"),
                               other.notice("local-planner")],
             "global-planner": [ROBOT.path, other.path],
             "recorder": [], "monitor": [], "intruder": []}
    nobodys = [ROBOT.notice(service) for service in SERVICES if service != "local-planner"]
    every = sorted({key for keys in owned.values() for key in keys} | set(nobodys))
    for identity, keys in owned.items():
        assert sorted(k for k in every if may_write(writable, identity, k)) == sorted(keys), identity
    assert not may_write(writable, "sim", ROBOT.alive("local-planner"))


def _allowed(acl: dict, identity: str, message: str, flow: str, key: str) -> bool:
    """Whether an allow rule of one of the identity's policies covers ``message`` in ``flow`` on ``key``."""
    rules = {rule["id"]: rule for rule in acl["rules"]}
    subjects = {subject["id"] for subject in acl["subjects"] if identity in subject["cert_common_names"]}
    return any(zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key))
               for policy in acl["policies"] if subjects & set(policy["subjects"])
               for rule in (rules[rule_id] for rule_id in policy["rules"])
               if rule["permission"] == "allow" and message in rule["messages"] and flow in rule["flows"]
               for expr in rule["key_exprs"])


def test_the_acl_lets_the_monitor_and_the_recorder_read_the_notices_and_the_local_planner_watch_the_global():
    """A service's notices reach the read-only identities; the local planner may see the global planner's
    token (it keeps the last path when that goes) but no one else's but the sim's."""
    acl = load_acl(str(ACL))
    notice = ROBOT.notice("local-planner")
    readers = [name for name in (*SERVICES, "intruder")
               if _allowed(acl, name, "declare_subscriber", "ingress", notice) and _allowed(acl, name, "put", "egress", notice)]
    assert readers == ["recorder", "monitor"]
    watched = [service for service in SERVICES
               if _allowed(acl, "local-planner", "declare_liveliness_subscriber", "ingress", ROBOT.alive(service))
               and _allowed(acl, "local-planner", "liveliness_token", "egress", ROBOT.alive(service))]
    assert watched == ["sim", "global-planner"]


def test_only_a_certificate_of_the_ca_connects_and_a_router_with_one_listens_on_tls_only(certs, tmp_path, processes):
    router = processes.socnav("router", "--listen", "tls/127.0.0.1:0", "--no-multicast", "--acl", str(ACL),
                              *_tls_flags(certs, "router"))
    endpoint = json.loads(processes.lines(router, 1)[0])["router"][0]
    port = endpoint.rsplit(":", 1)[-1]
    with Bus.open(_client(certs, "monitor", endpoint)) as bus:  # the control: a valid certificate connects
        assert bus.session.info.routers_zid(), "a client with a certificate reached the router"
    stranger = tmp_path / "stranger"
    assert socnav("certs", "make", "--out", str(stranger), timeout=60).returncode == 0
    refused = {"plain tcp": ZenohOptions(mode="client", connect=[f"tcp/127.0.0.1:{port}"], multicast=False),
               "tls without a client certificate": _client(certs, None, endpoint),
               "a certificate of another CA": ZenohOptions(mode="client", connect=[endpoint], multicast=False,
                                                           **{**secure_options(stranger, "local-planner"),
                                                              "tls_ca": str(certs / "ca.pem")})}
    for what, options in refused.items():
        with pytest.raises(UnavailableError, match="cannot open Zenoh session"):
            Bus.open(options).close()
            pytest.fail(f"{what}: connected")
    assert router.poll() is None
    code = cli.main(["router", "--listen", "tcp/127.0.0.1:0", *_tls_flags(certs, "router")])
    assert code == 2


def test_outsiders_neither_drive_the_robot_nor_read_its_state_and_the_router_counts_each_refusal(
        certs, scenario, tmp_path, processes):
    """A secure router and a realtime sim with no planner (only a command could move the robot):
    sessions with no certificate or one of another CA are refused at the handshake, valid ones of the
    wrong name (``intruder``, the sim's) connect but hear no state and move nothing, and the router's
    guard report counts every refusal and denial. The compose stack gets the same in test_compose."""
    router = processes.socnav(*QUIET, "router", "--listen", "tls/127.0.0.1:0", "--no-multicast", "--acl", str(ACL),
                              *_tls_flags(certs, "router"))
    endpoint = json.loads(processes.lines(router, 1)[0])["router"][0]
    sim = processes.socnav(*QUIET, "sim", "--scenario", str(scenario), "--timing", "realtime", "--participants", "",
                           "--answers", "", "--max-ticks", "100000", "--mode", "client", "--connect", endpoint,
                           "--no-multicast", *_tls_flags(certs, "sim"))
    stranger = tmp_path / "stranger"
    assert socnav("certs", "make", "--out", str(stranger), timeout=60).returncode == 0
    with Bus.open(_client(certs, "monitor", endpoint)) as monitor:
        states = Collector(monitor, ROBOT.state, RobotState)
        assert states.wait_for(lambda m: True, 30), processes.text(sim)[-3000:]
        result = attack(int(endpoint.rsplit(":", 1)[-1]), certs, stranger)
        report = wait_until(lambda: (r := _guard(certs, endpoint))["denied_publisher_declarations"] >= 2 and r, 10)
    heard = states.messages()
    assert report, "the guard saw no denied publisher"
    assert result.refused == dict.fromkeys(result.refused, True) and len(result.refused) == 3, result.refused
    assert result.states_heard == {"intruder": 0, "sim": 0} and len(heard) > 20, (result.states_heard, len(heard))
    assert result.commands_sent == dict.fromkeys(WRONG_NAMES, COMMANDS), result.commands_sent
    start = heard[0]
    assert all((m.x, m.y, m.theta) == (start.x, start.y, start.theta) for m in heard), "the robot moved"
    assert report["refused_connections"] >= 3, report
    denied = {(entry["identity"], entry["action"], entry["key"]) for entry in report["denied"]}
    for name in WRONG_NAMES:
        assert (name, "Declare Subscriber", ROBOT.state) in denied, report
        assert ((name, "Put", ROBOT.cmd_vel) in denied
                or any((e["identity"], e["key"]) == (name, ROBOT.cmd_vel) for e in report["denied_publishers"])), report
    assert report["unknown_identities"] >= 1, "intruder: a name no subject lists"
    assert router.poll() is None and sim.poll() is None
    print(f"\noutsiders against the secure router: {len(result.refused)} refused at the handshake "
          f"({', '.join(report['refused_reasons'])}); {', '.join(WRONG_NAMES)} sent "
          f"{sum(result.commands_sent.values())} commands and heard {sum(result.states_heard.values())} of the "
          f"{len(heard)} states the monitor heard; the robot did not move; guard: {report['refused_connections']} "
          f"refused connections, {report['denied_messages']} denied messages, "
          f"{report['denied_publisher_declarations']} denied publishers")


HELD_ROUTER = """
import os, sys, time
from services.tools import router_cmd
release = sys.argv[1]
def held(line):
    while not os.path.exists(release):
        time.sleep(0.05)
    zenoh_log.line(line)
zenoh_log = router_cmd.ZenohLog(handle=held)
sys.exit(router_cmd.run(router_cmd.build_parser("router").parse_args(sys.argv[2:]), zenoh_log=zenoh_log))
"""
"""``socnav router`` whose guard parses no line of Zenoh's log until the file argv[1] exists."""


def test_the_router_routes_while_its_guard_reads_none_of_zenohs_log_and_then_reads_it_all(
        certs, tmp_path, processes):
    """Under the ACL Zenoh logs two lines for every sample it routes, from the threads that route
    it. With the guard's parser held, the sim's 3000 states (congestion control BLOCK, about 1.5 MB
    of log, past the pipe's 1 MiB) all reach the local planner; released, the guard reads every
    line, drops none, and counts the subscription the ACL denied meanwhile."""
    release = tmp_path / "release"
    router = processes.start([sys.executable, "-c", HELD_ROUTER, str(release), "--listen", "tls/127.0.0.1:0",
                              "--no-multicast", "--acl", str(ACL), *_tls_flags(certs, "router")])
    endpoint = json.loads(processes.lines(router, 1)[0])["router"][0]
    count = 3000
    with (Bus.open(_client(certs, "sim", endpoint)) as sim, Bus.open(_client(certs, "local-planner", endpoint)) as planner,
          Bus.open(_client(certs, "pedestrians", endpoint)) as pedestrians):
        states = Collector(planner, ROBOT.state, RobotState)
        pedestrians.session.declare_subscriber(ROBOT.cmd_vel, lambda _sample: None)
        publisher = sim.publisher(ROBOT.state, RobotState, RELIABLE)
        assert wait_until(lambda: publisher.put(RobotState(stamp=0.0, seq=0, x=0.0, y=0.0, theta=0.0, vx=0.0,
                                                           vy=0.0, omega=0.0)) or states.messages(), 10, 0.1)

        def publish() -> None:
            for seq in range(1, count + 1):
                publisher.put(RobotState(stamp=seq * 0.05, seq=seq, x=0.0, y=0.0, theta=0.0, vx=0.0, vy=0.0, omega=0.0))
                time.sleep(0.001)

        sender = threading.Thread(target=publish, daemon=True)
        sender.start()
        sender.join(timeout=60)
        assert not sender.is_alive(), "the sim's puts blocked: the router waits for its log reader"
        heard = wait_until(lambda: (seqs := {m.seq for m in states.messages()}) >= set(range(1, count + 1)) and seqs, 10)
        assert heard, f"{count - len({m.seq for m in states.messages()} & set(range(1, count + 1)))} states lost"
        release.touch()
        report = wait_until(lambda: (r := _guard(certs, endpoint))["zenoh_log"]["lines"] >= 2 * count
                            and any(e["identity"] == "pedestrians" and e["key"] == ROBOT.cmd_vel for e in r["denied"])
                            and r, 30, 0.2)
    assert report, _guard(certs, endpoint)
    assert report["zenoh_log"]["dropped_lines"] == 0, report["zenoh_log"]
    assert router.poll() is None, processes.text(router)[-2000:]


def _serial(path: Path) -> int:
    return x509.load_pem_x509_certificate(path.read_bytes()).serial_number


def test_a_certificate_is_rotated_by_restarting_its_service_alone(certs, tmp_path, processes):
    """docs/security.md's rotation: ``socnav certs make --renew local-planner`` issues a new pair from
    the same CA while the secure stack drives (realtime); the local planner, killed, is restarted by
    its policy with the new pair and rejoins, the robot reaches the goal, and no other node restarted."""
    own = tmp_path / "certs"
    shutil.copytree(certs, own)
    scenario = tmp_path / "straight.json"
    scenario.write_text(json.dumps({"name": "straight", "seed": 1, "time_limit": 30.0,
                                    "robot": {"start": [0.0, 0.0], "goal": [0.0, 3.0]}}))
    before = _serial(own / "local-planner.pem")
    launch = processes.socnav("launch", EPISODE, "--secure", str(own), "--param", f"scenario={scenario}",
                              "--param", "timing=realtime", "--param", f"out={tmp_path / 'out'}")
    processes.wait_text(launch, "socnav.sim: cmd_vel from sfm: driving", stream="stdout", timeout=60)
    renewed = socnav("certs", "make", "--out", str(own), "--renew", "local-planner", timeout=60)
    assert renewed.returncode == 0 and json.loads(renewed.stdout)["written"] == ["local-planner"], renewed.stderr
    first = launched_pids(processes.text(launch, "stdout"))["local-planner"][0]
    os.kill(first, signal.SIGKILL)
    assert processes.exit_code(launch, 90) == 0, processes.text(launch, "stdout")[-3000:]
    output = processes.text(launch, "stdout")
    started = {name: len(pids) for name, pids in launched_pids(output).items()}
    assert started["local-planner"] == 2, started
    assert all(started[name] == 1 for name in ("router", "sim", "pedestrians")), started
    after = _serial(own / "local-planner.pem")
    assert after != before and _serial(own / "sim.pem") == _serial(certs / "sim.pem"), "only its pair is new"
    checked = socnav("certs", "check", str(own), timeout=60)
    assert checked.returncode == 0, checked.stdout
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["outcome"] == "success" and metrics["stats"]["watchdog_stops"] >= 1, metrics
    print(f"\nrotated local-planner's certificate (serial {before:x} -> {after:x}) mid-episode; the planner "
          f"restarted with it and rejoined, the other nodes kept running; outcome {metrics['outcome']} after "
          f"{metrics['time']:.2f} s")


def test_under_the_acl_the_monitor_hears_the_local_planners_notice_and_no_forged_one(certs, processes):
    """Real sessions through a router with the ACL: the local planner's notice reaches the monitor, a
    notice the sim forges on that key and an outcome the local planner forges on ``events`` do not;
    the local planner sees the global planner's token."""
    router = processes.socnav("router", "--listen", "tls/127.0.0.1:0", "--no-multicast", "--acl", str(ACL),
                              *_tls_flags(certs, "router"))
    endpoint = json.loads(processes.lines(router, 1)[0])["router"][0]
    key = ROBOT.notice("local-planner")
    with Bus.open(_client(certs, "monitor", endpoint)) as monitor, \
            Bus.open(_client(certs, "local-planner", endpoint)) as planner, \
            Bus.open(_client(certs, "sim", endpoint)) as sim, \
            Bus.open(_client(certs, "global-planner", endpoint)) as global_planner:
        notices = Collector(monitor, ROBOT.notices, Notice)
        events = Collector(monitor, ROBOT.events, EpisodeEvent)
        tokens = []
        planner.watch_liveliness(ROBOT.alive("global-planner"), lambda _key, alive: tokens.append(alive))
        global_planner.liveliness_token(ROBOT.alive("global-planner"))
        genuine = planner.publisher(key, Notice, RELIABLE)
        forged = sim.publisher(key, Notice, RELIABLE)
        outcome = planner.publisher(ROBOT.events, EpisodeEvent, RELIABLE)
        assert genuine.wait_for_subscribers(10.0), "the router told the local planner of the monitor's subscriber"
        for seq, publisher, service in ((0, forged, "sim"), (0, genuine, "local-planner")):
            publisher.put(Notice(stamp=1.0, seq=seq, service=service, kind="path_kept", detail="test"))
        outcome.put(EpisodeEvent(stamp=1.0, seq=0, kind="collision", detail="forged"))
        assert notices.wait_for(lambda n: n.service == "local-planner", 10)
        assert wait_until(lambda: tokens == [True], 10), tokens
        # what the ACL must keep from happening, watched for half a second more (the genuine notice came
        # sooner): the absence is what is tested, so this wait ends early only in a failure
        leaked = wait_until(lambda: (len(notices.messages()) > 1 or events.messages() or forged.has_subscribers()
                                     or outcome.has_subscribers()), 0.5)
        assert not leaked, "a forged notice or outcome, or a forger told of a subscriber"
    assert [n.service for n in notices.messages()] == ["local-planner"]
    assert events.messages() == []


@pytest.mark.slow  # 19 s; the notice itself is in test_faults and, under the ACL, in the real-session test above
def test_the_secure_stack_says_the_global_planner_is_gone_and_back_and_records_it(certs, tmp_path, processes):
    """``socnav launch --secure`` (realtime, a global planner, the recorder): the global planner SIGKILLed
    and restarted by its policy; the launcher prints both notices of the local planner, the recording
    holds them on the notice key, and its one episode still ends in success."""
    scenario = tmp_path / "corridor.json"
    scenario.write_text(json.dumps({"name": "corridor", "seed": 3, "time_limit": 40.0,
                                    "robot": {"start": [0.0, 0.0], "goal": [0.0, 10.0]},
                                    "obstacles": [{"center": [-1.5, 5.0], "radius": 0.3}]}))
    recording = tmp_path / "rec.mcap"
    launch = processes.socnav("launch", EPISODE, "--secure", str(certs), "--param", f"scenario={scenario}",
                              "--param", "timing=realtime", "--param", "global_planner=straight",
                              "--param", f"recording={recording}", "--param", f"out={tmp_path / 'out'}")
    processes.wait_text(launch, "episode corridor started", stream="stdout", timeout=90)
    # killed once it has sent its path and the robot drives: the local planner then has a path to keep
    processes.wait_text(launch, "socnav.global_planner: path 0 to", stream="stdout", timeout=30)
    processes.wait_text(launch, "socnav.sim: cmd_vel from", stream="stdout", timeout=30)
    output = processes.text(launch, "stdout")
    pid = int(re.search(r"started global-planner \(pid (\d+)\)", output).group(1))
    os.kill(pid, signal.SIGKILL)
    assert processes.exit_code(launch, 90) == 0, processes.text(launch, "stdout")[-3000:]
    output = processes.text(launch, "stdout")
    printed = re.findall(r"^launch +\| local-planner: (path_kept|path_restored) \((.*)\)$", output, re.MULTILINE)
    assert [kind for kind, _ in printed] == ["path_kept", "path_restored"], output[-3000:]
    assert "global-planner exited with code -9; restart 1 of 5" in output
    records = read_recording(recording)
    notices = [decode_any(r.payload) for r in records if r.topic == ROBOT.notice("local-planner")]
    assert [(n.kind, n.detail) for n in notices] == printed
    episodes = split_episodes(records)
    assert [e.outcome for e in episodes] == ["success"], "a notice is no outcome"
    assert sum(r.topic == ROBOT.path for r in records) >= 2, "a path from each global planner"
    kept, restored = notices
    print(f"\nsecure stack, global planner SIGKILLed at sim time {kept.stamp:.2f} s and restarted by the launcher: "
          f"path_kept then path_restored at {restored.stamp:.2f} s printed and recorded; outcome success")
    print("\n".join(line for line in output.splitlines() if "local-planner: path_" in line))


class Intruder:
    """A client with a valid certificate of another identity publishing ``cmd_vel`` at 1 kHz: commands
    that, delivered, would drive the robot and answer lockstep ticks (their seqs are tick numbers)."""

    def __init__(self, bus: Bus, rate: float = 1000.0):
        self.publisher = bus.publisher(ROBOT.cmd_vel, VelocityCommand, CONTROL)
        self.period, self.sent, self.saw_subscriber = 1.0 / rate, 0, False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        next_at = time.monotonic()
        while not self._stop.is_set():
            seq = self.sent % 400
            self.publisher.put(VelocityCommand(stamp=seq * 0.05, seq=seq, vx=0.8, vy=-0.5, omega=1.5, source="intruder"))
            self.sent += 1
            self.saw_subscriber |= self.publisher.has_subscribers()
            next_at += self.period
            time.sleep(max(0.0, next_at - time.monotonic()))  # the 1 kHz pace is what is tested, not a wait

    def __enter__(self) -> "Intruder":
        self.started = time.monotonic()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.elapsed = time.monotonic() - self.started


@pytest.mark.slow  # 9 s; a stranger refused a session and a forged notice unheard are the default tier's
def test_the_secure_stack_reaches_the_goal_and_a_stranger_driving_at_1khz_changes_nothing(certs, scenario, tmp_path):
    started = time.monotonic()
    clean = socnav("launch", EPISODE, "--secure", str(certs), "--param", f"scenario={scenario}",
                   "--param", f"out={tmp_path / 'clean'}", timeout=120)
    assert clean.returncode == 0, clean.stdout[-3000:]
    assert "router listening on tls/127.0.0.1:" in clean.stdout and "--tls-cert" in clean.stdout
    assert "episode crowd-3-00000: success" in clean.stdout
    clean_s = time.monotonic() - started

    params = {"scenario": scenario, "out": tmp_path / "attacked", "certs": certs}
    deadline = time.monotonic() + 120
    with program_launch(load_stack("episode"), params, tmp_path / "attacked") as run:
        run.start(deadline, nodes=[])  # the router alone: the intruders are on before tick 0
        assert run.connect.startswith("tls/127.0.0.1:")
        with Bus.open(_client(certs, "pedestrians", run.connect)) as known, \
                Bus.open(_client(certs, "intruder", run.connect)) as unknown, Intruder(known) as a, Intruder(unknown) as b:
            seen = wait_until(lambda: (r := _guard(certs, run.connect))["denied_publisher_declarations"] >= 2 and r, 10)
            assert seen, "the router's guard did not see the intruders' publishers"
            run.start(deadline)
            run.supervise(deadline=deadline)
            report = _guard(certs, run.connect)
            run.finish(deadline)
    metrics = {name: json.loads((tmp_path / name / "metrics.json").read_text()) for name in ("clean", "attacked")}
    ticks = metrics["attacked"]["ticks"]
    for intruder in (a, b):
        # counted in the episode's ticks, not in wall time: the seqs run 0..399, one a command, so this many
        # forged a command with every tick number of the episode, however slowly a loaded machine ran them
        assert ticks < 400 and intruder.sent >= ticks, (intruder.sent, ticks)
        assert not intruder.saw_subscriber, "the router never tells an identity that may not write cmd_vel of its subscribers"
    denied = {(entry["identity"], entry["key"]) for entry in report["denied_publishers"]}
    assert denied == {("pedestrians", ROBOT.cmd_vel), ("intruder", ROBOT.cmd_vel)}, report

    assert metrics["clean"]["outcome"] == metrics["attacked"]["outcome"] == "success"
    trajectories = {name: np.load(tmp_path / name / "trajectory.npz") for name in ("clean", "attacked")}
    for field in ("times", "robot", "pedestrians", "commands", "twists"):
        assert np.array_equal(trajectories["clean"][field], trajectories["attacked"][field], equal_nan=True), field
    print(f"\nsecure stack (mTLS + ACL, lockstep, crowd-3-00000): socnav launch --secure {clean_s:.1f} s; "
          f"two intruders sent {a.sent} and {b.sent} cmd_vel ({ticks} ticks) in {a.elapsed:.1f} s "
          f"({a.sent / a.elapsed:.0f} and {b.sent / b.elapsed:.0f} Hz), trajectory bit-identical; "
          f"router guard: {report['denied_publisher_declarations']} denied publisher declarations")


def test_the_compose_file_is_secure_and_the_open_one_publishes_on_loopback_only():
    """docker-compose.yml: every container with its own certificate from the socnav-certs volume (the
    router's writable: it makes the missing ones), the router on tls/ with the ACL. The open profile,
    docker-compose.open.yml: plain tcp/, no certificate anywhere, the port on 127.0.0.1 only."""
    done = socnav("stack", "compose", "deploy/stacks/episode.yaml", timeout=60)
    assert done.returncode == 0, done.stderr
    assert (REPO / "docker-compose.yml").read_text() == done.stdout, \
        "regenerate: socnav stack compose deploy/stacks/episode.yaml > docker-compose.yml"
    secure = yaml.safe_load(done.stdout)
    assert secure["volumes"] == {"socnav-certs": {}}
    nodes = {"local-planner-alt": "local-planner"}
    for name, spec in secure["services"].items():
        identity = nodes.get(name, name)
        command = spec["command"]
        assert command[command.index("--tls-cert") + 1] == f"/certs/{identity}.pem", name
        assert command[command.index("--tls-key") + 1] == f"/certs/{identity}.key", name
        assert spec["environment"]["SOCNAV_ZENOH_TLS_CERT"] == "/certs/monitor.pem", "health checks run as monitor"
        if name == "router":
            assert command[command.index("--listen") + 1].startswith("tls/") and "--acl" in command
            assert command[command.index("--make-certs") + 1] == "/certs" and "--insecure" not in command
            assert spec["volumes"] == ["${SOCNAV_CERTS:-socnav-certs}:/certs"]
        else:
            assert spec["environment"]["SOCNAV_ZENOH_CONNECT"] == "tls/router:7447", name
            assert float(spec["environment"]["SOCNAV_ZENOH_TLS_WAIT"]) > 0, name
            assert "${SOCNAV_CERTS:-socnav-certs}:/certs:ro" in spec["volumes"], name

    done = socnav("stack", "compose", "deploy/stacks/episode.yaml", "--open", timeout=60)
    assert done.returncode == 0, done.stderr
    assert (REPO / "docker-compose.open.yml").read_text() == done.stdout, \
        "regenerate: socnav stack compose deploy/stacks/episode.yaml --open > docker-compose.open.yml"
    opened = yaml.safe_load(done.stdout)
    assert "volumes" not in opened and "tls" not in done.stdout.replace("docker-compose", "")
    router = opened["services"]["router"]
    assert router["ports"] == ["127.0.0.1:${SOCNAV_PORT:-7447}:7447"]
    assert router["command"][router["command"].index("--listen") + 1] == "tcp/0.0.0.0:7447"
    assert "--insecure" in router["command"], "inside its container the router listens on every address"
    for name, spec in opened["services"].items():
        assert "--tls-cert" not in spec["command"] and "--make-certs" not in spec["command"], name


def test_a_plain_listener_beyond_loopback_is_refused_unless_insecure(scenario, tmp_path, processes):
    """The router, a service and ``socnav launch`` each refuse a plain tcp/ listener on every address
    (exit 2, saying why and how to make certificates); ``--insecure`` lets the router open it; a peer
    given no listener listens on loopback; tls/ and loopback listeners are as they were."""
    config = tmp_path / "zenoh.json5"
    config.write_text('{mode: "peer", listen: {endpoints: ["tcp/0.0.0.0:0"]}}')
    for argv, flag in ((["router", "--listen", "tcp/0.0.0.0:0", "--no-multicast"], "--listen"),
                       (["sim", "--scenario", str(scenario), "--listen", "tcp/[::]:0", "--no-multicast"], "--listen"),
                       (["pedestrians", "--scenario", str(scenario), "--config", str(config)], "--config"),
                       (["launch", EPISODE, "--param", f"scenario={scenario}", "--param", "listen=tcp/0.0.0.0:0"],
                        "--param listen")):
        done = socnav(*argv, timeout=60)
        assert done.returncode == 2, (argv, done.stdout[-2000:], done.stderr[-2000:])
        message = done.stderr
        assert f"{flag}: " in message and "beyond loopback admits anyone" in message, message
        assert "socnav certs make" in message and "--insecure" in message, message
    router = processes.socnav("router", "--listen", "tcp/0.0.0.0:0", "--no-multicast", "--insecure")
    endpoints = json.loads(processes.lines(router, 1)[0])["router"]
    assert endpoints and not all(e.startswith("tcp/127.") for e in endpoints), endpoints
    assert json.loads(ZenohOptions().to_config().get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    for endpoint in ("tcp/127.0.0.1:0", "tcp/localhost:0", "tcp/[::1]:0", "tls/0.0.0.0:0"):
        assert json.loads(ZenohOptions(listen=[endpoint]).to_config().get_json("listen/endpoints")) == [endpoint]


def test_a_service_waits_for_its_certificate_and_a_signal_ends_the_wait(certs, scenario, tmp_path, processes):
    """SOCNAV_ZENOH_TLS_WAIT (compose: the router makes the certificates on its first start): a sim
    whose files are not there yet says it waits, and connects once they appear; a service still
    waiting when SIGTERM comes exits at once."""
    router = processes.socnav(*QUIET, "router", "--listen", "tls/127.0.0.1:0", "--no-multicast", "--acl", str(ACL),
                              *_tls_flags(certs, "router"))
    endpoint = json.loads(processes.lines(router, 1)[0])["router"][0]
    later = tmp_path / "later"
    later.mkdir()
    wait = {"SOCNAV_ZENOH_TLS_WAIT": "60"}
    sim = processes.socnav("sim", "--scenario", str(scenario), "--timing", "realtime", "--participants", "",
                           "--answers", "", "--max-ticks", "100000", "--mode", "client", "--connect", endpoint,
                           "--no-multicast", *_tls_flags(later, "sim"), env=wait)
    processes.wait_text(sim, "waiting up to 60 s for", timeout=30)
    pedestrians = processes.socnav("pedestrians", "--scenario", str(scenario), "--mode", "client", "--connect",
                                   endpoint, "--no-multicast", *_tls_flags(tmp_path / "never", "pedestrians"), env=wait)
    processes.wait_text(pedestrians, "waiting up to 60 s for", timeout=30)
    for name in ("ca.pem", "sim.pem", "sim.key"):
        shutil.copy(certs / name, later / name)
    with Bus.open(_client(certs, "monitor", endpoint)) as monitor:
        states = Collector(monitor, ROBOT.state, RobotState)
        alive: set[str] = set()
        monitor.watch_liveliness(ROBOT.alive_all, lambda key, up: (alive.add if up else alive.discard)(key))
        assert states.wait_for(lambda m: True, 30), (f"tokens the monitor sees: {sorted(alive)}\nsim:\n"
                                                     f"{processes.text(sim)[-3000:]}\nrouter:\n"
                                                     f"{processes.text(router)[-3000:]}")
    pedestrians.send_signal(signal.SIGTERM)
    assert processes.exit_code(pedestrians, 10) == 1 and "stopped while waiting for" in processes.text(pedestrians)
    assert sim.poll() is None


def test_tls_and_acl_options_are_errors_naming_the_flag(certs, tmp_path):
    tls = secure_options(certs, "sim")
    for options, message in (
            (ZenohOptions(tls_cert=tls["tls_cert"], tls_key=tls["tls_key"]), "--tls-ca: a TLS session needs the CA"),
            (ZenohOptions(tls_ca=tls["tls_ca"], tls_cert=tls["tls_cert"]), "--tls-cert and --tls-key: give both"),
            (ZenohOptions(**{**tls, "tls_key": str(tmp_path / "none.key")}), "--tls-key: .*none.key: no such file"),
            (ZenohOptions(acl_file=str(tmp_path / "none.yaml")), "--acl: cannot read")):
        with pytest.raises(ConfigError, match=message):
            options.to_config()
    (tmp_path / "bad.yaml").write_text("enabled: true\nrules: {}\n")
    with pytest.raises(ConfigError, match="--acl: .*bad.yaml: rules: expected a list"):
        load_acl(str(tmp_path / "bad.yaml"))


def test_certs_check_says_what_expires_when_and_what_the_ca_did_not_sign(tmp_path):
    import datetime

    from services.tools.certs_cmd import check, make

    make(tmp_path / "certs", ["sim"], days=10)
    make(tmp_path / "other", ["intruder"], days=400)
    (tmp_path / "certs" / "intruder.pem").write_bytes((tmp_path / "other" / "intruder.pem").read_bytes())
    rows, fine = check(tmp_path / "certs", warn_days=30)
    status = {row["name"]: row["status"] for row in rows}
    assert status.pop("intruder") == "foreign" and {"router", "sim"} <= set(status)
    assert set(status.values()) == {"expiring"}, "the CA, the router and the sim: ten days left, warned at thirty"
    assert not fine and all(9.9 <= row["days_left"] <= 10.0 for row in rows if row["name"] != "intruder")
    (tmp_path / "certs" / "intruder.pem").unlink()
    assert check(tmp_path / "certs", warn_days=5)[1], "ten days left, warned at five: fine"
    later = datetime.datetime.now(datetime.timezone.utc) + datetime.timedelta(days=11)
    assert {row["status"] for row in check(tmp_path / "certs", 5, now=later)[0]} == {"expired"}
    done = socnav("certs", "check", str(tmp_path / "certs"), "--warn-days", "30")
    assert done.returncode == 1 and json.loads(done.stdout.splitlines()[-1])["expiring"] == len(rows) - 1
