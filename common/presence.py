"""Presence of services from their liveliness tokens alive/<service> (used by common.bus)."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable

import zenoh

from common.wake import callback


class AliveWatch:
    """Presence of services from their liveliness tokens (history included).

    ``on_change()`` is called on Zenoh's callback thread when a token comes or goes (it may make
    no Zenoh call); ``wait(done, timeout)`` is how the owner blocks until done() holds (the
    bus's loop sleep, so a presence change wakes it).
    """

    def __init__(self, session, prefix: str, pattern: str, on_change: Callable[[], object],
                 wait: Callable[[Callable[[], bool], float], object]):
        self._prefix, self._on_change, self._wait = prefix, on_change, wait
        self._events: deque[tuple[str, bool]] = deque()
        self._alive: set[str] = set()
        self.gone: dict[str, int] = {}  # how often each service's token went (a stop, a lost link)
        if "/" in pattern:
            raise ValueError(f"alive pattern {pattern!r} must be one key chunk")
        if pattern != "*" and "$*" not in pattern:
            pattern = pattern.replace("*", "$*")  # Zenoh spells a wildcard inside a chunk "$*"
        self._sub = session.liveliness().declare_subscriber(prefix + pattern, callback(self._on_sample),
                                                            history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        service = str(sample.key_expr)[len(self._prefix):]
        self._events.append((service, sample.kind == zenoh.SampleKind.PUT))
        self._on_change()

    def poll(self) -> list[tuple[str, bool]]:
        """Changes since the last poll as (service, present), oldest first."""
        changes = []
        while self._events:
            service, present = self._events.popleft()
            if not present and service in self._alive:
                self.gone[service] = self.gone.get(service, 0) + 1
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
        return bool(self._wait(done, timeout))

    def undeclare(self) -> None:
        self._sub.undeclare()
