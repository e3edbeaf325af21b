"""Stack files (deploy/stacks): loading errors name the field, argv expansion, the participants
from the lockstep flags, the committed docker-compose.yml equals the generated one, and a real
launch of a stack through its router."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import yaml

from helpers import REPO, socnav
from services.local_planner.registry import make
from services.stack.inprocess import run_episode
from services.stack.launch import STACKS, DistributedRunError, load_stack, program_launch, run_stack
from services.tools.stack_cmd import compose, mermaid
from shared import keys
from shared import stack as stacks
from shared.bus import Bus, ZenohOptions
from shared.messages import VelocityCommand
from shared.scenarios import generate, save

EPISODE = STACKS / "episode.yaml"


def _data() -> dict:
    return yaml.safe_load(EPISODE.read_text())


def _error(data: dict) -> str:
    with pytest.raises(stacks.StackError) as caught:
        stacks.parse(data, "x.yaml")
    return str(caught.value)


def test_every_stack_file_loads():
    assert {p.stem for p in STACKS.glob("*.yaml")} >= {"episode", "control"}
    for path in STACKS.glob("*.yaml"):
        assert stacks.load(path).nodes


def test_loader_errors_name_the_file_and_field():
    data = _data()
    data["nodes"]["sim"]["bogus"] = 1
    assert _error(data).startswith("x.yaml: nodes.sim.bogus: ")
    data = _data()
    data["nodes"]["pedestrians"]["restart"] = "always"
    assert _error(data).startswith("x.yaml: nodes.pedestrians.restart: ")
    data = _data()
    data["nodes"]["sim"]["writes"].append("odom")
    assert "x.yaml: nodes.sim.writes: unknown key 'odom'" in _error(data)
    data = _data()
    data["nodes"]["sim"]["command"].append("{scenaro}")
    assert "x.yaml: nodes.sim.command: unknown parameter {scenaro}" in _error(data)
    data = _data()
    data["nodes"]["global-planner"]["when"] = "global"
    assert "x.yaml: nodes.global-planner.when: 'global'" in _error(data)
    data = _data()
    data["clock"] = "clock"
    assert "x.yaml: clock: 'clock' is not a node" in _error(data)
    data = _data()
    data["params"]["participants"] = "a"
    assert "x.yaml: params.participants: " in _error(data)
    assert "x.yaml: " in _error([1])
    with pytest.raises(stacks.StackError, match="params.scenarios: not a parameter"):
        stacks.load(EPISODE).argv("sim", {"scenarios": "s.json"})


def test_argv_expands_placeholders_options_and_lists():
    stack = stacks.load(EPISODE)
    params = {"scenario": "s.json", "connect": "tcp/127.0.0.1:1", "dt": 0.1, "recording": "r.mcap",
              "metadata": ["a=1", "b=x y"], "global_planner": "cnp"}
    assert stack.argv("local-planner", params) == [
        "local-planner", "--planner", "sfm", "--timing", "lockstep", "--dt", "0.1", "--path",
        "--mode", "client", "--connect", "tcp/127.0.0.1:1", "--no-multicast"]
    assert stack.argv("recorder", params, zenoh=False) == ["recorder", "--out", "r.mcap", "--metadata=a=1",
                                                           "--metadata=b=x y"]
    assert stack.argv("recorder", {**params, "metadata": []}, zenoh=False) == ["recorder", "--out", "r.mcap"]
    assert stack.argv("router", {"listen": "tcp/127.0.0.1:0"}) == ["router", "--listen", "tcp/127.0.0.1:0",
                                                                   "--no-multicast"]
    with pytest.raises(stacks.StackError, match=r"nodes.sim.command: needs parameter 'scenario'"):
        stack.argv("sim", {"connect": "tcp/127.0.0.1:1"})
    with pytest.raises(stacks.StackError, match="params.connect: unset"):
        stack.argv("sim", {"scenario": "s.json"})


def test_participants_come_from_the_lockstep_flags_of_the_nodes_that_run():
    stack = stacks.load(EPISODE)
    assert stack.active({"scenario": "s"}) == ["router", "sim", "pedestrians", "local-planner"]
    assert stack.participants({}) == ["pedestrians", "local-planner"]
    both = {"recording": "r.mcap", "global_planner": "cnp"}
    assert stack.participants(both) == ["recorder", "pedestrians", "local-planner", "global-planner"]
    argv = stack.argv("sim", {**both, "scenario": "s", "connect": "c"})
    assert argv[argv.index("--participants") + 1] == "recorder,pedestrians,local-planner,global-planner"
    lockstep = {name for name, node in stack.nodes.items() if node.lockstep}
    assert set(stack.participants(both)) == lockstep - {stack.clock}
    assert stacks.load(STACKS / "control.yaml").participants() == ["local-planner"]


def test_the_committed_compose_file_is_the_generated_one():
    generated = compose(stacks.load(EPISODE), "deploy/stacks/episode.yaml")
    assert (REPO / "docker-compose.yml").read_text() == generated, \
        "regenerate: socnav stack compose deploy/stacks/episode.yaml > docker-compose.yml"
    services = yaml.safe_load(generated)["services"]
    sim = services["sim"]["command"]
    assert sim[sim.index("--participants") + 1] == "pedestrians,local-planner,global-planner"  # not the profile's recorder
    assert services["recorder"]["profiles"] == ["record"] and services["recorder"]["restart"] == "no"


def test_stack_command_checks_draws_and_generates():
    done = socnav("stack", "compose", "deploy/stacks/episode.yaml")
    assert done.returncode == 0 and done.stdout == (REPO / "docker-compose.yml").read_text()
    graph = socnav("stack", "graph", "deploy/stacks/episode.yaml")
    assert graph.returncode == 0 and graph.stdout == mermaid(stacks.load(EPISODE))
    assert "n_local_planner --> k_cmd_vel" in graph.stdout and "k_cmd_vel --> n_sim" in graph.stdout
    check = socnav("stack", "check", "deploy/stacks/episode.yaml", "--param", "planner=cnp-local")
    assert check.returncode == 0, check.stderr
    assert json.loads(check.stdout)["nodes"]["local-planner"]["argv"][:3] == ["local-planner", "--planner", "cnp-local"]
    bad = socnav("stack", "check", "deploy/stacks/episode.yaml", "--param", "planer=x")
    assert bad.returncode == 2 and "params.planer: not a parameter" in bad.stderr


def test_a_stack_launched_from_its_file_equals_the_in_process_run(tmp_path):
    """Sim, pedestrians, planner as clients of the stack's router; an observer client of the same
    router sees every command, and the run is the in-process one bit for bit."""
    scenario = generate("crowd", 1, 3)[0].model_copy(update={"time_limit": 4.0})
    save([scenario], tmp_path / "s.json")
    commands: list[int] = []
    with program_launch(load_stack("episode"), {"scenario": tmp_path / "s.json", "out": tmp_path / "run"},
                        tmp_path / "run", "WARNING") as run:
        deadline = time.monotonic() + 60
        run.start(deadline, nodes=[])
        assert run.connect.startswith("tcp/127.0.0.1:") and not run.connect.endswith(":0")
        with Bus.open(ZenohOptions(mode="client", connect=[run.connect], multicast=False)) as bus:
            bus.subscribe(keys.RobotKeys().cmd_vel, VelocityCommand, lambda _k, m: commands.append(m.seq))
            run.start(deadline)
            assert run.finish(deadline) == {}
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    local = run_episode(scenario, make("sfm"))
    assert metrics["ticks"] == len(local.times) - 1 and metrics["outcome"] == local.outcome.value
    assert sorted(set(commands)) == list(range(metrics["ticks"]))
    assert np.array_equal(np.load(tmp_path / "run" / "trajectory.npz")["robot"], local.robot)
    assert all(child.poll() is not None for child in run.children.values())


def test_a_failing_node_stops_the_run_with_its_log(tmp_path):
    """A node that exits during the run ends it, with the end of that node's output; a scenario
    the nodes would refuse is refused before anything starts."""
    scenario = generate("crowd", 1, 3)[0]
    save([scenario], tmp_path / "s.json")
    with pytest.raises(DistributedRunError, match=r"(?s)pedestrians exited with code 2.*unrecognized arguments: --bogus"):
        run_stack(load_stack("episode"), {"scenario": tmp_path / "s.json"}, tmp_path / "run", 30.0, "WARNING",
                  extra={"pedestrians": ["--bogus"]})
    assert "unrecognized arguments: --bogus" in (tmp_path / "run" / "pedestrians.log").read_text()
    with pytest.raises(DistributedRunError, match="missing.json"):
        run_stack(load_stack("episode"), {"scenario": tmp_path / "missing.json"}, tmp_path / "again", 30.0, "WARNING")
    assert not (tmp_path / "again").exists()
