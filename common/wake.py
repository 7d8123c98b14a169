"""How a node loop sleeps and is woken, and the rule that no Zenoh call is made on a Zenoh
callback's thread (common.bus, common.presence).

``Wake``: the flag the loop sleeps on. ``Alarm``: the thread that ends a timed wait on a Zenoh
channel and makes the kick a callback asks for. ``callback`` wraps every flexform Zenoh
callback; ``no_zenoh_here(what)`` is called before every Zenoh call flexform makes and raises
``ZenohOnCallbackThread`` on a callback's thread (the Zenoh docs forbid it: a call there can
deadlock the session). Every such attempt is also kept in ``VIOLATIONS`` (thread, what), which
the tests read.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections.abc import Callable

_local = threading.local()
VIOLATIONS: list[tuple[str, str]] = []  # (thread name, what): Zenoh calls tried on a callback thread


class ZenohOnCallbackThread(RuntimeError):
    pass


def callback(fn: Callable) -> Callable:
    """Mark fn as a Zenoh callback: while it runs, its thread may not make Zenoh calls."""
    @functools.wraps(fn)
    def run(*args):
        _local.inside = True
        try:
            return fn(*args)
        finally:
            _local.inside = False
    return run


def in_callback() -> bool:
    return getattr(_local, "inside", False)


def no_zenoh_here(what: str) -> None:
    """Before a Zenoh call: raise (and record) if this thread is running a Zenoh callback."""
    if getattr(_local, "inside", False):
        VIOLATIONS.append((threading.current_thread().name, what))
        raise ZenohOnCallbackThread(f"Zenoh call {what!r} on a Zenoh callback thread")


class Wake:
    """A flag the node loop sleeps on until Zenoh's thread (or a signal) raises it.

    threading.Event's semantics on one bare lock (held = not raised): raising and sleeping
    are single C calls, where Event runs a Condition in Python on both threads. A small
    gain (paper-s1 lockstep, 3 alternating pairs: 3.07/3.04/3.06 -> 3.07/3.11/3.09), on
    every message every node receives.
    """

    __slots__ = ("_lock",)

    def __init__(self):
        self._lock = threading.Lock()
        self._lock.acquire()

    def set(self) -> bool:
        """Raise the flag; True if this call raised it (it was lowered)."""
        try:
            self._lock.release()
            return True
        except RuntimeError:  # already raised
            return False

    def clear(self) -> None:
        self._lock.acquire(blocking=False)

    def is_set(self) -> bool:
        return not self._lock.locked()

    def wait(self, timeout: float | None = None) -> bool:
        """Sleep until raised or timeout s (None: forever); True if raised. Stays raised."""
        if not self._lock.acquire(timeout=-1 if timeout is None else max(timeout, 0.0)):
            return False
        self.set()
        return True


class Alarm:
    """Raises the bus's wake flag when a timed wait on a Zenoh channel runs out, and kicks
    that channel for the Zenoh callbacks (which may not make the Zenoh call themselves).

    A loop blocked in a Zenoh channel's ``recv`` (the bus's waker, see ``Bus.subscribe``)
    has no timeout of its own; this thread gives it one. ``arm(due)`` before blocking,
    ``disarm()`` after. The thread is only woken when a wait ends sooner than the one it
    sleeps for: a lockstep loop arming ever later deadlines costs it one wake-up per
    deadline, not one per wait.
    """

    def __init__(self, fire: Callable[[], object], kick: Callable[[], object] | None = None):
        self._fire = fire  # the wait ran out
        self._kick = kick  # kick(): asked for by a Zenoh callback (it may not make Zenoh calls)
        self._cond = threading.Condition(threading.Lock())
        self._due = math.inf  # monotonic s at which the current wait ends
        self._target = math.inf  # when the thread wakes next
        self._kicks = False  # a kick is pending
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="flexform-alarm", daemon=True)
        self._thread.start()

    def arm(self, due: float) -> None:
        with self._cond:
            self._due = due
            if due < self._target:
                self._cond.notify()

    def kick(self) -> None:
        """Make the thread call kick() now (from a Zenoh callback: the Zenoh call is made here)."""
        with self._cond:
            self._kicks = True
            self._cond.notify()

    def disarm(self) -> None:
        self._due = math.inf  # a stale fire only costs the loop one empty poll

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=1.0)

    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                if self._kicks:
                    self._kicks = False
                    self._kick()
                    continue
                left = self._due - time.monotonic()
                if left <= 0:
                    self._due = math.inf
                    self._fire()
                    continue
                self._target = self._due
                self._cond.wait(None if left == math.inf else left)
                self._target = math.inf
