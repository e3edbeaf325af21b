"""``socnav demo``: the whole stack on one machine, recorded, in one command.

Starts the simulator, the pedestrians, the planners of a navigator (``--planner``, default ``cnp``:
the global CNP with mode selection, and the local CNPs guarded by the ``vo`` expert) and the recorder
as separate processes over Zenoh on loopback, in lockstep, for one scenario (default ``deploy/scenarios/one-obstacle.json``): the ``episode`` stack
of ``deploy/stacks/episode.yaml`` with its recorder. Writes to ``--out``:

- ``session.mcap``: every message of the run (``socnav replay`` plays it back);
- ``session.foxglove.mcap``: the same plus Foxglove channels, to watch the run in Foxglove;
- ``metrics.json``, ``trajectory.npz``: the episode (the sim writes them);
- ``trajectory.png``, ``trajectory.gif``: the episode drawn and animated from the recording, with
  the global path and its 2-sigma band and the ticks the fallback expert drove marked;
- ``summary.json``: outcome, metrics, message counts, who drove how many ticks (the ``source``
  of each recorded velocity command: the learned planner or its fallback expert) and the GIF's name;
- one ``<service>.log`` per process.

``--view`` serves the run live to Foxglove while it runs (``socnav view``'s server, on
``--view-port``; open ``ws://127.0.0.1:PORT`` in Foxglove).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
from collections import Counter
from pathlib import Path

from services.global_planner import registry as global_registry
from services.planners import guard_expert, navigator, navigator_help, navigator_names
from services.recorder.core import read_recording
from services.recorder.episodes import RecordingError, episode_result, split_episodes
from services.stack.launch import REPO
from services.stack.session import record_session
from services.tools.export_cmd import export_foxglove
from shared import keys, scenarios
from shared.cli import command_parser
from shared.episode import animate_episode, plot_episode
from shared.errors import ConfigError
from shared.messages import VelocityCommand, decode_any
from shared.outcomes import Outcome

DEFAULT_SCENARIO = REPO / "deploy" / "scenarios" / "one-obstacle.json"


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--scenario", default=None,
                        help="scenario or suite file (default: deploy/scenarios/one-obstacle.json of the checkout)")
    parser.add_argument("--name", default=None, help="scenario name when the file is a suite (default: first)")
    parser.add_argument("--planner", default="cnp", choices=navigator_names(), metavar="NAME",
                        help=navigator_help("cnp"))
    parser.add_argument("--global-planner", default=None, choices=global_registry.names(),
                        help="give a local planner this global planner's path (default: none)")
    parser.add_argument("--out", default="out/demo", help="output directory (default %(default)s)")
    parser.add_argument("--timeout", type=float, default=300.0, help="wall-clock limit, s")
    parser.add_argument("--robot", default=keys.DEFAULT_ROBOT, help=argparse.SUPPRESS)
    parser.add_argument("--view", action="store_true",
                        help="serve the run live to Foxglove while it runs (socnav view; the view extra)")
    parser.add_argument("--view-port", type=int, default=8765, help="--view: the WebSocket port (default 8765; 0: any)")
    return parser


def drivers(records, robot: str = keys.DEFAULT_ROBOT) -> dict[str, int]:
    """Ticks per command source (who drove) among the recorded velocity commands."""
    cmd_key = keys.RobotKeys(robot).cmd_vel
    counts: Counter[str] = Counter()
    for record in records:
        if record.topic == cmd_key:
            message = decode_any(record.payload)
            if isinstance(message, VelocityCommand):
                counts[message.source] += 1
    return dict(counts)


def draw_recording(records, scenario: scenarios.Scenario, metrics: dict, local_planner: str, out: Path,
                   robot: str = keys.DEFAULT_ROBOT) -> None:
    """trajectory.png and trajectory.gif of the recorded episode of ``scenario``, the ticks the
    guard's expert drove marked (commands carry their source)."""
    episodes = [e for e in split_episodes(records, robot) if e.scenario == scenario.name]
    if not episodes:
        raise RecordingError(f"{out / 'session.mcap'}: no episode of scenario {scenario.name!r}")
    result = episode_result(episodes[-1], scenario, Outcome(metrics["outcome"]), metrics.get("collided_with"),
                            fallback_source=guard_expert(local_planner))
    plot_episode(result, scenario, out / "trajectory.png")
    animate_episode(result, scenario, out / "trajectory.gif")


def live_view(port: int, robot: str):
    """``record_session``'s watcher: the Foxglove live view on the stack's router while the run lasts."""
    if importlib.util.find_spec("foxglove") is None:
        raise ConfigError("--view: needs the view extra (pip install -e '.[view]'): foxglove-sdk is missing")
    if not 0 <= port <= 65535:
        raise ConfigError(f"--view-port: must be in 0..65535, got {port}")

    @contextlib.contextmanager
    def watch(endpoint: str):
        from services.tools.view_cmd import ViewServer
        from shared.bus import Bus, ZenohOptions

        with Bus.open(ZenohOptions(mode="client", connect=[endpoint], multicast=False)) as bus:
            with ViewServer(bus, port=port, robot=robot) as server:
                print(f"live view: open {server.url} in Foxglove", flush=True)
                yield server
                print(f"live view: {server.view.logged} messages served, {server.dropped} dropped", flush=True)

    return watch


def run(args: argparse.Namespace) -> int:
    if args.scenario is None:
        if not DEFAULT_SCENARIO.is_file():
            raise ConfigError(f"--scenario: the default {DEFAULT_SCENARIO} is not here (an installed copy "
                              "without the checkout); name a scenario file")
        args.scenario = str(DEFAULT_SCENARIO)
    scenario = scenarios.load(args.scenario)
    name = args.name or scenario[0].name
    if name not in {s.name for s in scenario}:
        raise scenarios.ScenarioError(f"{args.scenario}: --name: no scenario named {name!r}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    mcap = out / "session.mcap"
    spec = navigator(args.planner, args.global_planner)
    session = record_session(args.scenario, out, mcap, spec.name, scenario_name=name, timeout=args.timeout,
                             watch=live_view(args.view_port, args.robot) if args.view else None,
                             global_planner=args.global_planner,
                             metadata={"scenario": name, "planner": spec.name, "local_planner": spec.local_planner,
                                       "global_planner": str(spec.global_planner)})
    foxglove = out / "session.foxglove.mcap"
    tmp = foxglove.with_name(foxglove.name + ".tmp")
    with open(mcap, "rb") as source, open(tmp, "wb") as target:
        exported = export_foxglove(source, target, args.robot)
    os.replace(tmp, foxglove)
    metrics = session["metrics"]
    records = read_recording(mcap)
    draw_recording(records, next(s for s in scenario if s.name == name), metrics, spec.local_planner, out, args.robot)
    summary = {"scenario": name, "planner": spec.name, "local_planner": spec.local_planner,
               "global_planner": spec.global_planner,
               "outcome": metrics["outcome"], "metrics": metrics, "recorder": session["recorder"],
               "drivers": drivers(records, args.robot), "foxglove": exported, "gif": "trajectory.gif"}
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    driven = ", ".join(f"{source} {ticks}" for source, ticks in sorted(summary["drivers"].items()))
    print(f"{name}: {metrics['outcome']} after {metrics['time']:.2f} s with {spec.name} (local: "
          f"{spec.local_planner}, global: {spec.global_planner}); ticks driven by: {driven}")
    print(f"wrote {mcap}, {foxglove}, {out / 'summary.json'}, {out / 'trajectory.png'}, {out / 'trajectory.gif'}")
    return 0
