"""The secure profile's ACL is generated from the stack's writes and reads: the committed
deploy/secure/acl.yaml is ``socnav stack acl deploy/stacks/episode.yaml``, and what an identity
may write or watch follows its node's entry in the stack file."""

from __future__ import annotations

import yaml

from helpers import REPO, socnav
from services.stack.acl import acl, render
from services.tools.router_cmd import may_write
from shared import stack as stacks
from shared.bus import writable_keys
from shared.keys import RobotKeys

EPISODE = REPO / "deploy" / "stacks" / "episode.yaml"
ACL = REPO / "deploy" / "secure" / "acl.yaml"
REGENERATE = "regenerate: socnav stack acl deploy/stacks/episode.yaml > deploy/secure/acl.yaml"


def _episode(edit=None) -> stacks.Stack:
    data = yaml.safe_load(EPISODE.read_text())
    if edit is not None:
        edit(data["nodes"])
    return stacks.parse(data, "x.yaml")


def _watches(section: dict, identity: str) -> list[str]:
    return [expr for rule in section["rules"] if rule["id"] == f"{identity}-watches-liveliness"
            for expr in rule["key_exprs"]]


def test_the_committed_acl_is_the_generated_one():
    assert ACL.read_text() == render(stacks.load(EPISODE), "deploy/stacks/episode.yaml"), REGENERATE
    done = socnav("stack", "acl", "deploy/stacks/episode.yaml")
    assert done.returncode == 0 and done.stdout == ACL.read_text(), done.stderr


def test_an_identity_may_write_what_its_node_writes_and_nothing_else():
    robot = RobotKeys()
    writable = writable_keys(acl(_episode()))
    assert not may_write(writable, "pedestrians", robot.cmd_vel)

    def pedestrians_drive(nodes):
        nodes["pedestrians"]["writes"].append("cmd_vel")
    writable = writable_keys(acl(_episode(pedestrians_drive)))
    assert may_write(writable, "pedestrians", robot.cmd_vel) and may_write(writable, "pedestrians", RobotKeys("b").cmd_vel)
    assert not may_write(writable, "pedestrians", robot.notice("pedestrians"))


def test_a_reader_watches_the_token_of_the_writer_it_follows():
    """The local planner follows the path's writer (the global planner) and the clock's (the sim);
    reading no path, it may watch the sim's token alone."""
    section = acl(_episode())
    assert _watches(section, "local-planner") == ["socnav/alive/global-planner", "socnav/*/alive/global-planner",
                                                  "socnav/alive/sim", "socnav/*/alive/sim"]
    assert _watches(section, "sim") == ["socnav/alive/*", "socnav/*/alive/*"]
    assert _watches(section, "recorder") == []

    def no_path(nodes):
        nodes["local-planner"]["reads"].remove("path")
    assert _watches(acl(_episode(no_path)), "local-planner") == ["socnav/alive/sim", "socnav/*/alive/sim"]


def test_acl_params_leave_a_when_node_out_and_a_bad_one_exits_2():
    names = [s["id"] for s in yaml.safe_load(socnav("stack", "acl", str(EPISODE)).stdout)["subjects"]]
    assert names == ["sim", "pedestrians", "local-planner", "global-planner", "recorder", "monitor"]
    done = socnav("stack", "acl", str(EPISODE), "--param", "global_planner=", "--param", "recording=")
    assert done.returncode == 0, done.stderr
    assert [s["id"] for s in yaml.safe_load(done.stdout)["subjects"]] == ["sim", "pedestrians", "local-planner",
                                                                          "monitor"]
    bad = socnav("stack", "acl", str(EPISODE), "--param", "recordng=x")
    assert bad.returncode == 2 and "params.recordng: not a parameter" in bad.stderr and "Traceback" not in bad.stderr
