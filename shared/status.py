"""A service's input counters on its status key: what each subscription received, decoded and
refused (by ``DecodeError.kind``), published as a :class:`ServiceStatus` on
``socnav/status/<service>`` every ``period`` s and logged whenever a rejection count grew, so
every refused payload is counted both on the bus and in the log (the per-payload warnings of
``shared.bus`` are rate-limited; these totals are not)."""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

from shared import keys
from shared.bus import STREAM, Bus
from shared.messages import MAX_TEXT, REJECTION_KINDS, InputStatus, Rejections, ServiceStatus

log = logging.getLogger("socnav.status")

STATUS_PERIOD = 1.0

Extra = Callable[[], list[InputStatus]]


def subscriber_inputs(bus: Bus) -> list[InputStatus]:
    """The counters of every typed subscriber of ``bus``."""
    inputs = []
    for subscriber in bus.subscribers():
        stats = subscriber.stats
        inputs.append(InputStatus(key=subscriber.key_expr, received=stats.received, decoded=stats.decoded,
                                  rejected=stats.dropped, handler_errors=stats.handler_errors,
                                  rejections=rejections(dict(stats.rejected))))
    return inputs


def rejections(counts: dict[str, int]) -> tuple[Rejections, ...]:
    """Counts by kind, in REJECTION_KINDS order, zeros left out."""
    return tuple(Rejections(kind=kind, count=counts[kind]) for kind in REJECTION_KINDS if counts.get(kind))


class StatusReporter:
    """Publishes one service's counters every ``period`` s from a thread of its own, and once more
    on :meth:`close`. ``extra`` adds inputs that are not typed subscribers (the recorder's);
    ``error`` says what stopped the service's work, if anything."""

    def __init__(self, bus: Bus, service: str, robot: str = keys.DEFAULT_ROBOT, *,
                 period: float = STATUS_PERIOD, extra: Extra | None = None, stamp: Callable[[], float] | None = None,
                 error: Callable[[], str] | None = None):
        self.service = service
        self.key = keys.RobotKeys(robot).status(service)
        self._bus, self._period, self._extra = bus, period, extra
        self._stamp = stamp or (lambda: 0.0)
        self._error = error or (lambda: "")
        self._publisher = bus.publisher(self.key, ServiceStatus, STREAM)
        self._logged: dict[str, tuple] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"{service}-status", daemon=True)
        self._thread.start()

    def snapshot(self) -> ServiceStatus:
        inputs = subscriber_inputs(self._bus) + (self._extra() if self._extra else [])
        return ServiceStatus(stamp=max(0.0, float(self._stamp())), seq=self._publisher.next_seq(),
                             service=self.service, inputs=tuple(inputs), error=self._error()[:MAX_TEXT])

    def publish(self) -> ServiceStatus:
        status = self.snapshot()
        for item in status.inputs:  # logged first: a reader of the status finds its totals in the log
            counts = (item.rejected, item.handler_errors)
            if counts != self._logged.get(item.key, (0, 0)):
                self._logged[item.key] = counts
                kinds = ", ".join(f"{r.kind} {r.count}" for r in item.rejections) or "none"
                log.warning("%s: %s rejected %d of %d payloads (%s), %d handler errors", self.service, item.key,
                            item.rejected, item.received, kinds, item.handler_errors)
        self._publisher.put(status)
        return status

    def _loop(self) -> None:
        next_at = time.monotonic()
        while not self._stop.wait(max(0.0, next_at - time.monotonic())):
            next_at += self._period
            if self._bus.session.is_closed():
                return
            try:
                self.publish()
            except Exception:  # noqa: BLE001 - a closing session must not kill the service
                if not (self._stop.is_set() or self._bus.session.is_closed()):
                    log.exception("%s: cannot publish the status", self.service)

    def close(self) -> ServiceStatus | None:
        """Stop the thread and publish the final counters (None if the session is gone)."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        try:
            return self.publish()
        except Exception:  # noqa: BLE001 - best effort on shutdown
            return None
