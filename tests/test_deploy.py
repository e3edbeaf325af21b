"""docker-compose.yml (secure) and docker-compose.open.yml, the Dockerfile and the engine script,
read without an engine (the compose test, tests/test_compose.py, brings the stack up for real):
every service's command is a valid socnav invocation once compose has filled in
``${VARIABLE:-default}``, its files exist, the Zenoh settings come from env vars (the router's from
its flags), and the health checks are valid socnav commands that answer from liveliness."""

from __future__ import annotations

import importlib
import os
import re
import subprocess
from pathlib import Path

import pytest
import yaml

from helpers import socnav, wait_alive
from services.cli import COMMANDS
from shared.bus import ZenohOptions, check_listener, options_from_args

REPO = Path(__file__).resolve().parents[1]
VARIABLE = re.compile(r"\$\{([A-Z][A-Z0-9_]*)(?::-([^}]*))?\}")


def interpolate(value, env: dict[str, str]):
    """What compose does to the file: ``${NAME:-default}`` from ``env`` (default when unset or
    empty), recursively."""
    if isinstance(value, str):
        return VARIABLE.sub(lambda m: env.get(m.group(1)) or (m.group(2) or ""), value)
    if isinstance(value, list):
        return [interpolate(item, env) for item in value]
    if isinstance(value, dict):
        return {key: interpolate(item, env) for key, item in value.items()}
    return value


FILES = ("docker-compose.yml", "docker-compose.open.yml")
"""The secure stack and the open profile."""


def _compose(env: dict[str, str] | None = None, file: str = "docker-compose.yml") -> dict:
    return interpolate(yaml.safe_load((REPO / file).read_text()), env or {})


def _parse(command: list[str]):
    name, *args = command
    module = importlib.import_module(COMMANDS[name][0])
    return module.build_parser(f"socnav {name}").parse_args(args)


def _clients(compose: dict) -> dict:
    return {name: spec for name, spec in compose["services"].items() if name != "router"}


def test_every_variable_has_a_default_and_the_header_lists_it():
    text = (REPO / "docker-compose.yml").read_text()
    header = "".join(line for line in text.splitlines(keepends=True) if line.startswith("#"))
    names = {m.group(1) for m in VARIABLE.finditer(text)}
    assert {"SOCNAV_SCENARIO", "SOCNAV_PLANNER", "SOCNAV_GLOBAL_PLANNER", "SOCNAV_RESTART",
            "SOCNAV_RECORDINGS", "SOCNAV_PORT"} <= names
    for match in VARIABLE.finditer(text.split("services:", 1)[1]):
        assert match.group(2) is not None, f"${{{match.group(1)}}} has no default"
        assert match.group(1) in " ".join(header.split()), match.group(1)


@pytest.mark.parametrize("file", FILES)
@pytest.mark.parametrize("env", [{}, {"SOCNAV_PLANNER": "dwa", "SOCNAV_GLOBAL_PLANNER": "straight",
                                      "SOCNAV_TIMING": "lockstep", "SOCNAV_ALT_PLANNER": "orca"}])
def test_every_compose_service_command_parses_with_the_real_cli(monkeypatch, env, file):
    secure = file == "docker-compose.yml"
    compose = _compose(env, file)
    services = _clients(compose)
    assert {"sim", "pedestrians", "local-planner", "global-planner", "recorder", "local-planner-alt"} <= set(services)
    mounts = {}
    for spec in services.values():
        for volume in spec["volumes"]:
            host, container = volume.split(":")[:2]
            mounts[container] = REPO / host
    for name, spec in services.items():
        for key, value in spec["environment"].items():
            monkeypatch.setenv(key, value)
        parsed = _parse(spec["command"])
        assert spec["depends_on"] == ["router"] and spec["image"] == "socnav:latest" and "build" not in spec, name
        assert spec["init"] is True and spec["restart"] in ("no", "on-failure"), name
        options = options_from_args(parsed)
        assert options.mode == "client" and options.connect == [f"{'tls' if secure else 'tcp'}/router:7447"] \
            and not options.multicast, name
        if secure:  # its own certificate from the volume, waited for (the router makes it on its first start)
            identity = name.removesuffix("-alt")
            assert (options.tls_ca, options.tls_cert, options.tls_key) == \
                ("/certs/ca.pem", f"/certs/{identity}.pem", f"/certs/{identity}.key"), name
            assert options.tls_wait > 0 and "socnav-certs:/certs:ro" in spec["volumes"], name
        else:
            assert options.tls_cert is None and not any("/certs" in v for v in spec["volumes"]), name
        assert options.config_file == "/opt/socnav/deploy/zenoh/client.json5", name
        if getattr(parsed, "timing", None):
            assert parsed.timing == env.get("SOCNAV_TIMING", "realtime"), name
        scenario = getattr(parsed, "scenario", None)
        if scenario:
            mount = next(m for m in mounts if scenario.startswith(m + "/"))
            assert (mounts[mount] / scenario[len(mount) + 1:]).is_file(), scenario
    assert _parse(services["local-planner"]["command"]).planner == env.get("SOCNAV_PLANNER", "sfm")
    assert _parse(services["local-planner-alt"]["command"]).planner == env.get("SOCNAV_ALT_PLANNER", "dwa")
    assert _parse(services["global-planner"]["command"]).planner == env.get("SOCNAV_GLOBAL_PLANNER", "cnp")


def test_one_episode_ends_the_stack_and_looping_is_asked_for():
    assert _compose()["services"]["sim"]["restart"] == "no"
    assert _compose({"SOCNAV_RESTART": "always"})["services"]["sim"]["restart"] == "always"
    profiles = {name: spec.get("profiles") for name, spec in _compose()["services"].items()}
    assert profiles["recorder"] == ["record"] and profiles["local-planner-alt"] == ["alt-planner"]
    assert [name for name, profile in profiles.items() if profile is None] == \
        ["router", "sim", "pedestrians", "local-planner", "global-planner"]


def test_the_router_is_socnav_router_on_the_published_port(monkeypatch):
    """Secure: tls/ with the ACL, its certificates made where missing, the port on every address (TLS
    guards it). Open: plain tcp/ (``--insecure`` inside its container), the port on loopback only."""
    for name in ("SOCNAV_ZENOH_MODE", "SOCNAV_ZENOH_CONNECT", "SOCNAV_ZENOH_LISTEN", "SOCNAV_ZENOH_NO_MULTICAST",
                 "SOCNAV_ZENOH_INSECURE"):
        monkeypatch.delenv(name, raising=False)
    for file, listen, ports in (("docker-compose.yml", "tls/0.0.0.0:7447", ["7447:7447"]),
                                ("docker-compose.open.yml", "tcp/0.0.0.0:7447", ["127.0.0.1:7447:7447"])):
        router = _compose(file=file)["services"]["router"]
        assert router["command"][0] == "router", file
        assert router["build"] == {"context": ".", "dockerfile": "deploy/Dockerfile"}  # the one service that builds
        parsed = _parse(router["command"])
        options = options_from_args(parsed)
        assert options.listen == [listen] and not options.multicast, file
        assert router["ports"] == ports, file
        if file == "docker-compose.yml":
            assert parsed.make_certs == "/certs" and parsed.acl == "deploy/secure/acl.yaml" and not options.insecure
            assert options.tls_cert == "/certs/router.pem" and router["volumes"] == ["socnav-certs:/certs"]
        else:
            assert options.insecure and options.tls_cert is None and "environment" not in router
        check_listener(listen, "--listen", options.insecure)  # secure: tls/; open: --insecure
    assert _compose({"SOCNAV_PORT": "17447"})["services"]["router"]["ports"] == ["17447:7447"]
    assert _compose({"SOCNAV_PORT": "17447"}, "docker-compose.open.yml")["services"]["router"]["ports"] == \
        ["127.0.0.1:17447:7447"]


@pytest.mark.parametrize("file", FILES)
def test_health_checks_come_from_liveliness_and_parse(monkeypatch, file):
    compose = _compose(file=file)
    protocol = "tls" if file == "docker-compose.yml" else "tcp"
    for name, spec in compose["services"].items():
        check = spec["healthcheck"]
        assert check["test"][0] == "CMD" and check["test"][1] == "socnav", name
        for key, value in spec.get("environment", {}).items():
            monkeypatch.setenv(key, value)
        parsed = _parse(check["test"][2:])
        assert parsed.action in ("alive", "echo"), name
        if name == "router":
            assert parsed.check == [] and parsed.connect == [f"{protocol}/127.0.0.1:7447"], parsed
        elif name == "sim":
            assert parsed.action == "echo" and parsed.key == "socnav/clock" and parsed.count == 1
        else:  # the token the node declares, the one the sim waits for
            assert parsed.check == [name.removesuffix("-alt")], (name, parsed.check)


def test_the_alive_check_answers_from_liveliness(zenoh_hub, processes):
    bus, endpoint = zenoh_hub
    flags = ["--mode", "client", "--connect", endpoint, "--no-multicast"]
    env = {key: "" for key in ("SOCNAV_ZENOH_MODE", "SOCNAV_ZENOH_CONNECT", "SOCNAV_ZENOH_CONFIG")}
    pong = processes.socnav("bus", "pong", *flags, env=env)
    wait_alive(bus, "pong")
    run = lambda *names: socnav("bus", "alive", "--check", *names, *flags, timeout=60, env=env)
    healthy, missing, reached = run("pong"), run("pong", "nobody"), run()
    assert healthy.returncode == 0 and '"alive": ["pong"]' in healthy.stdout, healthy
    assert missing.returncode == 1 and '"missing": ["nobody"]' in missing.stdout, missing
    assert reached.returncode == 0, reached
    processes.kill(pong)
    unreachable = socnav("bus", "alive", "--check", "--mode", "client", "--connect", "tcp/127.0.0.1:9",
                         "--no-multicast", timeout=60, env=env)
    assert unreachable.returncode == 1 and "cannot open Zenoh session" in unreachable.stderr, unreachable


def test_the_client_config_loads_and_keeps_trying_to_connect():
    path = REPO / "deploy" / "zenoh" / "client.json5"
    config = ZenohOptions(mode="client", connect=["tcp/router:7447"], multicast=False,
                          config_file=str(path)).to_config()
    assert '"client":60000' in config.get_json("connect/timeout_ms").replace(" ", "")


def test_the_image_holds_what_the_services_need():
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    for needed in ("ARG BASE=docker.io/library/python:3.11-slim", "ARG TORCH_SPEC=torch==2.13.0",
                   'ARG TORCH_SOURCE="--index-url https://download.pytorch.org/whl/cpu"',
                   "COPY shared", "COPY services", "pyrvo2-danieldugas==0.0.2", "USER socnav",
                   'ENTRYPOINT ["socnav"]', "COPY deploy ./deploy"):
        assert needed in dockerfile, needed
    final = dockerfile.rsplit("\nFROM ", 1)[1]  # the image's own stage: no compilers, no source tree
    assert "g++" not in final and "COPY services" not in final and "pip install --no-deps" in final
    warm = final[final.index("USER socnav"):]
    assert "services.pedestrians.kernel" in warm and "/opt/venv/" in warm  # the installed package's kernels


def test_the_engine_script_is_valid_bash_and_says_why_without_an_engine():
    script = REPO / "deploy" / "container-engine.sh"
    assert subprocess.run(["bash", "-n", str(script)]).returncode == 0
    done = subprocess.run(["bash", str(script), "env"], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, SOCNAV_ENGINE="none"))
    assert done.returncode == 1 and "no usable engine" in done.stderr, done
