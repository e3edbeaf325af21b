"""``socnav bench``: speed benchmarks, written as ``{"NAME": {"value", "unit", "floor", "ratio"}}``.

``floor`` is the target a value must reach (None when there is none; for a latency the bound
it must stay under, for a rate the one it must reach), measured in the same run where it
depends on the machine, and ``ratio`` is value / floor. The run prints a table of every figure
with its floor, the ratio and whether it meets it. Benchmarks are grouped; name the groups to
run (default: all).

- ``sim``: in-process episode speed (simulator + SFM crowd + SFM expert) with 0, 10 and 20
  pedestrians, as a multiple of real time; target 200x with 10 pedestrians.
- ``recorder``: recorder core throughput with a golden session's real message mix (target
  100,000 msg/s; also with the mcap library's stock chunk builder, and the library's bare
  ``Writer.add_message``), and a ``socnav recorder`` process fed over Zenoh at 10,000 msg/s
  (several times the lockstep stack's ~2,000 msg/s), which must drop nothing, and flooded by
  one Python publisher as fast as it can (reported).
- ``lockstep``: ticks per second of a distributed lockstep episode (sim, pedestrians and the
  SFM local planner as processes, 5 pedestrians), from the first tick to the outcome; the same
  with ``cnp`` (the global planner a fourth process in the loop); both against the target of
  2,000 ticks/s, beside the same episode in process and with the three services composed into
  one process (``socnav compose``: one Zenoh session, ``lockstep_composed_ticks_per_s``), and the
  transport's own pace for the same loop with nothing to do: a tick of four inputs to two
  ``socnav bus answer`` processes through a router (``lockstep_zenoh_ticks_per_s``, the stack's
  topology) and over direct peer links (``lockstep_zenoh_peer_ticks_per_s``).
- ``collect``: seconds for 1000 ``paper`` demonstrations with the batch engine (file writing
  excluded).
- ``planners``: median ``step`` time of the local planners and median plan time of the global
  CNP (with and without mode selection), in process on one thread.
- ``evaluate``, ``training``: episodes per second of ``socnav evaluate`` per navigator (one process and
  ``--jobs 2``), samples per second of ``socnav train`` per model kind and episodes per second of
  ``socnav collect --expert vo`` (:mod:`services.tools.bench_throughput`).
- ``gym``: the Gymnasium environment's steps per second, single and vectorised, against the
  in-process episode loop on the same scenes (:mod:`services.tools.bench_gym`).
- ``control``: the ``control`` stack, a realtime sim + local planner (``cnp-local``, ``sfm``,
  then the ``cnp`` navigator, whose global planner is one more process) as processes: the state -> command latency (median, p99) seen by an observer, and the
  Zenoh round trip to a ``socnav bus pong`` process, back to back and paced at the control rate
  (``zenoh_rtt_20hz_*``: one probe per 50 ms, as a control loop sends; each then wakes every
  thread on its way). The median's floor is the transport and the model measured here:
  min(3 x (back-to-back round trip + the planner's step in process), 0.5 ms); the p99's is 2 ms.
  Then the ``control-composed`` stack, the same with the sim and the planner in one process
  (``*_composed_*``: a state reaches the planner inside the process), and that process holding
  a PM QoS request that keeps the CPUs from halting (``*_composed_rt_*``, ``socnav compose
  --cpu-latency 0``; root only), against the same floors.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from services.tools import bench_control, bench_growth, bench_gym, bench_throughput
from shared import scenarios
from shared.cli import command_parser, known_names
from shared.errors import SocnavError

Figures = dict[str, dict]


def figure(value: float, unit: str, floor: float | None = None) -> dict:
    return {"value": value, "unit": unit, "floor": floor,
            "ratio": (value / floor) if floor else None}


def crowd_scenario(pedestrians: int, seed: int) -> scenarios.Scenario:
    """Paper start/goal, one obstacle and `pedestrians` looping walkers, so none stop early."""
    rng = np.random.default_rng(seed)
    walkers = []
    for i in range(pedestrians):
        y = 1.5 + 11.0 * (i + 0.5) / max(pedestrians, 1)
        side = 1.0 if i % 2 else -1.0
        walkers.append({"start": [round(side * 3.4, 3), round(y, 3)],
                        "goal": [round(-side * 3.4, 3), round(float(rng.uniform(1.5, 12.5)), 3)],
                        "speed": 1.2, "loop": True})
    return scenarios.parse({
        "name": f"bench-{pedestrians}ped-{seed}", "seed": seed, "time_limit": 40.0,
        "robot": {"start": [-1.0, 0.0], "goal": [1.0, 13.0]},
        "obstacles": [{"center": [0.3, 6.5], "radius": 0.4}],
        "pedestrians": walkers,
    })[0]


def bench_sim(repeat: int) -> Figures:
    """Steady-state episode speed: one untimed warm-up episode first (imports, compiled kernels)."""
    from services.local_planner import registry
    from services.stack.inprocess import run_episode

    run_episode(crowd_scenario(2, 99).model_copy(update={"time_limit": 1.0}), registry.make("sfm"))
    figures: Figures = {}
    for count in (0, 10, 20):
        sim_time = wall = 0.0
        ticks = 0
        for seed in range(repeat):
            scenario = crowd_scenario(count, seed)
            planner = registry.make("sfm")
            start = time.perf_counter()
            result = run_episode(scenario, planner)
            wall += time.perf_counter() - start
            sim_time += float(result.times[-1])
            ticks += len(result.times)
        figures[f"sim_realtime_factor_{count}ped"] = figure(
            sim_time / wall, "x real time", 200.0 if count == 10 else None)
        figures[f"sim_tick_{count}ped_us"] = figure(wall / ticks * 1e6, "us per tick")
    figures.update(_replay_cost(repeat))
    return figures


def _replay_cost(repeat: int) -> Figures:
    """Replayed real people against the simulator's tick: the busiest of a few UNIV episodes (the
    densest scene). The crowd is timed over every tick to its time limit (its first step computes
    the table of all of them, :class:`services.pedestrians.replay.ReplayCrowd`), the sim's tick on
    the same states with the robot standing, until the episode ends (someone may walk into it).
    One untimed table first: the process's first table of this size is several times slower
    (fresh pages for its megabytes), a cost once per process, not per episode."""
    from services.pedestrians import make_crowd
    from services.sim.core import Simulator
    from shared import people
    from shared.episode import DEFAULT_DT

    scenario = max(people.scenarios_from_dataset("univ", 3, 0), key=lambda s: len(s.pedestrians))
    ticks = int(round(scenario.time_limit / DEFAULT_DT))
    crowd_time = sim_time = 0.0
    sim_ticks = 0
    make_crowd(scenario).step(DEFAULT_DT, None, None)
    for _ in range(max(1, repeat)):
        crowd = make_crowd(scenario)
        start = time.perf_counter()
        states = [crowd.step(DEFAULT_DT, None, None) for _ in range(ticks)]
        crowd_time += time.perf_counter() - start
        sim = Simulator(scenario)
        sim.place_pedestrians(make_crowd(scenario).states())
        start = time.perf_counter()
        for row in states:
            if sim.done:
                break
            sim.set_pedestrians(row)
            sim.step((0.0, 0.0, 0.0))
            sim_ticks += 1
        sim_time += time.perf_counter() - start
    sim_us = sim_time / sim_ticks * 1e6
    return {"replay_crowd_step_us": figure(crowd_time / (ticks * max(1, repeat)) * 1e6,
                                           f"us per tick ({len(scenario.pedestrians)} replayed)", 0.1 * sim_us),
            "sim_tick_replay_us": figure(sim_us, "us per tick (the same episode)")}


def _recorded_payloads() -> list[tuple[str, bytes]]:
    """(key, payload) of a golden session: the stack's real message mix and sizes."""
    from services.recorder.core import read_recording

    golden = Path(__file__).resolve().parents[2] / "recordings" / "crowd-3.mcap"
    return [(r.topic, r.payload) for r in read_recording(golden)]


def _mcap_writer_rate(samples: list[tuple[str, bytes]], tmp: Path) -> float:
    """The mcap library's bare Writer.add_message rate on one channel (stock chunk builder)."""
    from mcap.writer import Writer

    batch = [p for _, p in samples] * max(1, 100_000 // len(samples))
    with open(tmp / "raw.mcap", "wb") as stream:
        writer = Writer(stream)
        writer.start()
        channel = writer.register_channel("raw", "msgpack", writer.register_schema("raw", "jsonschema", b"{}"))
        t0 = time.time_ns()
        start = time.perf_counter()
        for i, payload in enumerate(batch):
            writer.add_message(channel, t0 + i * 20_000, payload, 0)
        writer.finish()
        return len(batch) / (time.perf_counter() - start)


def _feed_recorder_process(samples: list[tuple[str, bytes]], out: Path, rate: float | None,
                           seconds: float) -> tuple[int, float, dict]:
    """Publish the sample mix to a ``socnav recorder`` process for ``seconds`` at ``rate`` msg/s
    (None: as fast as this process can), SIGTERM it; (sent, offered msg/s, its final report)."""
    import signal
    import subprocess
    import sys

    import zenoh

    from services.stack.launch import REPO
    from shared.bus import MSGPACK_ENCODING, RELIABLE, Bus, ZenohOptions

    bus = Bus.open_router(ZenohOptions(listen=["tcp/127.0.0.1:0"], multicast=False))
    endpoint = next(e for e in bus.endpoints() if e.startswith("tcp/"))
    log_file = open(out.with_suffix(".log"), "w", encoding="utf-8")
    child = subprocess.Popen([sys.executable, "-m", "services.cli", "--log-level", "WARNING", "recorder",
                              "--out", str(out), "--mode", "client", "--connect", endpoint, "--no-multicast"],
                             cwd=REPO, stdout=subprocess.PIPE, stderr=log_file, text=True,
                             start_new_session=True)
    try:
        with bus:
            alive = threading.Event()
            bus.watch_liveliness("socnav/alive/recorder", lambda _k, up: up and alive.set())
            if not alive.wait(30.0):
                raise SocnavError("bench recorder: the recorder process never came alive")
            publishers = {key: bus.session.declare_publisher(
                key, encoding=zenoh.Encoding(MSGPACK_ENCODING), congestion_control=RELIABLE.congestion,
                priority=RELIABLE.priority) for key in dict.fromkeys(k for k, _ in samples)}
            sent, start = 0, time.monotonic()
            while time.monotonic() - start < seconds:
                key, payload = samples[sent % len(samples)]
                publishers[key].put(payload)
                sent += 1
                if rate is not None and sent % 100 == 0:
                    time.sleep(max(0.0, start + sent / rate - time.monotonic()))
            achieved = sent / (time.monotonic() - start)
            time.sleep(1.0)
            os.killpg(child.pid, signal.SIGTERM)
            report_text, _ = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()
        log_file.close()
    return sent, achieved, json.loads(report_text.strip().splitlines()[-1])


def bench_recorder(repeat: int) -> Figures:
    """Recorder core throughput (real message mix into a real file) and a recorder process fed
    over Zenoh at several times the lockstep stack's rate, which must drop nothing, and as fast
    as one Python publisher can (a flood: what it loses there is reported, not a target)."""
    import tempfile

    from services.recorder.core import RecorderCore

    samples = _recorded_payloads()
    figures: Figures = {}
    with tempfile.TemporaryDirectory() as tmp:
        for fast_chunks, name, floor in ((True, "recorder_msgs_per_s", 100_000.0),
                                         (False, "recorder_stock_chunk_builder_msgs_per_s", None)):
            best = 0.0
            for _ in range(max(1, repeat)):
                batch = samples * max(1, 100_000 // len(samples))
                with open(Path(tmp) / "core.mcap", "wb") as stream:
                    core = RecorderCore(stream, fast_chunks=fast_chunks)
                    t0 = time.time_ns()
                    start = time.perf_counter()
                    for i, (key, payload) in enumerate(batch):
                        core.add(key, payload, t0 + i * 20_000)
                    core.finish()
                    best = max(best, len(batch) / (time.perf_counter() - start))
            figures[name] = figure(best, "msgs/s", floor)
        figures["recorder_bare_mcap_writer_msgs_per_s"] = figure(_mcap_writer_rate(samples, Path(tmp)), "msgs/s")
        figures["recorder_mean_payload_bytes"] = figure(sum(len(p) for _, p in samples) / len(samples), "bytes")

        for label, rate in (("", 10_000.0), ("_flood", None)):
            sent, achieved, report = _feed_recorder_process(samples, Path(tmp) / f"e2e{label}.mcap", rate, 2.0)
            lost = sent - report["written"]
            figures[f"recorder_zenoh{label}_offered_msgs_per_s"] = figure(achieved, "msgs/s")
            figures[f"recorder_zenoh{label}_dropped"] = figure(float(report["dropped"] + lost), "messages", None)
            figures[f"recorder_zenoh{label}_lost_fraction"] = figure((report["dropped"] + lost) / max(sent, 1),
                                                                    "fraction")
    return figures


def expert_views(suite: list[scenarios.Scenario]) -> list:
    """Every world view the SFM expert is given while it drives ``suite``'s episodes in process:
    the inputs the planners' step times are taken on."""
    from services.local_planner import registry
    from services.stack.inprocess import run_episode

    expert, views = registry.make("sfm"), []

    class Capturing:
        """The expert, keeping every world view it is given."""

        name = "sfm"

        def reset(self) -> None:
            expert.reset()

        def step(self, view):
            views.append(view)
            return expert.step(view)

    for scenario in suite:
        run_episode(scenario, Capturing())
    return views


def bench_planners(repeat: int) -> Figures:
    """Planner cores in process, one thread: the local planners' ``step`` on the world views of
    expert episodes, and a global plan (CNP with mode selection) per ``paper`` scene."""
    import torch

    from services.global_planner import registry as global_registry
    from services.learning.evaluate_global import scene_arrays
    from services.local_planner import registry

    torch.set_num_threads(1)
    suite = scenarios.generate("paper", 10 * max(1, repeat), 4242)
    figures: Figures = {}
    views = expert_views(suite[:3])
    for name, label in (("cnp-local", "local_step_median_us"), ("ffnn-local", "local_step_ffnn_median_us"),
                        ("sfm", "local_step_sfm_median_us")):
        planner = registry.make(name)
        planner.reset()
        timings = []
        for view in views:
            began = time.perf_counter()
            planner.step(view)
            timings.append((time.perf_counter() - began) * 1e6)
        figures[label] = figure(percentile(timings, 50), "us")
    for name, label in (("cnp", "global_path_ms"), ("cnp-plain", "global_path_plain_ms")):
        planner = global_registry.make(name)
        timings = []
        for scenario in suite:
            start, goal, obstacles, room = scene_arrays(scenario)
            began = time.perf_counter()
            planner.plan(start, goal, obstacles, room)
            timings.append((time.perf_counter() - began) * 1e3)
        figures[label] = figure(percentile(timings, 50), "ms")
    return figures


LOCKSTEP_TARGET = 2000.0
"""ticks/s: a distributed lockstep tick at the transport's pace (about three round trips)."""


def composed_lockstep(scenario_file: Path, out: Path) -> dict:
    """One lockstep episode with the sim, pedestrians and ``sfm`` local planner composed into one
    process (``socnav compose``, one Zenoh session, a peer on a loopback port the OS picks):
    the sim's metrics."""
    import subprocess
    import sys

    sim = f"sim --scenario {scenario_file} --timing lockstep --participants local-planner,pedestrians --out {out}"
    services = [sim, f"pedestrians --scenario {scenario_file} --timing lockstep",
                "local-planner --planner sfm --timing lockstep"]
    argv = [sys.executable, "-m", "services.cli", "--log-level", "WARNING", "compose"]
    for service in services:
        argv += ["--service", service]
    done = subprocess.run([*argv, "--mode", "peer", "--listen", "tcp/127.0.0.1:0", "--no-multicast"], capture_output=True,
                          text=True, timeout=120, stdin=subprocess.DEVNULL, check=False)
    if done.returncode != 0:
        raise SocnavError(f"bench lockstep (composed): exit {done.returncode}: {done.stderr[-2000:]}")
    return json.loads((out / "metrics.json").read_text())


TRANSPORT_INPUTS, TRANSPORT_PARTICIPANTS = 4, ("pedestrians", "planner")
"""The lockstep loop's shape: the sim's four inputs per tick (state, obstacles, goal, clock), two participants."""


def transport_lockstep_pace(peer: bool, ticks: int) -> float:
    """Ticks/s of the lockstep loop over bare Zenoh: this process (the sim) and a ``socnav bus
    answer`` process per participant, all clients of one router on loopback, or (``peer``) peers
    that each listen on loopback and connect to the others directly (no router on the path)."""
    import signal
    import socket
    import subprocess
    import sys

    from services.stack.launch import REPO
    from services.tools.bus_cmd import measure_lockstep_pace
    from shared import keys
    from shared.bus import Bus, ZenohOptions

    def free_port() -> int:
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            return probe.getsockname()[1]

    router = None if peer else Bus.open_router(ZenohOptions(listen=["tcp/127.0.0.1:0"], multicast=False))
    ports = [free_port() for _ in range(len(TRANSPORT_PARTICIPANTS) + 1)] if peer else []
    children = []
    try:
        for i, name in enumerate(TRANSPORT_PARTICIPANTS):
            if peer:
                flags = ["--mode", "peer", "--listen", f"tcp/127.0.0.1:{ports[i + 1]}",
                         *[f"--connect=tcp/127.0.0.1:{p}" for p in ports[:i + 1]]]
            else:
                flags = ["--mode", "client", "--connect", next(e for e in router.endpoints() if e.startswith("tcp/"))]
            children.append(subprocess.Popen(
                [sys.executable, "-m", "services.cli", "--log-level", "WARNING", "bus", "answer",
                 "--inputs", str(TRANSPORT_INPUTS), "--name", name, *flags, "--no-multicast"],
                cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True))
        options = (ZenohOptions(mode="peer", listen=[f"tcp/127.0.0.1:{ports[0]}"], multicast=False) if peer else
                   ZenohOptions(mode="client", connect=[next(e for e in router.endpoints() if e.startswith("tcp/"))],
                                multicast=False))
        with Bus.open(options) as bus:
            alive = {name: threading.Event() for name in TRANSPORT_PARTICIPANTS}
            for name, event in alive.items():
                bus.watch_liveliness(keys.alive(f"answer-{name}"), lambda _k, up, e=event: up and e.set())
            for name, event in alive.items():
                if not event.wait(30.0):
                    raise SocnavError(f"bench lockstep (transport): 'socnav bus answer --name {name}' never came alive")
            return measure_lockstep_pace(bus, TRANSPORT_INPUTS, list(TRANSPORT_PARTICIPANTS), ticks)["ticks_per_s"]
    finally:
        for child in children:
            if child.poll() is None:
                os.killpg(child.pid, signal.SIGTERM)
            try:
                child.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(child.pid, signal.SIGKILL)
                child.wait()
        if router is not None:
            router.close()


def bench_lockstep(repeat: int) -> Figures:
    """A distributed lockstep episode (sim, pedestrians and SFM local planner as processes; then
    ``cnp``, whose global planner joins the loop): ticks per second of wall time from the first
    tick to the outcome (the sim's own count); and the same episode in process."""
    import tempfile

    from services.global_planner import registry as global_registry
    from services.local_planner import registry
    from services.planners import navigator
    from services.stack.inprocess import run_episode
    from services.stack.launch import run_distributed

    scenario = crowd_scenario(5, 0)
    figures: Figures = {}
    with tempfile.TemporaryDirectory() as tmp:
        scenario_file = Path(tmp) / "scenario.json"
        scenarios.save([scenario], scenario_file)
        for planner, name in (("sfm", "lockstep_ticks_per_s"), ("cnp", "lockstep_cnp_ticks_per_s")):
            best = 0.0
            for i in range(max(1, repeat)):
                metrics = run_distributed(scenario_file, None, planner, Path(tmp) / f"{planner}{i}",
                                          log_level="WARNING")
                best = max(best, metrics["ticks_per_s"])
            figures[name] = figure(best, "ticks/s", LOCKSTEP_TARGET)
        best = 0.0
        for i in range(max(1, repeat)):
            best = max(best, composed_lockstep(scenario_file, Path(tmp) / f"composed{i}")["ticks_per_s"])
        figures["lockstep_composed_ticks_per_s"] = figure(best, "ticks/s")
    for peer, name in ((False, "lockstep_zenoh_ticks_per_s"), (True, "lockstep_zenoh_peer_ticks_per_s")):
        figures[name] = figure(max(transport_lockstep_pace(peer, 2000) for _ in range(max(1, repeat))), "ticks/s")
    for planner, name in (("sfm", "lockstep_inprocess_ticks_per_s"), ("cnp", "lockstep_cnp_inprocess_ticks_per_s")):
        spec = navigator(planner)
        best = 0.0
        for _ in range(max(1, repeat)):
            local = registry.make(spec.local_planner)
            replanner = (global_registry.make_replanner(spec.global_planner, None, 101, 0.0)
                         if spec.global_planner else None)
            began = time.perf_counter()
            result = run_episode(scenario, local, global_planner=replanner)
            best = max(best, (len(result.times) - 1) / (time.perf_counter() - began))
        figures[name] = figure(best, "ticks/s")
    return figures


def bench_collect(repeat: int) -> Figures:
    """1000 ``paper`` demonstrations with the batch engine (numpy, in process), generation of
    the scenarios and writing of the dataset file excluded; the target is the prototype's ~1 s."""
    from services.learning.collect import collect

    suite = scenarios.generate("paper", 1000, 0)
    best = math.inf
    for _ in range(max(1, repeat)):
        began = time.perf_counter()
        data = collect(suite, engine="batch", progress=False)
        best = min(best, time.perf_counter() - began)
    return {"collect_1000_s": figure(best, "s"),
            "collect_1000_success_rate": figure(data.meta["episodes_kept"] / data.meta["episodes_run"], "fraction")}


def percentile(values: list[float], q: float) -> float:
    """The ``q``-th percentile of ``values``."""
    return float(np.percentile(np.asarray(values, dtype=float), q))


GROUPS: dict[str, Callable[[int], Figures]] = {
    "sim": bench_sim, "lockstep": bench_lockstep, "collect": bench_collect, "planners": bench_planners,
    "recorder": bench_recorder, **bench_control.GROUPS, **bench_growth.GROUPS, **bench_gym.GROUPS,
    **bench_throughput.GROUPS,
}


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("groups", nargs="*", metavar="GROUP",
                        help=f"benchmark groups to run: {', '.join(GROUPS)} (default: all)")
    parser.add_argument("--out", default="out/bench.json", help="output JSON file")
    parser.add_argument("--repeat", type=int, default=3, help="episodes per measurement")
    return parser


def run(args: argparse.Namespace) -> int:
    known_names(args.groups, list(GROUPS), "benchmark group", "GROUP")
    figures: Figures = {}
    for group in args.groups or list(GROUPS):
        figures.update(GROUPS[group](args.repeat))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(figures, indent=1) + "\n")
    os.replace(tmp, out)
    if bench_growth.write_plot(figures, out.with_suffix(".png")):
        print(f"growth curves: {out.with_suffix('.png')}")
    print(table(figures))
    return 0


def higher_is_better(unit: str) -> bool:
    """Rates and speed-ups must reach their floor; times, counts and fractions stay under it."""
    return unit.endswith("/s") or unit.startswith("x ")


def _shown(value: float) -> str:
    return f"{value:,.1f}" if abs(value) >= 100 else f"{value:.3g}"


def table(figures: Figures) -> str:
    """A Markdown table: each figure, its unit, its floor, the ratio and whether it meets it."""
    rows = ["| figure | value | unit | floor | ratio | meets |", "|---|---:|---|---:|---:|---|"]
    for name, entry in figures.items():
        floor, ratio = entry["floor"], entry["ratio"]
        if floor:
            meets = "yes" if (ratio >= 1.0 if higher_is_better(entry["unit"]) else ratio <= 1.0) else "NO"
            cells = (_shown(floor), f"{ratio:.2f}", meets)
        else:
            cells = ("", "", "")
        rows.append(f"| {name} | {_shown(entry['value'])} | {entry['unit']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)
