"""The ``socnav`` command: one subcommand per service and tool.

Each subcommand lives in its own module exposing ``build_parser(prog) -> ArgumentParser`` and
``run(args) -> int``; modules are imported only when their command runs, so ``socnav --help`` is
fast and a service does not pay for another's imports (torch, pymunk).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from shared.cli import CommandParser
from shared.errors import SocnavError

COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("services.sim.node", "Robotino simulator service (pymunk), realtime or lockstep"),
    "pedestrians": ("services.pedestrians.node", "Social Force Model pedestrian service"),
    "local-planner": ("services.local_planner.node", "local planner service (sfm expert, ...)"),
    "global-planner": ("services.global_planner.node", "global planner service (CNP with mode selection, ...)"),
    "demo": ("services.tools.demo_cmd", "the whole stack as services (CNP planners, SFM fallback, recorder) on one scenario"),
    "planners": ("services.tools.planners_cmd", "every planner by name: the navigators first, then local and global planners"),
    "run": ("services.tools.run_cmd", "run one episode in one process or as services"),
    "compare": ("services.tools.compare_cmd", "several planners on one scenario, drawn on one figure"),
    "evaluate": ("services.tools.evaluate_cmd", "run a scenario suite and write results.json"),
    "report": ("services.tools.report_cmd", "compare planners across results files: table (Markdown, CSV) with intervals, plots"),
    "bench": ("services.tools.bench_cmd", "benchmarks (sim speed, ...)"),
    "collect": ("services.tools.collect_cmd", "SFM expert demonstrations as a training dataset"),
    "scenarios": ("services.tools.scenarios_cmd", "generate and validate scenario files"),
    "bus": ("services.tools.bus_cmd", "inspect the Zenoh bus: echo decoded messages, list live services"),
    "recorder": ("services.recorder.node", "record the bus (socnav/**) into an MCAP file"),
    "replay": ("services.recorder.replay", "republish an MCAP recording on the bus with its original timing"),
    "recover": ("services.recorder.recover", "rewrite a recording cut short (power loss, full disk) as a complete MCAP file"),
    "export": ("services.tools.export_cmd", "export a recording: with Foxglove channels (--foxglove), as a ROS 2 bag (--ros2)"),
    "view": ("services.tools.view_cmd", "the running bus live in Foxglove (its WebSocket protocol)"),
    "demos-from-recordings": ("services.tools.demos_cmd", "turn recordings into a demonstration dataset (.npz)"),
    "goldens": ("services.stack.goldens", "regenerate the golden recorded sessions in recordings/"),
    "train": ("services.tools.train_cmd", "train a planner model (global, local, ffnn-global, ffnn-local) from demonstrations"),
    "evaluate-global": ("services.tools.evaluate_global_cmd", "global planners on a suite: collision-free rate, endpoint error, figure"),
    "models": ("services.tools.models_cmd", "rebuild the shipped model weights from scratch (collect + train)"),
    "router": ("services.tools.router_cmd", "a Zenoh router (the hub every node of a stack connects to)"),
    "stack": ("services.tools.stack_cmd", "stack files (deploy/stacks): check one, draw its dataflow, generate docker compose"),
    "compose": ("services.stack.compose", "several services in one process on one Zenoh session (a component container)"),
    "launch": ("services.tools.launch_cmd", "a stack file's nodes as local processes: prefixed logs, restarts, exit status = outcome"),
    "certs": ("services.tools.certs_cmd", "make a CA and one certificate per service for the secure profile (deploy/secure)"),
    "fuzz": ("services.tools.fuzz_cmd", "hostile payloads on every key the services read, seeded; prints what each must refuse"),
}


def _top_parser() -> argparse.ArgumentParser:
    width = max(len(name) for name in COMMANDS)
    listing = "\n".join(f"  {name:<{width}}  {summary}" for name, (_, summary) in COMMANDS.items())
    parser = CommandParser(
        prog="socnav",
        description="Social navigation learned from demonstrations, as Zenoh services.",
        epilog=f"commands:\n{listing}\n\nRun 'socnav COMMAND --help' for a command's options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--log-level", default=os.environ.get("SOCNAV_LOG_LEVEL", "INFO"),
                        choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="logging level")
    parser.add_argument("command", choices=sorted(COMMANDS), metavar="COMMAND", help="see below")
    parser.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser


def main(argv: list[str] | None = None) -> int:
    top = _top_parser().parse_args(argv)
    logging.basicConfig(level=top.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    module_name = COMMANDS[top.command][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        print(f"socnav {top.command}: not available in this build", file=sys.stderr)
        return 2
    parser = module.build_parser(f"socnav {top.command}")
    args = parser.parse_args(top.args)
    try:
        return int(module.run(args) or 0)
    except SocnavError as exc:
        print(f"socnav {top.command}: error: {exc}", file=sys.stderr)
        return exc.exit_status
    except KeyboardInterrupt:
        return 130


def entry(argv: list[str] | None = None) -> None:
    """The ``socnav`` program: :func:`main`, then the process ends with its status. Once a command
    has had a Zenoh session, the end skips the interpreter's finalisation
    (:func:`shared.bus.end_process`), which a Zenoh thread still busy in Python can abort."""
    try:
        code = main(argv)
    except SystemExit as exc:
        if "zenoh" not in sys.modules:
            raise
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    if "zenoh" in sys.modules:
        from shared.bus import end_process

        end_process(code)
    sys.exit(code)


if __name__ == "__main__":
    entry()
