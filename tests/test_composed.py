"""``socnav compose``: services sharing one process and one Zenoh session keep the lockstep
protocol (the episode equals the in-process one bit for bit), answer a realtime sim, and refuse
bad service lines by name."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import socnav
from services.local_planner.registry import make
from services.stack.inprocess import run_episode
from shared.scenarios import generate, save


def _compose(*services: str, timeout: float = 120.0):
    args = ["--log-level", "WARNING", "compose"]
    for service in services:
        args += ["--service", service]
    return socnav(*args, "--mode", "peer", "--listen", "tcp/127.0.0.1:0", "--no-multicast", timeout=timeout)


def test_a_composed_lockstep_episode_equals_the_in_process_one(tmp_path):
    scenario = generate("crowd", 1, 3)[0].model_copy(update={"time_limit": 6.0})
    path = tmp_path / "crowd.json"
    save([scenario], path)
    out = tmp_path / "out"
    done = _compose(f"sim --scenario {path} --timing lockstep --participants local-planner,pedestrians --out {out}",
                    f"pedestrians --scenario {path} --timing lockstep",
                    "local-planner --planner sfm --timing lockstep")
    assert done.returncode == 0, done.stderr[-3000:]
    local = run_episode(scenario, make("sfm"))
    remote = np.load(out / "trajectory.npz")
    assert np.array_equal(remote["robot"], local.robot) and np.array_equal(remote["pedestrians"], local.pedestrians)
    assert np.array_equal(remote["times"], local.times)


def test_a_composed_planner_answers_a_realtime_sim(tmp_path):
    scenario = generate("paper", 1, 7)[0]
    path = tmp_path / "paper.json"
    save([scenario], path)
    out = tmp_path / "out"
    done = _compose(f"sim --scenario {path} --timing realtime --participants local-planner --max-ticks 40 --out {out}",
                    "local-planner --planner sfm --no-pedestrians")
    assert done.returncode == 0, done.stderr[-3000:]
    robot = np.load(out / "trajectory.npz")["robot"]
    assert len(robot) >= 40 and robot[-1, 1] - robot[0, 1] > 0.5  # commands came back: it drove towards the goal


@pytest.mark.parametrize("service,message", [
    ("nope --x 1", "the first word must be a service: sim, pedestrians"),
    ("sim --connect tcp/127.0.0.1:1", "--connect is the process's Zenoh flag"),
    ("local-planner --bogus", "--service 'local-planner --bogus': unrecognized arguments: --bogus"),
])
def test_a_bad_service_line_is_an_error_naming_it(service, message):
    done = _compose(service, timeout=60.0)
    assert done.returncode != 0 and message in done.stderr, done.stderr[-2000:]


def test_a_service_twice_is_an_error():
    done = _compose("local-planner --planner sfm", "local-planner --planner sfm", timeout=60.0)
    assert done.returncode != 0 and "each service at most once per process" in done.stderr


def test_the_cpu_latency_request_is_held_while_the_block_runs(tmp_path, caplog):
    import struct

    from shared.errors import ConfigError
    from shared.node import cpu_latency_request

    device = tmp_path / "cpu_dma_latency"  # a file stands in for the device: the same writes
    device.write_bytes(b"")
    with cpu_latency_request(0, str(device)) as held:
        assert held and struct.unpack("i", device.read_bytes()) == (0,)
    with cpu_latency_request(None, str(device)) as held:
        assert not held
    with cpu_latency_request(5, str(tmp_path / "missing")) as held:
        assert not held
    assert "running without the request" in caplog.text
    with pytest.raises(ConfigError, match="--cpu-latency: must be >= 0"), cpu_latency_request(-1, str(device)):
        pass
