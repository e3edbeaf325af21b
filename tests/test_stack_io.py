"""Each node's I/O is declared once: every stack file's ``reads`` and ``writes`` for a node are what
its service declares and subscribes to (over a real Zenoh session), and the sim's per-tick answers
come from the lockstep nodes' writes, not from service names."""

from __future__ import annotations

import shlex
import threading

import pytest
import yaml

from helpers import REPO, hub
from services.global_planner.core import Replanner, StraightPlanner
from services.global_planner.node import GlobalPlannerNode
from services.local_planner.node import LocalPlannerNode
from services.local_planner.registry import make
from services.pedestrians.node import PedestriansNode
from services.recorder.node import RecorderNode
from services.sim import node as sim_node
from services.sim.node import SimNode
from services.tools import bus_cmd
from shared import keys
from shared import stack as stacks
from shared.scenarios import generate
from shared.topics import TOPICS

STACKS = REPO / "deploy" / "stacks"
DECLARED = {"sim": SimNode, "pedestrians": PedestriansNode, "local-planner": LocalPlannerNode,
            "global-planner": GlobalPlannerNode, "recorder": RecorderNode}
"""The service behind each ``socnav`` subcommand a stack node runs."""


def declared(command: list[str]) -> tuple[set[str], set[str]]:
    """What a node's command reads and writes by its services' own declarations; a composed
    process is the union of its services."""
    name = command[0]
    if name == "router":
        return set(), set()
    if command[:2] == ["bus", "pong"]:
        return set(bus_cmd.PONG_READS), set(bus_cmd.PONG_WRITES)
    if name == "compose":
        parts = [declared(shlex.split(command[i + 1])) for i, arg in enumerate(command) if arg == "--service"]
        return {t for reads, _ in parts for t in reads}, {t for _, writes in parts for t in writes}
    if name not in DECLARED:
        raise AssertionError(f"no declaration known for {name!r}: add its node class to DECLARED")
    return set(DECLARED[name].reads), set(DECLARED[name].writes)


def mismatches(stack: stacks.Stack) -> list[str]:
    """Every node whose stack reads or writes differ from its services' declaration."""
    found = []
    for name, node in stack.nodes.items():
        reads, writes = declared(node.command)
        if set(node.reads) != reads or set(node.writes) != writes:
            found.append(f"{stack.source}: nodes.{name}: reads {sorted(node.reads)} writes {sorted(node.writes)}, "
                         f"its service declares reads {sorted(reads)} writes {sorted(writes)}")
    return found


@pytest.mark.parametrize("path", sorted(STACKS.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_stack_files_reads_and_writes_are_its_services_declarations(path):
    assert mismatches(stacks.load(path)) == []


def test_a_stack_that_leaves_out_an_input_is_caught():
    data = yaml.safe_load((STACKS / "episode.yaml").read_text())
    data["nodes"]["local-planner"]["reads"].remove("path")
    data["nodes"]["sim"]["writes"].append("path")
    found = mismatches(stacks.parse(data, "x.yaml"))
    assert [line.split(":")[1].strip() for line in found] == ["nodes.sim", "nodes.local-planner"]


def test_each_participant_subscribes_to_its_declared_reads_at_its_robots_keys():
    """Built on a real session for robot ``alpha`` (whose world keys are namespaced): the subscribers
    are the declared topics' keys and message types, one each."""
    robot = keys.RobotKeys("alpha")
    scenario = generate("crowd", 1, 3)[0]
    stop = threading.Event()
    builders = {
        "sim": lambda bus: SimNode(bus, scenario, dt=0.05, timing="lockstep", participants=[], robot=robot.robot,
                                   stop=stop),
        "pedestrians": lambda bus: PedestriansNode(bus, scenario, robot.robot, "lockstep", 0.05, stop),
        "local-planner": lambda bus: LocalPlannerNode(bus, make("sfm"), robot.robot, "lockstep", 0.05, stop),
        "global-planner": lambda bus: GlobalPlannerNode(bus, Replanner(StraightPlanner(11)), robot.robot,
                                                        "lockstep", 0.05, stop),
    }
    for name, build in builders.items():
        with hub() as (bus, _endpoint):
            node = build(bus)
            got = sorted((s.key_expr, s.message_type.__name__) for s in bus.subscribers())
            want = sorted((TOPICS[t].key(robot, name), TOPICS[t].message.__name__) for t in DECLARED[name].reads)
            assert got == want, name
            if name == "sim":
                node.status.close()
    assert TOPICS["world/pedestrians"].key(robot) == "socnav/alpha/world/pedestrians"


def test_the_sim_waits_for_what_the_lockstep_nodes_write():
    stack = stacks.load(STACKS / "episode.yaml")
    assert stack.answers() == ["cmd_vel", "world/pedestrians"]
    assert stack.answers({"recording": "r.mcap", "global_planner": "cnp"}) == ["cmd_vel", "world/pedestrians"]
    assert stack.answers(leave_out=("pedestrians",)) == ["cmd_vel"]
    data = yaml.safe_load((STACKS / "episode.yaml").read_text())
    data["nodes"]["pedestrians"]["lockstep"] = False
    argv = stacks.parse(data, "x.yaml").argv("sim", {"scenario": "s", "connect": "c"})
    assert argv[argv.index("--participants") + 1] == "local-planner"
    assert argv[argv.index("--answers") + 1] == "cmd_vel"
    data["params"]["answers"] = "cmd_vel"
    with pytest.raises(stacks.StackError, match="x.yaml: params.answers: computed from the lockstep nodes"):
        stacks.parse(data, "x.yaml")


def test_a_sim_started_by_hand_waits_as_the_episode_stack_would():
    stack = stacks.load(STACKS / "episode.yaml")
    parser = sim_node.build_parser("sim")
    args = parser.parse_args(["--scenario", "s.json"])
    assert args.participants.split(",") == stack.participants()
    assert args.answers.split(",") == stack.answers()
