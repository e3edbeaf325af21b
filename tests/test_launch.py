"""``socnav launch STACK.yaml``: a stack's nodes as local processes with prefixed logs, restart
policies, an ordered shutdown of every child (episode end, a failed node, Ctrl-C, the launcher's own
death) and the episode's outcome as the exit status. Real processes and Zenoh sessions on loopback."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import time
from pathlib import Path

import pytest

from helpers import launched_pids, socnav, wait_until
from services import cli
from services.stack.launch import OUTCOME_STATUS, STACKS
from shared import scenarios
from shared.outcomes import ENDINGS

EPISODE = str(STACKS / "episode.yaml")
PREFIXED = re.compile(r"^(launch|router|sim|pedestrians|local-planner|recorder|pong) *\| ")


def _straight(tmp_path, goal_y: float = 4.0, time_limit: float = 30.0) -> Path:
    data = {"name": "straight", "seed": 1, "time_limit": time_limit,
            "robot": {"start": [0.0, 0.0], "goal": [0.0, goal_y]},
            "obstacles": [{"center": [-2.5, 2.0], "radius": 0.3}],
            "pedestrians": [{"start": [3.0, goal_y + 1.0], "goal": [3.0, 0.0], "speed": 1.0}]}
    path = tmp_path / "straight.json"
    path.write_text(json.dumps(data))
    return path


def _alive(pid: int) -> bool:
    """A live (not zombie) socnav process with this pid."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z" and b"services.cli" in cmdline


def _all_gone(pids: dict[str, list[int]]) -> bool:
    return not any(_alive(pid) for group in pids.values() for pid in group)


def test_launch_runs_the_episode_stack_with_prefixed_logs_and_exits_with_the_outcome(tmp_path):
    """Run from the scenario's directory with relative paths: they name the caller's files,
    although the nodes run in the checkout."""
    scenario = scenarios.generate("crowd", 1, 3)[0]
    scenarios.save([scenario], tmp_path / "s.json")
    started = time.monotonic()
    done = socnav("launch", EPISODE, "--param", "scenario=s.json", "--param", "out=out",
                  "--logs", str(tmp_path / "logs"), timeout=120, cwd=tmp_path)
    assert done.returncode == OUTCOME_STATUS["success"] == 0, done.stdout[-3000:] + done.stderr[-2000:]
    lines = done.stdout.splitlines()
    assert lines and all(PREFIXED.match(line) for line in lines), [line for line in lines if not PREFIXED.match(line)]
    pids = launched_pids(done.stdout)
    assert sorted(pids) == ["local-planner", "pedestrians", "router", "sim"]
    for name in pids:
        assert any(line.startswith(f"{name} ") and "|" in line for line in lines if not line.startswith("launch")), name
        assert (tmp_path / "logs" / f"{name}.log").stat().st_size > 0, name
    assert "launch        | episode crowd-3-00000: success" in done.stdout
    assert lines[-1].endswith("done: success (exit status 0)")
    assert _all_gone(pids), "every child stopped with the launcher"
    order = [line.split("|")[0].strip() for line in lines if "signal 15: shutting down" in line]
    assert order[-1] == "router", f"the router stops last: {order}"
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["outcome"] == "success"
    print(f"\nsocnav launch episode.yaml (lockstep, {scenario.name}): {time.monotonic() - started:.1f} s")


@pytest.mark.slow
def test_an_episode_stopped_by_max_ticks_exits_with_its_status(tmp_path):
    """control.yaml (realtime sim, planner, round-trip echo) with --max-ticks: outcome 'stopped'."""
    done = socnav("launch", str(STACKS / "control.yaml"), "--param", f"scenario={_straight(tmp_path)}",
                  "--param", "max_ticks=10", timeout=120)
    assert done.returncode == OUTCOME_STATUS["stopped"] == 5, done.stdout[-3000:] + done.stderr[-2000:]
    assert "episode straight: stopped" in done.stdout and _all_gone(launched_pids(done.stdout))
    assert sorted(launched_pids(done.stdout)) == ["local-planner", "pong", "router", "sim"]


def test_every_ending_of_an_episode_has_its_own_exit_status():
    assert set(OUTCOME_STATUS) == set(ENDINGS) and len(set(OUTCOME_STATUS.values())) == len(ENDINGS)
    assert not {1, 2} & set(OUTCOME_STATUS.values()), "1 and 2 are a failed node and bad input"


def test_bad_parameters_and_nodes_are_errors_before_anything_starts(capsys):
    for args, message in ((["--param", "bogus=1"], "params.bogus: not a parameter"),
                          (["--only", "nosuch"], "--only: 'nosuch' is not a node"),
                          (["--only", "recorder"], "--only: recorder does not run with these parameters"),
                          ([], "nodes.sim.command: needs parameter 'scenario'"),
                          (["--param", "scenario=s.json", "--only", "sim"], "params.connect: unset"),
                          (["--param", "planner=a", "--param", "planner=b"], "planner given twice")):
        assert cli.main(["launch", EPISODE, *args]) == 2, args
        out, err = capsys.readouterr()
        assert message in err and "started" not in out, (args, err)


def test_planner_cnp_starts_the_global_cnp_and_its_local_planner_and_the_run_is_labelled_cnp(tmp_path):
    """``planner`` is a navigator, as ``--planner`` is everywhere: ``cnp`` resolves into the global
    planner node and the local planner that follows its path, and metrics.json names it."""
    done = socnav("launch", EPISODE, "--param", f"scenario={_straight(tmp_path, 2.5)}", "--param", "planner=cnp",
                  "--param", f"out={tmp_path / 'out'}", timeout=120)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    argv = dict(re.findall(r"^launch *\| started (\S+) \(pid \d+\): socnav (.*)$", done.stdout, re.MULTILINE))
    assert sorted(argv) == ["global-planner", "local-planner", "pedestrians", "router", "sim"]
    assert argv["global-planner"].startswith("global-planner --planner cnp ")
    assert argv["local-planner"].startswith("local-planner --planner cnp-switch-fallback ") and " --path" in argv["local-planner"]
    assert "--participants pedestrians,local-planner,global-planner " in argv["sim"]
    assert "restart" not in done.stdout
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["planner"] == "cnp"
    assert _all_gone(launched_pids(done.stdout))


def test_bad_parameter_values_are_one_line_errors_naming_the_parameter_before_anything_starts(tmp_path, capsys):
    """Planner names, the label, the scenario, the timing and the tick period are checked by the
    launcher itself: exit 2, one line naming the parameter, no node started and no log written."""
    scenario = f"scenario={_straight(tmp_path)}"
    suite = tmp_path / "suite.json"
    scenarios.save(scenarios.generate("crowd", 2, 3), suite)
    for stack, args, message in (
            (EPISODE, ["--param", "navigator=cnp"],
             ("params.navigator: 'cnp' is global planner 'cnp' + local planner 'cnp-switch-fallback', but what "
              "drives is local planner 'sfm'; set planner=cnp instead")),
            (EPISODE, ["--param", "planner=sfm", "--param", "navigator=cnp-switch-fallback"],
             "params.navigator: 'cnp-switch-fallback' is local planner 'cnp-switch-fallback', but what drives is"),
            (EPISODE, ["--param", "planner=nope"], "params.planner: unknown planner 'nope' (known: cnp, cnp-nofallback"),
            (EPISODE, ["--param", "planner=cnp", "--param", "global_planner=straight"],
             "params.global_planner: 'cnp' already plans with 'cnp'"),
            (EPISODE, ["--param", "global_planner=nope"], "params.global_planner: unknown global planner 'nope'"),
            (str(STACKS / "robot.yaml"), ["--param", "planner=cnp"],
             "params.planner: 'cnp' plans with the global planner 'cnp', which the robot stack does not run"),
            (EPISODE, ["--param", f"scenario={tmp_path / 'missing.json'}"], "params.scenario: "),
            (EPISODE, ["--param", f"scenario={suite}"], "params.scenario: "),
            (EPISODE, ["--param", f"scenario={suite}", "--param", "scenario_name=nope"], "params.scenario_name: "),
            (EPISODE, ["--param", "timing=fast"], "params.timing: 'fast' is not one of realtime, lockstep"),
            (EPISODE, ["--param", "dt=-0.05"], "params.dt: '-0.05' is not a positive number of seconds")):
        if not any(arg.startswith("scenario=") for arg in args):
            args = ["--param", scenario, *args]
        logs = tmp_path / "logs"
        assert cli.main(["launch", stack, *args, "--logs", str(logs)]) == 2, args
        out, err = capsys.readouterr()
        assert message in err and err.count("\n") == 1 and "started" not in out and not logs.exists(), (args, err)
    assert cli.main(["stack", "check", EPISODE, "--param", "navigator=cnp"]) == 2
    assert "params.navigator: 'cnp' is global planner 'cnp'" in capsys.readouterr().err


def test_a_node_that_exits_with_a_usage_error_is_not_restarted(tmp_path):
    """Exit 2 is bad input: started again the same way it fails the same way, so its
    ``unless-stopped`` policy does not restart it and the run fails at once."""
    stack = tmp_path / "usage.yaml"
    stack.write_text(json.dumps({
        "name": "usage", "zenoh": {"router": "router"}, "clock": "pong", "params": {"listen": None, "connect": None},
        "nodes": {"router": {"command": ["router", "--listen", "{listen}"], "restart": "unless-stopped"},
                  "pong": {"command": ["bus", "pong"], "restart": "unless-stopped"},
                  "broken": {"command": ["bus", "pong", "--no-such-flag"], "restart": "unless-stopped"}}}))
    done = socnav("launch", str(stack), timeout=60)
    assert done.returncode == 1, done.stdout[-3000:]
    assert "failed: broken exited with code 2, a usage error (its output says which): not restarted" in done.stdout
    assert "unrecognized arguments: --no-such-flag" in done.stdout
    pids = launched_pids(done.stdout)
    assert len(pids["broken"]) == 1 and "restart 1 of" not in done.stdout
    assert _all_gone(pids)


def test_a_node_that_cannot_reach_the_router_exits_1_and_is_restarted(tmp_path):
    """Not reaching the router is no usage error (on another host it may not listen yet): exit 1,
    and the node's policy restarts it."""
    with socket.socket() as sock:  # a loopback port nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    done = socnav("launch", str(STACKS / "control.yaml"), "--param", f"scenario={_straight(tmp_path)}",
                  "--param", f"connect=tcp/127.0.0.1:{port}", "--only", "pong", "--max-restarts", "1", timeout=60)
    assert done.returncode == 1, done.stdout[-3000:]
    assert "pong exited with code 1; restart 1 of 1 in 0.5 s (restart: unless-stopped)" in done.stdout
    assert "failed: pong exited with code 1 after 1 restarts" in done.stdout
    assert "cannot open Zenoh session" in done.stdout and len(launched_pids(done.stdout)["pong"]) == 2


@pytest.mark.slow  # 10 s; test_a_node_that_cannot_reach_the_router_exits_1_and_is_restarted is the default tier's
def test_a_killed_node_is_restarted_by_its_policy_and_the_episode_still_succeeds(tmp_path, processes):
    launch = processes.socnav("launch", EPISODE, "--param", f"scenario={_straight(tmp_path, 2.5)}",
                              "--param", "timing=realtime", "--param", f"out={tmp_path / 'out'}")
    processes.wait_text(launch, "episode straight started", stream="stdout", timeout=60)
    # killed once its commands drive the robot, so the sim's watchdog has a fresh command to lose
    processes.wait_text(launch, "socnav.sim: cmd_vel from sfm: driving", stream="stdout", timeout=30)
    first = launched_pids(processes.text(launch, "stdout"))["local-planner"][0]
    os.kill(first, signal.SIGKILL)
    assert processes.exit_code(launch, 90) == 0, processes.text(launch, "stdout")[-3000:]
    output = processes.text(launch, "stdout")
    assert "local-planner exited with code -9; restart 1 of 5 in 0.5 s (restart: unless-stopped)" in output
    pids = launched_pids(output)
    assert len(pids["local-planner"]) == 2 and all(len(pids[name]) == 1 for name in ("router", "sim", "pedestrians"))
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["outcome"] == "success" and metrics["stats"]["watchdog_stops"] >= 1
    assert _all_gone(pids)


def test_a_node_that_fails_without_a_restart_stops_every_child(tmp_path):
    (tmp_path / "taken").mkdir()  # the recorder cannot write its file there; its policy is "no"
    done = socnav("launch", EPISODE, "--param", f"scenario={_straight(tmp_path)}",
                  "--param", f"recording={tmp_path / 'taken'}", "--only", "router,recorder,sim", timeout=120)
    assert done.returncode == 1, done.stdout[-3000:]
    assert re.search(r"failed: recorder exited with code \d+ \(restart: no\)", done.stdout), done.stdout[-3000:]
    assert _all_gone(launched_pids(done.stdout))


def test_ctrl_c_stops_the_sim_first_and_every_child_then_exits_130(tmp_path, processes):
    launch = processes.socnav("launch", EPISODE, "--param", f"scenario={_straight(tmp_path, 10.0)}",
                              "--param", "timing=realtime", "--param", f"out={tmp_path / 'out'}")
    processes.wait_text(launch, "episode straight started", stream="stdout", timeout=60)
    launch.send_signal(signal.SIGINT)
    assert processes.exit_code(launch, 60) == 130
    output = processes.text(launch, "stdout")
    order = [line.split("|")[0].strip() for line in output.splitlines() if "signal 15: shutting down" in line]
    assert order[0] == "sim" and order[-1] == "router", order
    assert "stopped: signal 2 (exit status 130)" in output
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["outcome"] == "stopped", "the sim wrote its episode"
    assert _all_gone(launched_pids(output))


@pytest.mark.slow
def test_the_children_stop_when_the_launcher_dies(tmp_path, processes):
    launch = processes.socnav("launch", EPISODE, "--param", f"scenario={_straight(tmp_path, 10.0)}",
                              "--param", "timing=realtime")
    processes.wait_text(launch, "episode straight started", stream="stdout", timeout=60)
    pids = launched_pids(processes.text(launch, "stdout"))
    assert pids and all(_alive(pid) for group in pids.values() for pid in group)
    launch.send_signal(signal.SIGKILL)
    launch.wait(10)
    assert wait_until(lambda: _all_gone(pids), 20), "children outlived a SIGKILLed launcher"


if __name__ == "__main__":
    raise SystemExit(pytest.main([__file__, "-s"]))
