"""``socnav stack {check,graph,compose,acl} FILE``: the stack files of ``deploy/stacks/``.

- ``check``: validates the file (errors name the file and field) and prints each node's command
  with the given ``--param NAME=VALUE`` (placeholders left as ``{NAME}`` where unset; ``planner``
  a navigator, resolved as ``socnav launch`` resolves it).
- ``graph``: the dataflow as a Mermaid flowchart: nodes, the keys they write and read.
- ``compose``: the docker compose file of the stack (the committed ``docker-compose.yml`` is
  this output for ``deploy/stacks/episode.yaml``, checked by a test). Secure unless asked
  otherwise: the stack's ``certs`` parameter is ``/certs``, the volume ``${SOCNAV_CERTS:-socnav-certs}``
  (a named volume, or a directory made by ``socnav certs make``); the router makes the missing
  certificates there on its first start (``socnav router --make-certs``), listens on ``tls/`` and
  enforces the ACL; every other container mounts it read-only, waits for its own certificate and
  connects with it; the health checks run as ``monitor``. ``--open``: the open profile (the
  committed ``docker-compose.open.yml``): plain ``tcp/``, no ACL, the router's port published on
  127.0.0.1 only (it listens on every address of its container's network, hence ``--insecure``).
- ``acl``: the secure profile's access control from the nodes' reads and writes
  (``services.stack.acl``; the committed ``deploy/secure/acl.yaml`` is this output for
  ``deploy/stacks/episode.yaml``, checked by a test). It admits every node that can run: a
  ``when`` node unless ``--param NAME=`` leaves its parameter unset.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import textwrap

import yaml

from services.stack import acl
from services.stack.params import resolve_planners
from services.tools.launch_cmd import parse_params
from shared import stack as stacks
from shared.cli import command_parser, name_value_pairs


class _Dumper(yaml.SafeDumper):
    """Writes every mapping out in full (no ``&id001`` anchors), so the file reads plainly."""

    def ignore_aliases(self, data) -> bool:
        return True


IMAGE = "socnav:latest"
CERTS_MOUNT = "/certs"
CERTS_VOLUME_NAME = "socnav-certs"
CERTS_SOURCE = f"${{SOCNAV_CERTS:-{CERTS_VOLUME_NAME}}}"
CERTS_VOLUME = f"{CERTS_SOURCE}:{CERTS_MOUNT}:ro"
ROUTER_CERTS_VOLUME = f"{CERTS_SOURCE}:{CERTS_MOUNT}"
"""The router's mount is writable: it makes the certificates that are missing."""
CERTS_WAIT = "120"
"""Seconds a client container waits for its certificate files (the router makes them first)."""
LOOPBACK_HOST = "127.0.0.1"
MONITOR_TLS = {"SOCNAV_ZENOH_TLS_CA": f"{CERTS_MOUNT}/ca.pem", "SOCNAV_ZENOH_TLS_CERT": f"{CERTS_MOUNT}/monitor.pem",
               "SOCNAV_ZENOH_TLS_KEY": f"{CERTS_MOUNT}/monitor.key"}
"""What the health checks (``socnav bus``) connect as in the secure profile; a node's own
``--tls-*`` flags win over these variables."""
BUILD = {"context": ".", "dockerfile": "deploy/Dockerfile"}


def mermaid(stack: stacks.Stack) -> str:
    """The dataflow: each node a box, each key a rounded box inside the router (every message goes
    through it), write and read arrows; a node that reads ``**`` (the recorder) gets a dotted arrow
    from every key written."""
    node_id = {name: f"n_{name.replace('-', '_')}" for name in stack.nodes}
    written = list(dict.fromkeys(k for node in stack.nodes.values() for k in node.writes))
    read = [k for node in stack.nodes.values() for k in node.reads if k != "**"]
    key_names = list(dict.fromkeys([*written, *read]))
    key_id = {k: "k_" + k.replace("/", "_") for k in key_names}
    lines = ["flowchart LR"]
    router = stack.zenoh.router
    for name, node in stack.nodes.items():
        if name == router:
            continue
        notes = [note for note, on in (("lockstep", node.lockstep), (f"when {node.when}", node.when)) if on]
        label = name + (f"<br/><small>{', '.join(notes)}</small>" if notes else "")
        lines.append(f'  {node_id[name]}["{label}"]')
    lines.append(f'  subgraph {node_id[router]}["{router} (Zenoh)"]')
    for k in key_names:
        lines.append(f'    {key_id[k]}(["{stacks.KEYS[k]}"])')
    lines.append("  end")
    for name, node in stack.nodes.items():
        for k in node.writes:
            lines.append(f"  {node_id[name]} --> {key_id[k]}")
    for name, node in stack.nodes.items():
        for k in node.reads:
            if k == "**":
                lines += [f"  {key_id[w]} -.-> {node_id[name]}" for w in written]
            else:
                lines.append(f"  {key_id[k]} --> {node_id[name]}")
    return "\n".join(lines) + "\n"


HEALTH = {"interval": "10s", "timeout": "5s", "start_period": "30s", "retries": 3}
"""How often compose runs a service's health check (podman without systemd runs one only when
asked: ``podman healthcheck run CONTAINER``)."""

_VARIABLE = re.compile(r"\$\{([A-Z][A-Z0-9_]*)(?::?-([^}]*))?\}")


def _healthcheck(stack: stacks.Stack, name: str, listen: str) -> dict | None:
    """From liveliness: a lockstep node holds the token ``socnav/alive/<name>`` (the sim waits for
    it); the router is healthy when a session reaches it; the clock node when its clock ticks."""
    if name == stack.zenoh.router:
        protocol, _, address = listen.partition("/")
        test = ["CMD", "socnav", "bus", "alive", "--check", "--mode", "client", "--connect",
                f"{protocol}/127.0.0.1:{address.rsplit(':', 1)[-1]}", "--no-multicast"]
    elif stack.nodes[name].lockstep:
        test = ["CMD", "socnav", "bus", "alive", "--check", name]
    elif name == stack.clock:
        test = ["CMD", "socnav", "bus", "echo", stacks.KEYS["clock"], "--count", "1"]
    else:
        return None
    return {"test": test, **HEALTH}


def _secure(stack: stacks.Stack, params: dict) -> dict:
    """Compose parameters of the secure profile: ``certs`` at the mount, the router's endpoints on tls/."""
    if "certs" not in stack.params:
        raise stacks.StackError(f"{stack.source}: params.certs: the stack has no secure profile (no certs parameter)")
    secure = {**params, "certs": CERTS_MOUNT}
    for name in ("listen", "connect"):
        value = str(params.get(name) or "")
        if not value.startswith(("tcp/", "tls/")):
            raise stacks.StackError(f"{stack.source}: compose.params.{name}: {value!r} is not a tcp/ or tls/ endpoint")
        secure[name] = "tls/" + value.split("/", 1)[1]
    return secure


def _on_loopback(ports: list[str]) -> list[str]:
    """Each ``HOST_PORT:CONTAINER_PORT`` published on the host's loopback only."""
    return [port if _VARIABLE.sub("", port).count(":") >= 2 else f"{LOOPBACK_HOST}:{port}" for port in ports]


def compose(stack: stacks.Stack, file_name: str, secure: bool = True) -> str:
    """The docker compose file: one service per node (and per variant), the router published, the
    others its clients; one image, built by the router's service and named by the others. ``secure``
    (the default): mutual TLS with the certificates of the ``socnav-certs`` volume (made by the router
    where missing), the router's ACL; else the open profile, published on loopback only."""
    spec = stack.compose
    if spec is None:
        raise stacks.StackError(f"{stack.source}: compose: the stack has no compose section")
    given = _secure(stack, dict(spec.params)) if secure else dict(spec.params)
    params = stack.resolve(given)
    optional = tuple(spec.profiles)
    router = stack.zenoh.router
    client_env = {"SOCNAV_ZENOH_MODE": "client", "SOCNAV_ZENOH_CONNECT": str(params["connect"])}
    if not stack.zenoh.multicast:
        client_env["SOCNAV_ZENOH_NO_MULTICAST"] = "1"
    client_env.update(spec.environment)
    if secure:
        client_env.update(MONITOR_TLS)
        client_env["SOCNAV_ZENOH_TLS_WAIT"] = CERTS_WAIT
    instances = [(name, name, params) for name in stack.nodes
                 if name in stack.active(params) or name in optional]
    for name, variant in spec.variants.items():
        instances.append((name, variant.node, stack.resolve({**given, **variant.params})))
    services = {}
    for name, node_name, values in instances:
        node = stack.nodes[node_name]
        service: dict = {"image": IMAGE}
        if node_name == router:
            service = {"build": BUILD, **service}
        service["init"] = True
        service["restart"] = spec.restart.get(node_name, node.restart)
        if node_name == router:
            command = stack.argv(node_name, values, leave_out=optional)
            service["command"] = [*command, "--make-certs", CERTS_MOUNT] if secure else [*command, "--insecure"]
            if node_name in spec.ports:
                ports = list(spec.ports[node_name])
                service["ports"] = ports if secure else _on_loopback(ports)
            if secure:
                service["environment"] = dict(MONITOR_TLS)
                service["volumes"] = [ROUTER_CERTS_VOLUME]
        else:
            service["depends_on"] = [router]
            service["environment"] = client_env
            service["volumes"] = list(spec.volumes) + ([CERTS_VOLUME] if secure else [])
            service["command"] = stack.argv(node_name, values, zenoh=False, leave_out=optional)
            if node_name == stack.clock:  # compose starts the containers one at a time (and, secure, each
                service["command"] += ["--start-timeout", CERTS_WAIT]  # may wait that long for its certificate)
        health = _healthcheck(stack, node_name, str(params["listen"]))
        if health:
            service["healthcheck"] = health
        if name in spec.variants:
            service["profiles"] = [spec.variants[name].profile]
        elif name in spec.profiles:
            service["profiles"] = [spec.profiles[name]]
        services[name] = service
    document: dict = {"services": services}
    if secure:
        document["volumes"] = {CERTS_VOLUME_NAME: {}}
    body = yaml.dump(document, Dumper=_Dumper, sort_keys=False, default_flow_style=None, width=100)
    variables = dict.fromkeys(f"{m.group(1)} (default {m.group(2) or 'unset'})"
                              for m in _VARIABLE.finditer(body))
    profiles = "".join(f"# `docker compose --profile {p} up` also starts {n}.\n" for n, p in spec.profiles.items())
    profiles += "".join(f"# `--profile {v.profile}` adds {n}, another {v.node}; with `--scale {v.node}=0` instead of it.\n"
                        for n, v in spec.variants.items())
    header = (f"# Generated by `socnav stack compose {file_name}{'' if secure else ' --open'}`: edit that file, "
              "not this one.\n"
              f"# {stack.summary}.\n"
              + ("# Secure (deploy/secure/): mutual TLS to the router, which enforces deploy/secure/acl.yaml. The\n"
                 "# certificates live in SOCNAV_CERTS (default: the named volume socnav-certs), where the router\n"
                 "# makes the missing ones on its first start; every other service mounts it read-only and waits\n"
                 "# for its own (a directory of `socnav certs make --out certs`: keys readable by uid 1000).\n"
                 "# The open profile, no TLS and on 127.0.0.1 only, is docker-compose.open.yml.\n" if secure else
                 "# Open profile: plain tcp/, no ACL, the router's port on the host's 127.0.0.1 only. Anyone who\n"
                 "# reaches that port can drive the robot; docker-compose.yml is the secure stack.\n")
              + "# Every service is a Zenoh client of the router; any planner can be swapped by replacing\n"
              "# its service (same keys), or run on another host that connects to the router's port.\n"
              + profiles
              + "".join(f"# {line}\n" for line in textwrap.wrap("Environment: " + "; ".join(variables) + ".", 96)))
    return header + body


def check(stack: stacks.Stack, given: dict[str, str]) -> dict:
    """Each node's command with ``given`` (unset placeholders shown as ``{NAME}``; ``planner`` resolved
    as the launcher resolves it), and who takes part."""
    resolved, _ = resolve_planners(stack, given)
    given = {name: value for name, value in resolved.items() if value is not None}
    shown = {name: (f"{{{name}}}" if value is None else value) for name, value in stack.resolve(given).items()}
    shown.update(given)
    return {"stack": stack.name, "clock": stack.clock, "router": stack.zenoh.router,
            "participants": stack.participants(shown),
            "nodes": {name: {"argv": stack.argv(name, shown), "lockstep": node.lockstep, "restart": node.restart,
                             "when": node.when, "reads": node.reads, "writes": node.writes}
                      for name, node in stack.nodes.items()}}


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("action", choices=("check", "graph", "compose", "acl"))
    parser.add_argument("file", metavar="FILE", help="a stack file, e.g. deploy/stacks/episode.yaml")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="a parameter for check and acl (repeatable; acl: NAME= leaves a when node out)")
    parser.add_argument("--open", action="store_true",
                        help="compose: the open profile (no TLS or ACL; the port published on 127.0.0.1 only) "
                             "instead of the secure default")
    return parser


def run(args: argparse.Namespace) -> int:
    stack = stacks.load(args.file)
    if args.action == "graph":
        sys.stdout.write(mermaid(stack))
    elif args.action == "compose":
        sys.stdout.write(compose(stack, args.file, secure=not args.open))
    elif args.action == "acl":
        sys.stdout.write(acl.render(stack, args.file, parse_params(stack, args.param)))
    else:
        sys.stdout.write(json.dumps(check(stack, name_value_pairs(args.param, "--param")), indent=1) + "\n")
    return 0
