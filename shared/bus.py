"""The Zenoh bus: one way to open a session from CLI flags, and typed pub/sub over the messages.

Every service CLI takes the same flags (as in zenoh-python's examples) with environment-variable
equivalents for containers::

    --mode {peer,client,router}   SOCNAV_ZENOH_MODE
    --connect ENDPOINT (repeat)   SOCNAV_ZENOH_CONNECT   (comma-separated)
    --listen ENDPOINT (repeat)    SOCNAV_ZENOH_LISTEN    (comma-separated)
    --config FILE                 SOCNAV_ZENOH_CONFIG    (a Zenoh JSON5 config file)
    --no-multicast                SOCNAV_ZENOH_NO_MULTICAST=1
    --tls-ca FILE                 SOCNAV_ZENOH_TLS_CA    (the CA every TLS peer's certificate must chain to)
    --tls-cert FILE               SOCNAV_ZENOH_TLS_CERT  (this node's certificate: mutual TLS)
    --tls-key FILE                SOCNAV_ZENOH_TLS_KEY   (its private key)
    --insecure                    SOCNAV_ZENOH_INSECURE=1 (allow a plain listener beyond loopback)
                                  SOCNAV_ZENOH_TLS_WAIT  (seconds to wait for the --tls-* files to appear)

Flags win over environment variables, which win over the config file. The transport lease is
lowered to 2 s so a dead peer is noticed quickly. With a certificate the session does mutual TLS
on ``tls/`` endpoints, as client and as listener: the router of the secure profile
(``deploy/secure/``) admits only peers whose certificate its CA signed, and its ACL
(:func:`load_acl`, ``socnav router --acl``) decides by the certificate's common name what each may do.

Secure by default: a plain (not ``tls/``) listener on an address other than loopback admits anyone
who reaches the host, who could then publish ``cmd_vel`` and drive the robot, so a session refuses
to open one (a :class:`ConfigError` that says how to make certificates) unless ``--insecure``
says its owner accepts that. A peer given no listener listens on ``tcp/127.0.0.1:0`` rather than
Zenoh's default of every interface. Loopback endpoints are unchanged, so one machine works as before.

Subscribers decode and validate every sample; a bad payload is counted and logged (rate-limited)
and never raised into the caller. Handler exceptions are caught, counted and logged too.
"""

from __future__ import annotations

import argparse
import atexit
import ipaddress
import json
import logging
import math
import os
import re
import socket
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Generic, NamedTuple, TypeVar

import yaml
import zenoh

from shared.errors import ConfigError, DecodeError, UnavailableError, yaml_problem
from shared.messages import Message, check_size

log = logging.getLogger("socnav.bus")

MSGPACK_ENCODING = "application/msgpack"
DEFAULT_LEASE_MS = 2000
MODES = ("peer", "client", "router")

M = TypeVar("M", bound=Message)

SHUTDOWN = threading.Event()
"""Set by a service's SIGINT/SIGTERM handler (``shared.node.stop_event``): a session still waiting
for its certificate files gives up at once."""


class QoS(NamedTuple):
    """Publisher quality of service."""

    congestion: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool


# Velocity commands: never queue stale commands, go first, skip batching.
CONTROL = QoS(zenoh.CongestionControl.DROP, zenoh.Priority.REAL_TIME, True)
# World state streamed at the control rate.
STREAM = QoS(zenoh.CongestionControl.DROP, zenoh.Priority.DATA_HIGH, False)
# Messages that must not be lost (events, lockstep answers, recorder-bound traffic).
RELIABLE = QoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA, False)


@dataclass
class ZenohOptions:
    """How to open a Zenoh session; built from flags and environment by :func:`options_from_args`."""

    mode: str | None = None
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None
    multicast: bool = True
    lease_ms: int = DEFAULT_LEASE_MS
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    acl_file: str | None = None
    """A router's access control (``socnav router --acl``), see :func:`load_acl`."""
    insecure: bool = False
    """Allow plain listeners on addresses other than loopback (``--insecure``): see the module doc."""
    tls_wait: float = 0.0
    """Seconds to wait for the ``--tls-*`` files to appear (compose: the router makes them on its
    first start, ``socnav router --make-certs``); 0: a missing file is an error at once."""

    def to_config(self) -> zenoh.Config:
        if self.mode is not None and self.mode not in MODES:
            raise ConfigError(f"--mode: {self.mode!r} is not one of {', '.join(MODES)}")
        if self.config_file:
            try:
                config = zenoh.Config.from_file(self.config_file)
            except Exception as exc:  # noqa: BLE001 - zenoh raises ZError with a message
                raise ConfigError(f"--config: cannot load {self.config_file}: {zenoh_reason(exc)}") from None
        else:
            config = zenoh.Config()
        if self.mode is not None or not self.config_file:
            _insert(config, "mode", self.mode or "peer", "--mode")
        if self.connect:
            _check_endpoints(self.connect, "--connect")
            _insert(config, "connect/endpoints", self.connect, "--connect")
        if self.listen:
            _check_endpoints(self.listen, "--listen")
            _insert(config, "listen/endpoints", self.listen, "--listen")
        self._check_listeners(config)
        if not self.multicast:
            _insert(config, "scouting/multicast/enabled", False, "--no-multicast")
        _insert(config, "transport/link/tx/lease", int(self.lease_ms), "lease")
        self._insert_tls(config)
        if self.acl_file:
            _insert(config, "access_control", load_acl(self.acl_file), "--acl")
        return config

    def _wait_for_files(self, paths: list[str]) -> None:
        """Up to ``tls_wait`` s for every path to exist (logged once when one is missing)."""
        deadline = time.monotonic() + self.tls_wait
        missing = [path for path in paths if not os.path.isfile(path)]
        if missing and self.tls_wait > 0:
            log.info("waiting up to %.0f s for %s (made by the router on its first start)", self.tls_wait,
                     ", ".join(missing))
        while missing and time.monotonic() < deadline:
            if SHUTDOWN.wait(0.2):
                raise UnavailableError(f"stopped while waiting for {', '.join(missing)}")
            missing = [path for path in missing if not os.path.isfile(path)]

    def _check_listeners(self, config: zenoh.Config) -> None:
        """Refuse a plain listener beyond loopback unless ``insecure``; give a peer with no listener
        a loopback one (Zenoh's default listens on every interface)."""
        if self.listen:
            listeners, flag = self.listen, "--listen"
        else:
            listeners, flag = _configured_listeners(config), "--config"
        mode = _config_mode(config)
        if not listeners and mode == "peer" and not self.insecure:
            _insert(config, "listen/endpoints", [LOOPBACK_LISTENER], "--listen")
        elif not listeners and mode == "router":
            listeners, flag = _listeners(config, mode), "--listen"  # Zenoh's default: every interface
        for endpoint in listeners:
            check_listener(endpoint, flag, self.insecure)

    def _insert_tls(self, config: zenoh.Config) -> None:
        """Mutual TLS: the CA, and this node's certificate both to connect and to listen with."""
        given = {"--tls-ca": self.tls_ca, "--tls-cert": self.tls_cert, "--tls-key": self.tls_key}
        if not any(given.values()):
            return
        self._wait_for_files([path for path in given.values() if path])
        for flag, path in given.items():
            if path and not os.path.isfile(path):
                raise ConfigError(f"{flag}: {path}: no such file")
        if not self.tls_ca:
            raise ConfigError("--tls-ca: a TLS session needs the CA certificate (with --tls-cert/--tls-key)")
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ConfigError("--tls-cert and --tls-key: give both (a certificate and its private key) or neither")
        _insert(config, "transport/link/tls/root_ca_certificate", self.tls_ca, "--tls-ca")
        if self.tls_cert:
            _insert(config, "transport/link/tls/enable_mtls", True, "--tls-cert")
            for role in ("connect", "listen"):
                _insert(config, f"transport/link/tls/{role}_certificate", self.tls_cert, "--tls-cert")
                _insert(config, f"transport/link/tls/{role}_private_key", self.tls_key, "--tls-key")


def end_process(code: int) -> None:
    """Exit with ``code`` now, after the exit handlers and with the standard streams flushed, but
    without the interpreter's finalisation. A Zenoh thread can still be handing a last sample (or
    dropping a callback) to Python after its session closed; while the interpreter finalises, such a
    native thread is refused the GIL and aborts the process (SIGABRT, status 134 or -6) after all
    its work was done. Skipping finalisation loses nothing: what a normal exit does first runs
    first, from the main thread: waiting for the threads that are not daemons (a writer finishing
    a file, an executor's workers), then the :mod:`atexit` handlers (logging's flush, temporary
    folders)."""
    if threading.current_thread() is threading.main_thread():
        threading._shutdown()  # what the interpreter calls at exit: join the non-daemon threads
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can reach it
            pass
    os._exit(code)


def load_acl(path: str) -> dict:
    """A Zenoh ``access_control`` section from a YAML (or JSON) file, e.g. ``deploy/secure/acl.yaml``:
    ``enabled``, ``default_permission``, ``rules``, ``subjects``, ``policies`` as Zenoh documents them."""
    try:
        with open(path, encoding="utf-8") as handle:
            acl = yaml.safe_load(handle)
    except OSError as exc:
        raise ConfigError(f"--acl: cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"--acl: {path} is not UTF-8 text (byte {exc.start})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"--acl: {path} is not valid YAML: {yaml_problem(exc)}") from None
    if not isinstance(acl, dict):
        raise ConfigError(f"--acl: {path}: expected a mapping (enabled, default_permission, rules, subjects, "
                          "policies)")
    for section in ("rules", "subjects", "policies"):
        entries = acl.get(section)
        if not isinstance(entries, list):
            raise ConfigError(f"--acl: {path}: {section}: expected a list")
        for index, entry in enumerate(entries):
            if not isinstance(entry, dict):
                raise ConfigError(f"--acl: {path}: {section}[{index}]: expected a mapping")
    for index, subject in enumerate(acl["subjects"]):
        names = subject.get("cert_common_names", [])
        if not (isinstance(names, list) and all(isinstance(name, str) for name in names)):
            raise ConfigError(f"--acl: {path}: subjects[{index}].cert_common_names: expected a list of names")
    return acl


def _insert(config: zenoh.Config, key: str, value: object, flag: str) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except Exception as exc:  # noqa: BLE001
        raise ConfigError(f"{flag}: invalid value {value!r}: {zenoh_reason(exc)}") from None


PORTED_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
"""Endpoint protocols whose address is ``HOST:PORT``."""


def _check_endpoints(endpoints: list[str], flag: str) -> None:
    """Each ``HOST:PORT`` endpoint's port is 0-65535: Zenoh takes any other into its config and
    refuses it only when the session opens, which would read as an unreachable peer (exit 1)."""
    for endpoint in endpoints:
        protocol, _, address = endpoint.partition("/")
        if protocol not in PORTED_PROTOCOLS:
            continue
        host, colon, port = address.split("?")[0].split("#")[0].rpartition(":")
        if not colon or not host:
            raise ConfigError(f"{flag}: {endpoint}: expected {protocol}/HOST:PORT")
        if not (port.isascii() and port.isdigit() and int(port) <= 65535):
            raise ConfigError(f"{flag}: {endpoint}: the port must be a number in 0-65535, got {port!r}")


LOOPBACK_LISTENER = "tcp/127.0.0.1:0"
"""The listener of a peer given none (a port the OS picks, on loopback only)."""
SECURE_PROTOCOLS = ("tls",)
"""Listener protocols that authenticate who connects (mutual TLS with a certificate)."""
LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe")
"""Listener protocols that only this machine can reach."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an IP address, ``[v6]`` or a name) is this machine's loopback only: a name
    counts when every address it resolves to is loopback."""
    host = host.strip("[]").split("%")[0]
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        addresses = {info[4][0] for info in socket.getaddrinfo(host, None)}
    except (OSError, UnicodeError):
        return False
    return bool(addresses) and all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addresses)


def check_listener(endpoint: str, flag: str, insecure: bool) -> None:
    """A ConfigError for a plain listener on an address beyond loopback, unless ``insecure``."""
    protocol, _, address = endpoint.partition("/")
    if insecure or protocol in SECURE_PROTOCOLS or protocol in LOCAL_PROTOCOLS:
        return
    host = address.split("?")[0].split("#")[0].rpartition(":")[0] if protocol in PORTED_PROTOCOLS else ""
    if host and is_loopback(host):
        return
    raise ConfigError(
        f"{flag}: {endpoint}: a plain {protocol}/ listener beyond loopback admits anyone who can reach this "
        "host, who could publish cmd_vel and drive the robot. Listen on tls/ with certificates (socnav certs "
        "make --out certs, then --tls-ca/--tls-cert/--tls-key; docs/security.md), or on 127.0.0.1, or pass "
        "--insecure (env SOCNAV_ZENOH_INSECURE=1) on a network you trust")


def _config_json(config: zenoh.Config, key: str) -> object:
    try:
        return json.loads(config.get_json(key))
    except Exception:  # noqa: BLE001 - an absent key reads as nothing
        return None


def _config_mode(config: zenoh.Config) -> str:
    mode = _config_json(config, "mode")
    return mode if isinstance(mode, str) else "peer"


def _listeners(config: zenoh.Config, mode: str) -> list[str]:
    endpoints = _config_json(config, "listen/endpoints")
    if isinstance(endpoints, dict):
        endpoints = endpoints.get(mode, [])
    return [str(e) for e in endpoints] if isinstance(endpoints, list) else []


def _configured_listeners(config: zenoh.Config) -> list[str]:
    """The listen endpoints a config file gave for its mode (a list, or one list per mode); Zenoh's
    own defaults (every interface) read as none given."""
    mode = _config_mode(config)
    given = _listeners(config, mode)
    return [] if given == _listeners(zenoh.Config(), mode) else given


_RUST_LOCATION = re.compile(r"\s+at \S+\.rs:\d+\.?")


def zenoh_reason(exc: Exception) -> str:
    """Zenoh's error text in one line, without what only its developers read (the Rust source
    locations, the JSON5 parser's wrapper)."""
    text = str(exc)
    wrapped = re.search(r'msg: "(.*?)", location', text)
    if wrapped:
        text = wrapped.group(1)
    return " ".join(_RUST_LOCATION.sub("", text).split())


def writable_keys(acl: dict) -> dict[str, list[zenoh.KeyExpr]]:
    """Per certificate name, the key expressions the ACL lets it ``put`` (ingress, allow)."""
    rules = {rule.get("id"): rule for rule in acl.get("rules", [])}
    subjects = {subject.get("id"): subject for subject in acl.get("subjects", [])}
    allowed: dict[str, list[zenoh.KeyExpr]] = {}
    for policy in acl.get("policies", []):
        exprs = [zenoh.KeyExpr(expr) for rule_id in policy.get("rules", [])
                 for rule in [rules.get(rule_id, {})]
                 if rule.get("permission") == "allow" and "put" in rule.get("messages", [])
                 and "ingress" in rule.get("flows", [])
                 for expr in rule.get("key_exprs", [])]
        for subject_id in policy.get("subjects", []):
            for name in subjects.get(subject_id, {}).get("cert_common_names", []):
                allowed.setdefault(name, []).extend(exprs)
    return allowed


def acl_written_keys(acl: dict) -> list[str]:
    """Every key expression some identity of the ACL may ``put`` on, in file order: what a recorder
    under it subscribes to (a subscriber on ``socnav/**`` is forwarded to no publisher whose rules
    do not hold all of it, so keys nobody else reads exactly would never reach it)."""
    return list(dict.fromkeys(str(expr) for exprs in writable_keys(acl).values() for expr in exprs))


def _env_list(name: str) -> list[str]:
    return [part.strip() for part in os.environ.get(name, "").split(",") if part.strip()]


def add_zenoh_arguments(parser: argparse.ArgumentParser, timing_aliases: tuple[str, ...] = ()) -> None:
    """Add the shared Zenoh flags to a CLI parser.

    ``timing_aliases`` (for the services with a ``--timing`` flag) lets ``--mode realtime`` or
    ``--mode lockstep`` stand for ``--timing``; :func:`resolve_timing_alias` moves them there.
    """
    group = parser.add_argument_group("zenoh")
    alias_help = (f"; {'/'.join(timing_aliases)} are accepted as aliases of --timing"
                  if timing_aliases else "")
    group.add_argument("--mode", "-m", choices=(*MODES, *timing_aliases), default=None,
                       help="Zenoh session mode (env SOCNAV_ZENOH_MODE; default: the config file's, "
                            f"else peer){alias_help}")
    group.add_argument("--connect", "-e", action="append", default=None, metavar="ENDPOINT",
                       help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; env SOCNAV_ZENOH_CONNECT)")
    group.add_argument("--listen", "-l", action="append", default=None, metavar="ENDPOINT",
                       help="endpoint to listen on (repeatable; env SOCNAV_ZENOH_LISTEN)")
    group.add_argument("--config", "-c", default=None, metavar="FILE",
                       help="Zenoh JSON5 config file (env SOCNAV_ZENOH_CONFIG)")
    group.add_argument("--no-multicast", action="store_true", default=None,
                       help="disable multicast scouting (env SOCNAV_ZENOH_NO_MULTICAST=1)")
    group.add_argument("--tls-ca", default=None, metavar="FILE",
                       help="CA certificate for tls/ endpoints (env SOCNAV_ZENOH_TLS_CA)")
    group.add_argument("--tls-cert", default=None, metavar="FILE",
                       help="this node's certificate, for mutual TLS (env SOCNAV_ZENOH_TLS_CERT)")
    group.add_argument("--tls-key", default=None, metavar="FILE",
                       help="the certificate's private key (env SOCNAV_ZENOH_TLS_KEY)")
    group.add_argument("--insecure", action="store_true", default=None,
                       help="allow a plain (not tls/) listener on an address beyond loopback, which admits anyone "
                            "who reaches this host (env SOCNAV_ZENOH_INSECURE=1)")


def resolve_timing_alias(args: argparse.Namespace) -> None:
    """Move a ``--mode realtime|lockstep`` alias into ``args.timing`` (the session mode stays default)."""
    if args.mode is not None and args.mode not in MODES:
        args.timing = args.mode
        args.mode = None


def options_from_args(args: argparse.Namespace) -> ZenohOptions:
    """Merge flags over environment variables into :class:`ZenohOptions`."""
    mode = args.mode or os.environ.get("SOCNAV_ZENOH_MODE") or None
    if mode is not None and mode not in MODES:
        raise ConfigError(f"SOCNAV_ZENOH_MODE: {mode!r} is not one of {', '.join(MODES)}")
    no_multicast = args.no_multicast
    if no_multicast is None:
        no_multicast = env_flag("SOCNAV_ZENOH_NO_MULTICAST")
    return ZenohOptions(
        mode=mode,
        connect=args.connect if args.connect else _env_list("SOCNAV_ZENOH_CONNECT"),
        listen=args.listen if args.listen else _env_list("SOCNAV_ZENOH_LISTEN"),
        config_file=args.config or os.environ.get("SOCNAV_ZENOH_CONFIG") or None,
        multicast=not no_multicast,
        tls_ca=getattr(args, "tls_ca", None) or os.environ.get("SOCNAV_ZENOH_TLS_CA") or None,
        tls_cert=getattr(args, "tls_cert", None) or os.environ.get("SOCNAV_ZENOH_TLS_CERT") or None,
        tls_key=getattr(args, "tls_key", None) or os.environ.get("SOCNAV_ZENOH_TLS_KEY") or None,
        insecure=bool(getattr(args, "insecure", None)) or env_flag("SOCNAV_ZENOH_INSECURE"),
        tls_wait=_env_seconds("SOCNAV_ZENOH_TLS_WAIT"),
    )


def _env_seconds(name: str) -> float:
    """Environment variable ``name`` as seconds >= 0 (unset: 0); ConfigError naming it otherwise."""
    text = os.environ.get(name, "").strip()
    if not text:
        return 0.0
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise ConfigError(f"{name}: expected seconds >= 0, got {text!r}")
    return value


def env_flag(name: str) -> bool:
    """Whether environment variable ``name`` is set to 1, true or yes."""
    return os.environ.get(name, "").lower() in ("1", "true", "yes")


def open_session(options: ZenohOptions) -> zenoh.Session:
    """Open a Zenoh session; a bad option raises ConfigError naming the flag, a router or peer that
    does not answer (not up yet, or refusing the certificate) UnavailableError."""
    config = options.to_config()
    try:
        return zenoh.open(config)
    except Exception as exc:  # noqa: BLE001 - zenoh raises ZError with a message
        raise UnavailableError(f"cannot open Zenoh session: {zenoh_reason(exc)}") from None


class RateLimitedLog:
    """Logs the first few events, then one in every `every`."""

    def __init__(self, first: int = 5, every: int = 1000):
        self.first, self.every = first, every

    def should_log(self, count: int) -> bool:
        return count <= self.first or count % self.every == 0


@dataclass
class SubscriberStats:
    """A subscription's counters; ``rejected`` counts the dropped payloads by ``DecodeError.kind``."""

    received: int = 0
    decoded: int = 0
    dropped: int = 0
    handler_errors: int = 0
    last_error: str = ""
    rejected: dict[str, int] = field(default_factory=dict)


class TypedPublisher(Generic[M]):
    """Publishes one message type on one key; numbers messages with :meth:`next_seq`."""

    def __init__(self, session: zenoh.Session, key: str, message_type: type[M], qos: QoS):
        self.key = key
        self.message_type = message_type
        self._seq = 0
        self._publisher = session.declare_publisher(
            key,
            encoding=zenoh.Encoding(MSGPACK_ENCODING),
            congestion_control=qos.congestion,
            priority=qos.priority,
            express=qos.express,
        )

    def next_seq(self) -> int:
        """The sequence number the next message should carry."""
        return self._seq

    def has_subscribers(self) -> bool:
        """Whether any subscriber matching this key is known (Zenoh matching status)."""
        return bool(self._publisher.matching_status.matching)

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Block until a matching subscriber is known, or timeout; returns whether one is."""
        deadline = time.monotonic() + timeout
        while not self.has_subscribers():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def put(self, message: M) -> None:
        if not isinstance(message, self.message_type):
            raise TypeError(f"{self.key} carries {self.message_type.__name__}, not {type(message).__name__}")
        self._publisher.put(message.to_msgpack())
        self._seq = message.seq + 1

    def undeclare(self) -> None:
        self._publisher.undeclare()


class TypedSubscriber(Generic[M]):
    """Decodes samples on a key expression into one message type and hands them to a callback.

    The callback gets ``(key, message)``. It runs on a Zenoh thread; keep it short.
    """

    def __init__(self, session: zenoh.Session, key_expr: str, message_type: type[M],
                 callback: Callable[[str, M], None]):
        self.key_expr = key_expr
        self.message_type = message_type
        self.stats = SubscriberStats()
        self._callback = callback
        self._lock = threading.Lock()
        self._limiter = RateLimitedLog()
        self._subscriber = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            self.stats.received += 1
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            payload = sample.payload
            check_size(self.message_type.__name__, len(payload))  # before copying or parsing it
            message = self.message_type.from_msgpack(payload.to_bytes())
        except DecodeError as exc:
            with self._lock:
                self.stats.dropped += 1
                self.stats.last_error = str(exc)
                self.stats.rejected[exc.kind] = self.stats.rejected.get(exc.kind, 0) + 1
                count = self.stats.dropped
            if self._limiter.should_log(count):
                log.warning("dropped bad message on %s (%d so far): %s", key, count, exc)
            return
        with self._lock:
            self.stats.decoded += 1
        try:
            self._callback(key, message)
        except Exception:  # noqa: BLE001 - never let a handler kill the Zenoh thread silently
            with self._lock:
                self.stats.handler_errors += 1
                count = self.stats.handler_errors
            if self._limiter.should_log(count):
                log.exception("handler for %s failed (%d so far)", key, count)

    def undeclare(self) -> None:
        self._subscriber.undeclare()


class Latest(Generic[M]):
    """Keeps the newest valid message on a key and when it arrived (monotonic clock)."""

    def __init__(self, bus: "Bus", key_expr: str, message_type: type[M]):
        self._lock = threading.Lock()
        self._message: M | None = None
        self._received_at = float("-inf")
        self._event = threading.Event()
        self.subscriber = bus.subscribe(key_expr, message_type, self._store)

    def _store(self, key: str, message: M) -> None:
        with self._lock:
            self._message = message
            self._received_at = time.monotonic()
        self._event.set()

    def get(self) -> tuple[M | None, float]:
        """The newest message (or None) and its age in seconds (inf if none)."""
        with self._lock:
            return self._message, time.monotonic() - self._received_at

    def wait(self, timeout: float) -> M | None:
        """Block until a message has arrived (or timeout); returns the newest."""
        self._event.wait(timeout)
        return self.get()[0]


class Bus:
    """A Zenoh session with typed helpers. Use as a context manager; closing undeclares all."""

    def __init__(self, session: zenoh.Session):
        self.session = session
        self._declared: list[object] = []

    @classmethod
    def open(cls, options: ZenohOptions) -> "Bus":
        return cls(open_session(options))

    @classmethod
    def open_router(cls, options: ZenohOptions) -> "Bus":
        """A session in router mode with its admin space readable, so :meth:`endpoints` can say
        which ports it bound (``tcp/127.0.0.1:0`` lets the OS pick one: no free-port race)."""
        if options.mode not in (None, "router"):
            raise ConfigError(f"--mode: a router runs in router mode, not {options.mode!r}")
        if not options.listen:
            raise ConfigError("--listen: a router needs an endpoint to listen on, e.g. tcp/127.0.0.1:7447")
        plain = [e for e in options.listen if not e.startswith("tls/")]
        if options.tls_cert and plain:
            raise ConfigError(f"--listen: {plain[0]}: a router with a certificate listens on tls/ only "
                              "(a plain endpoint would admit clients without one)")
        config = replace(options, mode="router").to_config()
        _insert(config, "adminspace", {"enabled": True, "permissions": {"read": True, "write": False}},
                "adminspace")
        try:
            return cls(zenoh.open(config))
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError with a message
            raise ConfigError(f"--listen: cannot open a router on {', '.join(options.listen)}: "
                              f"{zenoh_reason(exc)}") from None

    def endpoints(self) -> list[str]:
        """The locators this router session listens on, read from its own admin space."""
        zid = str(self.session.info.zid())
        for reply in self.session.get(f"@/{zid}/router", timeout=10.0):
            if reply.ok is None:
                continue
            try:
                return list(json.loads(reply.ok.payload.to_string()).get("locators", []))
            except (ValueError, UnicodeDecodeError, AttributeError):
                continue
        return []

    def publisher(self, key: str, message_type: type[M], qos: QoS = STREAM) -> TypedPublisher[M]:
        publisher = TypedPublisher(self.session, key, message_type, qos)
        self._declared.append(publisher)
        return publisher

    def subscribe(self, key_expr: str, message_type: type[M],
                  callback: Callable[[str, M], None]) -> TypedSubscriber[M]:
        subscriber = TypedSubscriber(self.session, key_expr, message_type, callback)
        self._declared.append(subscriber)
        return subscriber

    def subscribers(self) -> list[TypedSubscriber]:
        """The typed subscribers declared so far (their stats feed the status key, shared.status)."""
        return [item for item in self._declared if isinstance(item, TypedSubscriber)]

    def latest(self, key_expr: str, message_type: type[M]) -> Latest[M]:
        return Latest(self, key_expr, message_type)

    def liveliness_token(self, key: str) -> zenoh.LivelinessToken:
        """Declare a liveliness token; it disappears (DELETE) when this process dies."""
        token = self.session.liveliness().declare_token(key)
        self._declared.append(token)
        return token

    def watch_liveliness(self, key_expr: str,
                         on_change: Callable[[str, bool], None]) -> zenoh.Subscriber:
        """Call ``on_change(key, alive)`` for tokens present now and for every appear/vanish."""

        def handler(sample: zenoh.Sample) -> None:
            try:
                on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:  # noqa: BLE001
                log.exception("liveliness handler for %s failed", key_expr)

        subscriber = self.session.liveliness().declare_subscriber(key_expr, handler, history=True)
        self._declared.append(subscriber)
        return subscriber

    def close(self) -> None:
        for item in reversed(self._declared):
            try:
                item.undeclare()
            except Exception:  # noqa: BLE001 - best effort on shutdown
                pass
        self._declared.clear()
        if not self.session.is_closed():
            self.session.close()

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
