"""``socnav launch STACK.yaml``: a stack's nodes as local processes with prefixed logs, restart
policies, an ordered shutdown of every child (episode end, a failed node, Ctrl-C, the launcher's own
death) and the episode's outcome as the exit status. Real processes and Zenoh sessions on loopback."""

from __future__ import annotations

import json
import os
import re
import signal
import time
from pathlib import Path

import pytest

from helpers import socnav, wait_until
from services import cli
from services.stack.launch import OUTCOME_STATUS, STACKS
from shared import scenarios

EPISODE = str(STACKS / "episode.yaml")
PREFIXED = re.compile(r"^(launch|router|sim|pedestrians|local-planner|recorder|pong) *\| ")
STARTED = re.compile(r"^launch *\| started (\S+) \(pid (\d+)\)", re.MULTILINE)


def _straight(tmp_path, goal_y: float = 4.0, time_limit: float = 30.0) -> Path:
    data = {"name": "straight", "seed": 1, "time_limit": time_limit,
            "robot": {"start": [0.0, 0.0], "goal": [0.0, goal_y]},
            "obstacles": [{"center": [-2.5, 2.0], "radius": 0.3}],
            "pedestrians": [{"start": [3.0, goal_y + 1.0], "goal": [3.0, 0.0], "speed": 1.0}]}
    path = tmp_path / "straight.json"
    path.write_text(json.dumps(data))
    return path


def _pids(output: str) -> dict[str, list[int]]:
    pids: dict[str, list[int]] = {}
    for name, pid in STARTED.findall(output):
        pids.setdefault(name, []).append(int(pid))
    return pids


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
    pids = _pids(done.stdout)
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
    assert "episode straight: stopped" in done.stdout and _all_gone(_pids(done.stdout))
    assert sorted(_pids(done.stdout)) == ["local-planner", "pong", "router", "sim"]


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


def test_a_killed_node_is_restarted_by_its_policy_and_the_episode_still_succeeds(tmp_path, processes):
    launch = processes.socnav("launch", EPISODE, "--param", f"scenario={_straight(tmp_path, 2.5)}",
                              "--param", "timing=realtime", "--param", f"out={tmp_path / 'out'}")
    processes.wait_text(launch, "episode straight started", stream="stdout", timeout=60)
    time.sleep(0.3)
    first = _pids(processes.text(launch, "stdout"))["local-planner"][0]
    os.kill(first, signal.SIGKILL)
    assert processes.exit_code(launch, 90) == 0, processes.text(launch, "stdout")[-3000:]
    output = processes.text(launch, "stdout")
    assert "local-planner exited with code -9; restart 1 of 5 in 0.5 s (restart: unless-stopped)" in output
    pids = _pids(output)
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
    assert _all_gone(_pids(done.stdout))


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
    assert _all_gone(_pids(output))


@pytest.mark.slow
def test_the_children_stop_when_the_launcher_dies(tmp_path, processes):
    launch = processes.socnav("launch", EPISODE, "--param", f"scenario={_straight(tmp_path, 10.0)}",
                              "--param", "timing=realtime")
    processes.wait_text(launch, "episode straight started", stream="stdout", timeout=60)
    pids = _pids(processes.text(launch, "stdout"))
    assert pids and all(_alive(pid) for group in pids.values() for pid in group)
    launch.send_signal(signal.SIGKILL)
    launch.wait(10)
    assert wait_until(lambda: _all_gone(pids), 20), "children outlived a SIGKILLed launcher"


if __name__ == "__main__":
    raise SystemExit(pytest.main([__file__, "-s"]))
