"""A slow peer for the fault tests: the real local-planner node whose planner takes ``--delay`` s
longer per step (a sleep before the real core's step), so the stack meets a planner slower than
its tick without any change to the services.

``python tests/slow_planner.py --delay 0.15 [local-planner flags]``
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.local_planner import node, registry  # noqa: E402
from shared.bus import Bus, options_from_args, resolve_timing_alias  # noqa: E402
from shared.node import stop_event  # noqa: E402


class Slow:
    """A planner core that sleeps ``delay`` s before each step of ``inner``."""

    def __init__(self, inner, delay: float):
        self.inner, self.delay = inner, delay
        self.name = inner.name

    def reset(self) -> None:
        self.inner.reset()

    def step(self, view):
        time.sleep(self.delay)  # the slowness is what the tests that run this planner test
        return self.inner.step(view)


def main() -> int:
    parser = node.build_parser("slow-planner")
    parser.add_argument("--delay", type=float, required=True, help="extra seconds per planner step")
    args = parser.parse_args()
    logging.basicConfig(level="WARNING", format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    resolve_timing_alias(args)
    planner = Slow(registry.make(args.planner), args.delay)
    stop = stop_event()
    with Bus.open(options_from_args(args)) as bus:
        return node.LocalPlannerNode(bus, planner, args.robot, args.timing, args.dt, stop,
                                     wait_for_pedestrians=not args.no_pedestrians, max_speed=args.max_speed,
                                     max_omega=args.max_omega, wait_for_path=args.path).run()


if __name__ == "__main__":
    sys.exit(main())
