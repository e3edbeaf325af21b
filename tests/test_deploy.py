"""docker-compose.yml and the Dockerfile (no Docker engine here): every service's command is a
valid socnav invocation, its files exist in the image, and the Zenoh settings come from env vars
(the router's from its flags)."""

from __future__ import annotations

import importlib
from pathlib import Path

import yaml

from services.cli import COMMANDS
from shared.bus import options_from_args

REPO = Path(__file__).resolve().parents[1]


def _compose() -> dict:
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


def _parse(command: list[str]):
    name, *args = command
    module = importlib.import_module(COMMANDS[name][0])
    return module.build_parser(f"socnav {name}").parse_args(args)


def test_every_compose_service_command_parses_with_the_real_cli(monkeypatch):
    compose = _compose()
    services = {name: spec for name, spec in compose["services"].items() if name != "router"}
    assert {"sim", "pedestrians", "local-planner", "global-planner", "recorder"} <= set(services)
    mounts = {}
    for spec in services.values():
        for volume in spec["volumes"]:
            host, container = volume.split(":")[:2]
            mounts[container] = REPO / host
    for name, spec in services.items():
        for key, value in spec["environment"].items():
            monkeypatch.setenv(key, value)
        parsed = _parse(spec["command"])
        assert spec["depends_on"] == ["router"], name
        options = options_from_args(parsed)
        assert options.mode == "client" and options.connect == ["tcp/router:7447"] and not options.multicast, name
        scenario = getattr(parsed, "scenario", None)
        if scenario:
            mount = next(m for m in mounts if scenario.startswith(m + "/"))
            assert (mounts[mount] / scenario[len(mount) + 1:]).is_file(), scenario


def test_the_router_is_socnav_router_on_the_published_port(monkeypatch):
    for name in ("SOCNAV_ZENOH_MODE", "SOCNAV_ZENOH_CONNECT", "SOCNAV_ZENOH_LISTEN", "SOCNAV_ZENOH_NO_MULTICAST"):
        monkeypatch.delenv(name, raising=False)
    router = _compose()["services"]["router"]
    assert router["command"][0] == "router" and "environment" not in router
    options = options_from_args(_parse(router["command"]))
    assert options.listen == ["tcp/0.0.0.0:7447"] and not options.multicast
    assert router["ports"] == ["7447:7447"]


def test_the_image_holds_what_the_services_need():
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    for needed in ("torch==2.13.0", "COPY shared", "COPY services", "pip install .", 'ENTRYPOINT ["socnav"]'):
        assert needed in dockerfile, needed
