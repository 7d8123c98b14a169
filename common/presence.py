"""Presence of services from their liveliness tokens alive/<service> (common.bus)."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from typing import TYPE_CHECKING

import zenoh

if TYPE_CHECKING:
    from common.bus import Bus


class AliveWatch:
    """Presence of services from their liveliness tokens (history included)."""

    def __init__(self, bus: Bus, pattern: str):
        self._bus = bus
        self._prefix = bus.topics.alive("x")[:-1]
        self._events: deque[tuple[str, bool]] = deque()
        self._alive: set[str] = set()
        if "/" in pattern:
            raise ValueError(f"alive pattern {pattern!r} must be one key chunk")
        if pattern != "*" and "$*" not in pattern:
            pattern = pattern.replace("*", "$*")  # Zenoh spells a wildcard inside a chunk "$*"
        self._sub = bus.session.liveliness().declare_subscriber(
            self._prefix + pattern, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        service = str(sample.key_expr)[len(self._prefix):]
        self._events.append((service, sample.kind == zenoh.SampleKind.PUT))
        self._bus._presence.set()
        self._bus._raise()

    def poll(self) -> list[tuple[str, bool]]:
        """Changes since the last poll as (service, present), oldest first."""
        changes = []
        while self._events:
            service, present = self._events.popleft()
            (self._alive.add if present else self._alive.discard)(service)
            changes.append((service, present))
        return changes

    @property
    def alive(self) -> frozenset[str]:
        self.poll()
        return frozenset(self._alive)

    def wait_for(self, services: Iterable[str], timeout: float, present: bool = True) -> bool:
        """Wait until every service is present (or, present=False, gone); False on timeout."""
        wanted = set(services)
        done = (lambda: wanted <= self.alive) if present else (lambda: not wanted & self.alive)
        # Not cut short by a stop request: a stopping supervisor waits for its children to go.
        return bool(self._bus._wait(lambda: done() or [], timeout, announce=False, stoppable=False,
                                    presence=False))

    def undeclare(self) -> None:
        self._sub.undeclare()
