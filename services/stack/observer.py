"""The launcher's view of a running episode: the robot's outcome event and the services' notices.

:class:`EpisodeObserver` follows ``socnav/<robot>/events`` and ``events/<service>`` as a client of
the stack's router, on a thread of its own that retries until the router (maybe on another host)
is reachable, so ``socnav launch`` can end a run whose clock node runs elsewhere and print what
happened. It only reads: nothing it does changes the episode.
"""

from __future__ import annotations

import threading
from typing import Callable

from shared import keys


class EpisodeObserver:
    """Follow one robot's events with the given :class:`shared.bus.ZenohOptions`; ``say`` gets one
    line per event. :attr:`outcome` is the first outcome heard; :attr:`seen` is set with it."""

    def __init__(self, options, robot: str, say: Callable[[str], None]):
        self.options, self.robot, self.say = options, robot, say
        self.outcome: str | None = None
        self.seen = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._observe, name="launch-observer", daemon=True)
        self._thread.start()

    def _observe(self) -> None:
        from shared.bus import Bus
        from shared.messages import EpisodeEvent, Notice

        def on_event(_key: str, event: EpisodeEvent) -> None:
            if event.kind == "started":
                self.say(f"episode {event.scenario} started")
                return
            if self.outcome is None:
                self.outcome = event.kind
                self.say(f"episode {event.scenario}: {event.kind}" + (f" ({event.detail})" if event.detail else ""))
                self.seen.set()

        def on_notice(_key: str, notice: Notice) -> None:
            self.say(f"{notice.service}: {notice.kind}" + (f" ({notice.detail})" if notice.detail else ""))

        while not self._stop.is_set():
            try:
                bus = Bus.open(self.options)
            except Exception:  # noqa: BLE001 - the router (maybe on another host) is not up yet
                self._stop.wait(0.5)
                continue
            with bus:
                robot_keys = keys.RobotKeys(self.robot)
                bus.subscribe(robot_keys.events, EpisodeEvent, on_event)
                bus.subscribe(robot_keys.notices, Notice, on_notice)
                self._stop.wait()
            return

    def stop(self) -> None:
        """Close the observer's session before the process ends (a session closed by the
        interpreter's exit can abort it)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
