"""Batch work in worker processes and on a Ray cluster (services.stack.jobs): ``socnav evaluate``
and ``socnav collect`` give the same results with ``--jobs 2`` and on a local Ray head as with
``--jobs 1``, progress bars still move, and bad flags are errors naming them."""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from helpers import socnav, wait_until
from services.stack.processes import kill_group
from services.stack.jobs import check_jobs, check_ray_address, chunks, each, run_jobs
from shared.errors import ConfigError


def _square(x: int) -> int:
    return x * x


@pytest.fixture(scope="module")
def suites(tmp_path_factory) -> dict[str, Path]:
    """50 ``multi`` scenes (the acceptance suite), 40 ``paper`` scenes and 4 ``crowd`` scenes."""
    root = tmp_path_factory.mktemp("suites")
    files = {}
    for family, count in (("multi", 50), ("paper", 40), ("crowd", 4)):
        files[family] = root / f"{family}.json"
        made = socnav("scenarios", "generate", "--family", family, "--count", str(count), "--seed", "12",
                      "--out", str(files[family]))
        assert made.returncode == 0, made.stderr
    return files


@pytest.fixture(scope="module")
def baseline(suites, tmp_path_factory) -> dict:
    """The ``--jobs 1`` outputs the other runs are compared with: evaluate's results JSON and CSV
    on the 50 ``multi`` scenes, collect's datasets of the ``paper`` (batch) and ``crowd`` (sim) suites."""
    root = tmp_path_factory.mktemp("baseline")
    _evaluate(suites["multi"], root / "one.json", "--no-progress", "--jobs", "1")
    return {"json": (root / "one.json").read_bytes(), "csv": (root / "one.csv").read_bytes(),
            "paper": _collect(suites["paper"], root / "paper.npz", "--jobs", "1"),
            "crowd": _collect(suites["crowd"], root / "crowd.npz", "--jobs", "1")}


def _evaluate(suite: Path, out: Path, *flags: str, env: dict | None = None) -> subprocess.CompletedProcess:
    done = socnav("evaluate", "--scenarios", str(suite), "--planner", "sfm", "--out", str(out), *flags, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def _collect(suite: Path, out: Path, *flags: str, env: dict | None = None) -> dict[str, np.ndarray]:
    done = socnav("collect", "--scenarios", str(suite), "--out", str(out), "--no-progress", *flags, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    with np.load(out) as data:
        return {name: data[name] for name in data.files}


def _same_arrays(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert sorted(a) == sorted(b)
    for name in a:
        assert np.array_equal(a[name], b[name]), name


def test_chunks_keep_order_and_cover_everything():
    items = list(range(23))
    for parts in (1, 2, 5, 23, 40):
        cut = chunks(items, parts)
        assert [x for chunk in cut for x in chunk] == items
        assert len(cut) == min(parts, 23)
        assert max(map(len, cut)) - min(map(len, cut)) <= max(1, 23 // len(cut))
    assert chunks([], 3) == []


def test_run_jobs_in_processes_returns_item_order_and_reports_each():
    seen = []
    assert run_jobs(each(_square), list(range(40)), jobs=2, done=seen.append) == [x * x for x in range(40)]
    assert sorted(seen) == [x * x for x in range(40)]
    seen.clear()
    assert run_jobs(each(_square), [3, 4], jobs=1, done=seen.append) == [9, 16]
    assert seen == [9, 16]


def test_bad_jobs_and_ray_addresses_name_the_flag():
    for bad in (0, -2, 1.5, "2", True):
        with pytest.raises(ConfigError, match="--jobs"):
            check_jobs(bad)
    for bad in ("nonsense", "host:", "127.0.0.1:0", "127.0.0.1:70000", "http://x:1", "", None):
        with pytest.raises(ConfigError, match="--ray"):
            check_ray_address(bad)
    for good in ("127.0.0.1:6379", "ray://head.example:10001", "auto"):
        assert check_ray_address(good) == good


def test_cli_errors_name_jobs_and_ray(suites, tmp_path):
    evaluate = ("evaluate", "--scenarios", str(suites["paper"]), "--planner", "sfm")
    collect = ("collect", "--scenarios", str(suites["paper"]))
    for command, flags in ((evaluate, ("--jobs", "0")), (collect, ("--jobs", "0")),
                           (evaluate, ("--ray", f"127.0.0.1:{_free_port()}")), (collect, ("--ray", "no-port"))):
        done = socnav(*command, "--out", str(tmp_path / "x.out"), *flags)
        assert done.returncode != 0
        assert flags[0] in done.stderr.splitlines()[-1], done.stderr[-2000:]
        assert "Traceback" not in done.stderr


def test_evaluate_jobs_2_writes_the_results_of_jobs_1(suites, baseline, tmp_path):
    """The acceptance check: 50 scenes, byte-identical results JSON (and CSV), episodes in order;
    the progress bar counts every episode with workers too."""
    two = _evaluate(suites["multi"], tmp_path / "two.json", "--jobs", "2")
    assert (tmp_path / "two.json").read_bytes() == baseline["json"]
    assert (tmp_path / "two.csv").read_bytes() == baseline["csv"]
    assert "50/50" in two.stderr


def test_collect_jobs_2_gives_the_dataset_of_jobs_1(suites, baseline, tmp_path):
    """Both engines: the batch rollout cut into slices, and simulator episodes with pedestrians."""
    _same_arrays(_collect(suites["paper"], tmp_path / "b2.npz", "--jobs", "2"), baseline["paper"])
    _same_arrays(_collect(suites["crowd"], tmp_path / "s2.npz", "--jobs", "2"), baseline["crowd"])


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _group(pgid: int) -> list[str]:
    """The live processes (zombies left out) of process group ``pgid``: their command lines."""
    members = []
    for entry in Path("/proc").iterdir():
        try:
            state, _parent, group = (entry / "stat").read_text().rsplit(")", 1)[1].split()[:3]
            if entry.name.isdigit() and int(group) == pgid and state != "Z":
                members.append((entry / "cmdline").read_text().replace("\0", " ").strip())
        except (OSError, ValueError):
            pass  # gone meanwhile, or not a process
    return members


@pytest.fixture
def ray_head():
    """A one-machine Ray cluster on 127.0.0.1 (``ray start --head --block`` in a process group of its own,
    token authentication with a fresh token, every port chosen here); yields (address, env for a
    driver). Stopped at teardown the way Ray stops a blocking head: SIGTERM to ``ray start``, whose
    handler stops every process of the node (GCS, raylet, workers) and exits. ``ray stop`` is not used:
    it stops every Ray process on the machine, another run's cluster too. Teardown fails if the head
    outlives that or leaves a process of its group behind (then killed, so nothing leaks)."""
    ray = shutil.which("ray", path=os.path.dirname(sys.executable)) or shutil.which("ray")
    assert ray is not None, "the ray extra is not installed: pip install -e '.[ray]'"
    root = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # unix socket paths must stay short
    env = dict(os.environ, RAY_AUTH_TOKEN=secrets.token_hex(32), RAY_USAGE_STATS_ENABLED="0")
    port = _free_port()
    args = [ray, "start", "--head", "--block", "--node-ip-address", "127.0.0.1", "--port", str(port),
            "--num-cpus", "2", "--include-dashboard", "false", "--disable-usage-stats", "--temp-dir", root,
            "--object-store-memory", str(100 * 2**20),
            "--dashboard-agent-listen-port", str(_free_port()), "--metrics-export-port", str(_free_port())]
    log = open(Path(root) / "head.log", "w", encoding="utf-8")  # noqa: SIM115 - closed below
    head = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                            start_new_session=True)
    try:
        started = wait_until(lambda: "Ray runtime started" in (Path(root) / "head.log").read_text()
                             or head.poll() is not None, 90, 0.2)
        assert started and head.poll() is None, (Path(root) / "head.log").read_text()[-3000:]
        yield f"127.0.0.1:{port}", {"RAY_AUTH_TOKEN": env["RAY_AUTH_TOKEN"]}
    finally:
        head.send_signal(signal.SIGTERM)
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pass
        stopped = head.poll() is not None and wait_until(lambda: not _group(head.pid), 20, 0.1)
        left = [] if stopped else _group(head.pid)
        if not stopped:
            kill_group(head, signal.SIGKILL)  # what Ray left: nothing outlives the test
            head.wait(timeout=10)
        log.close()
        tail = (Path(root) / "head.log").read_text()[-3000:]
        shutil.rmtree(root, ignore_errors=True)
        assert stopped, f"the Ray head did not stop on SIGTERM (still running: {left}):\n{tail}"


@pytest.mark.slow  # 14 s with the Ray head; test_evaluate_jobs_2_writes_the_results_of_jobs_1 is the default tier's
def test_ray_run_gives_the_results_of_jobs_1(suites, baseline, ray_head, tmp_path):
    """A local Ray head: evaluate's results JSON byte-identical to ``--jobs 1`` on the 50 scenes,
    with the progress bar at 50/50, and collect's dataset identical too."""
    address, env = ray_head
    on_ray = _evaluate(suites["multi"], tmp_path / "ray.json", "--ray", address, env=env)
    assert (tmp_path / "ray.json").read_bytes() == baseline["json"]
    assert "50/50" in on_ray.stderr
    _same_arrays(_collect(suites["paper"], tmp_path / "ray.npz", "--ray", address, env=env), baseline["paper"])
