"""``socnav goldens --out recordings/``: regenerate the golden recorded sessions.

Each golden is one lockstep episode of sim + pedestrians + local planner recorded by the
recorder (the ``episode`` stack with its recorder, services.stack.session): ``NAME.mcap`` plus ``NAME.expected.json`` holding the
scenario, the planner, the sim's episode metrics, the planner's ``cmd_vel`` per tick, the message
counts per key and the tolerances the replay tests (tests/test_replay.py) compare with.
Regenerate them deliberately, when a planner's behaviour is meant to change, and review the diff
of the .expected.json files.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from services.recorder.core import read_recording
from services.recorder.episodes import split_episodes
from services.stack.session import record_session
from shared import scenarios
from shared.cli import command_parser, known_names
from shared.metrics import EPISODE_KEYS

# name -> (scenario family, seed, time limit s): one static obstacle, a crowd, several obstacles.
GOLDENS: dict[str, tuple[str, int, float]] = {
    "paper-11": ("paper", 11, 30.0),
    "crowd-3": ("crowd", 3, 12.0),
    "multi-5": ("multi", 5, 30.0),
}
PLANNER = "sfm"
TOLERANCES = {
    "cmd_vel_abs": 1e-6,
    "metrics_abs": 1e-6,
    "metrics_rel": 1e-6,
    "note": "lockstep runs are deterministic (bit-identical on one machine); the tolerances absorb "
            "floating-point differences across machines and library versions. outcome and ticks are exact.",
}
MAX_BYTES = 1 << 20


def golden_scenario(name: str) -> scenarios.Scenario:
    family, seed, time_limit = GOLDENS[name]
    scenario = scenarios.generate(family, 1, seed)[0]
    return scenario.model_copy(update={"time_limit": time_limit, "name": name})


def expected_record(name: str, scenario: scenarios.Scenario, mcap_path: Path, session: dict) -> dict:
    """The .expected.json content of one recorded golden session."""
    episodes = split_episodes(read_recording(mcap_path))
    if len(episodes) != 1:
        raise RuntimeError(f"{mcap_path}: expected one episode, found {len(episodes)}")
    episode = episodes[0]
    ticks = episode.ticks()
    if ticks != list(range(len(ticks))):
        raise RuntimeError(f"{mcap_path}: cmd_vel missing for some ticks")
    metrics = session["metrics"]
    return {
        "name": name,
        "regenerate": "socnav goldens --out recordings/",
        "scenario": json.loads(scenarios.to_json([scenario]))["scenarios"][0],
        "planner": PLANNER,
        "dt": metrics["dt"],
        "outcome": metrics["outcome"],
        "ticks": metrics["ticks"],
        "metrics": {key: metrics[key] for key in EPISODE_KEYS},
        "cmd_vel": [[c.vx, c.vy, c.omega] for c in (episode.commands[k] for k in ticks)],
        "counts": session["recorder"]["keys"],
        "tolerances": TOLERANCES,
    }


def regenerate(out_dir: Path, names: list[str] | None = None, timeout: float = 120.0) -> dict[str, dict]:
    """Record every golden (or ``names``) into ``out_dir``; returns name -> summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = {}
    for name in names or list(GOLDENS):
        scenario = golden_scenario(name)
        with tempfile.TemporaryDirectory(prefix=f"golden-{name}-") as tmp:
            scenario_file = Path(tmp) / "scenario.json"
            scenarios.save([scenario], scenario_file)
            mcap_tmp = Path(tmp) / f"{name}.mcap"
            session = record_session(scenario_file, Path(tmp) / "run", mcap_tmp, PLANNER, timeout=timeout,
                                     metadata={"scenario": name, "planner": PLANNER, "golden": "1"})
            expected = expected_record(name, scenario, mcap_tmp, session)
            size = mcap_tmp.stat().st_size
            if size > MAX_BYTES:
                raise RuntimeError(f"{name}: recording is {size} bytes, over the {MAX_BYTES} limit")
            os.replace(mcap_tmp, out_dir / f"{name}.mcap")
        path = out_dir / f"{name}.expected.json"
        path.write_text(json.dumps(expected, indent=1) + "\n", encoding="utf-8")
        summary[name] = {"bytes": size, "ticks": expected["ticks"], "outcome": expected["outcome"],
                         "messages": session["recorder"]["written"], "dropped": session["recorder"]["dropped"]}
    return summary


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--out", default="recordings", help="directory (default recordings)")
    parser.add_argument("names", nargs="*", metavar="NAME", help=f"goldens to regenerate (default all: {', '.join(GOLDENS)})")
    parser.add_argument("--timeout", type=float, default=120.0, help="wall-clock limit per session, s")
    return parser


def run(args: argparse.Namespace) -> int:
    names = known_names(args.names, GOLDENS, "golden", "NAME")
    summary = regenerate(Path(args.out), names or None, args.timeout)
    sys.stdout.write(json.dumps(summary) + "\n")
    return 0
