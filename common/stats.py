"""What a node measures and reports: latency rings and histograms, per-hop latencies, stream
digests, and <run>/stats/<service>.json."""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from common import sched
from common.env import ENV_RUN_DIR


class StatsFile:
    """<run>/stats/<service>.json, rewritten at most once a second and at exit.

    How the supervisor learns a node's counters (rejected messages, latencies)
    without a control channel; a kill -9 loses at most the last second.
    """

    def __init__(self, service: str, period: float = 1.0):
        run = os.environ.get(ENV_RUN_DIR)
        self.path = Path(run) / "stats" / f"{service}.json" if run else None
        self.period, self.last = period, 0.0

    def write(self, build: Callable[[], dict[str, Any]], force: bool = False) -> None:
        """build() -> the counters; called only when a write is due (it may be costly: percentiles)."""
        now = time.monotonic()
        if self.path is None or (not force and now - self.last < self.period):
            return
        self.last = now
        data = {**build(), "cpu_s": round(time.process_time(), 3), "pid": os.getpid(), "sched": sched.CURRENT}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data))
        tmp.replace(self.path)


def fault_counts(bus) -> dict:
    """The bus's fault-layer counters per key ({} before the layer exists or when idle)."""
    return dict(getattr(bus, "fault_counts", None) or {})


class Window:
    """The last `keep` samples of a float series in a preallocated ring, for percentiles.

    Nodes append one per message and summarise once a second (StatsFile): a ring costs
    no conversion at summary time, and p50 and p99 come from one sort (measured, 2 hops x
    20000 samples: 2.0 ms a summary as deques with np.percentile, 0.15 ms now), which
    matters because a node's summary delays its part of the control chain while it runs.
    """

    def __init__(self, keep: int = 20000):
        import numpy as np

        self._a = np.empty(keep)
        self._keep, self._n = keep, 0

    def append(self, x: float) -> None:
        self._a[self._n % self._keep] = x
        self._n += 1

    def __len__(self) -> int:
        return min(self._n, self._keep)

    def values(self):
        """The samples kept (a view, in ring order: fine for percentiles)."""
        return self._a[:len(self)]

    def percentiles(self, digits: int | None = None) -> dict:
        """{"p50", "p99", "n"}: None for both percentiles when empty."""
        import numpy as np

        n = len(self)
        if not n:
            return {"p50": None, "p99": None, "n": 0}
        a = np.sort(self.values())  # a sort beats np.percentile's partition here (82 vs 300 us)
        p50, p99 = (_linear(a, q) for q in (0.50, 0.99))
        if digits is not None:
            p50, p99 = round(p50, digits), round(p99, digits)
        return {"p50": p50, "p99": p99, "n": n}


class Histogram:
    """A non-negative ms series in fixed bins: O(1) a sample, percentiles over the whole run.

    Percentiles are the upper edge of the bin that holds them (``bin_ms`` resolution), never
    above the largest sample; samples past ``top_ms`` share the last bin (max stays exact).
    """

    def __init__(self, bin_ms: float = 0.05, top_ms: float = 50.0):
        self.bin_ms = bin_ms
        self.counts = [0] * (int(round(top_ms / bin_ms)) + 1)
        self.n, self.max = 0, 0.0

    def add(self, ms: float) -> None:
        ms = max(ms, 0.0)
        self.n += 1
        self.max = max(self.max, ms)
        self.counts[min(int(ms / self.bin_ms), len(self.counts) - 1)] += 1

    def summary(self) -> dict:
        """{"p50", "p99", "max", "n"} in ms (None when empty)."""
        if not self.n:
            return {"p50": None, "p99": None, "max": None, "n": 0}

        def q(p: float) -> float:
            want, acc = p * self.n, 0
            for i, c in enumerate(self.counts):
                acc += c
                if acc >= want:
                    return round(min((i + 1) * self.bin_ms, self.max), 3)
            return round(self.max, 3)

        return {"p50": q(0.50), "p99": q(0.99), "max": round(self.max, 3), "n": self.n}


def _linear(a, q: float) -> float:
    """The q-quantile of sorted a, interpolated as np.percentile's default ("linear")."""
    pos = q * (len(a) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(a) - 1)
    return float(a[lo] + (a[hi] - a[lo]) * (pos - lo))


class Hops:
    """One-way latencies per hop (receive wall time - the message's stamp_ns), in ms, and the
    longest wall time between two arrivals on one key of the hop (``gap_max_ms``: a lost link
    or a partition shows there).

    Every process stamps with the same wall clock on one machine, so these are true
    one-way delays there; across machines they include the clock offset.
    """

    def __init__(self, keep: int = 20000):
        self.keep = keep
        self.samples: dict[str, Window] = {}
        self.last_ns: dict[str, int] = {}  # key -> wall time of its last arrival
        self.gap_ns: dict[str, int] = {}  # hop -> longest gap on one of its keys

    def add(self, hop: str, stamp_ns: int, key: str) -> None:
        w = self.samples.get(hop)
        if w is None:
            w = self.samples[hop] = Window(self.keep)
        now = time.time_ns()
        w.append((now - stamp_ns) / 1e6)
        last = self.last_ns.get(key)
        if last is not None and now - last > self.gap_ns.get(hop, 0):
            self.gap_ns[hop] = now - last
        self.last_ns[key] = now

    def summary(self) -> dict[str, dict]:
        return {hop: {**w.percentiles(digits=4), "gap_max_ms": round(self.gap_ns.get(hop, 0) / 1e6, 1)}
                for hop, w in self.samples.items()}


class DigestChain:
    """Running sha256 over repr(entry) of one stream, with its hexdigest after each entry.

    Only the checkpoints of the last `keep` entries are ever read, once, at exit (the
    supervisor compares runs up to their common end tick). So an entry stays raw while
    it is in that window and is hashed as it leaves; `checkpoints()` replays the window.
    Same values as hashing every entry at once, without a hexdigest per tick.
    """

    def __init__(self, keep: int):
        self.keep = keep
        self._before = hashlib.sha256()  # every entry older than the window
        self._window: deque[tuple[int, tuple]] = deque()  # (tick, entry), oldest first

    def add(self, tick: int, entry: tuple) -> None:
        window = self._window
        window.append((tick, entry))
        if len(window) > self.keep:
            self._before.update(repr(window.popleft()[1]).encode())

    def checkpoints(self) -> dict[int, str]:
        """tick -> hexdigest of the stream up to that tick's entry (its last, if several)."""
        h, out = self._before.copy(), {}
        for tick, entry in self._window:
            h.update(repr(entry).encode())
            out[tick] = h.hexdigest()
        return out
