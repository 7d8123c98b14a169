"""What every service process shares: its command line, logging, stats file.

A node is `python -m services.<name> --scenario S --ns NS [--seed N] [--realtime]`;
the supervisor passes the Zenoh endpoints in FLEXFORM_ZENOH_CONNECT and the run
folder in FLEXFORM_RUN_DIR. Bad arguments or a bad scenario: one line, exit 2.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import logging
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from common.config import ConfigError, Scenario, load_scenario

ENV_RUN_DIR = "FLEXFORM_RUN_DIR"
ENV_PROFILE = "FLEXFORM_PROFILE"  # a folder: each node writes <service module>-<pid>.prof there
ENV_RT_PRIORITY = "FLEXFORM_RT_PRIORITY"  # 1..99: run under SCHED_RR (the stack's rt_priority)
EXIT_BAD_INPUT = 2
SCHED = "normal"  # this process's scheduling, as set by run(): "normal", "rr:<p>" or why not


def set_rt_priority(pid: int, prio: int) -> str:
    """Put process pid (0: this one) under SCHED_RR at prio; returns "rr:<prio>" or why not.

    Round-robin rather than FIFO: nodes at the same priority still share a core by time
    slices if one of them computes for long (a node importing at start-up, a runaway loop).
    Threads the process starts later (Zenoh's too) inherit the policy; threads that already
    exist keep theirs, so call it before any are started. Without the privilege (root,
    CAP_SYS_NICE or an rtprio limit, `ulimit -r`) the process stays at normal priority.
    """
    if not hasattr(os, "sched_setscheduler"):  # macOS, Windows
        return "normal (no SCHED_RR on this OS)"
    try:
        os.sched_setscheduler(pid, os.SCHED_RR, os.sched_param(prio))
    except OSError as e:
        return f"normal (SCHED_RR {prio} refused: {e.strerror})"
    return f"rr:{prio}"


CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


class CpuLatency:
    """A Linux PM QoS request: idle cores wake within ``us`` microseconds while it is held.

    Idle cores of a VM halt, and waking one for a message costs ~100-200 us (measured here:
    a two-process Zenoh round trip 440 us with halting cores, 98 us with the request at 0);
    a request of 0 keeps idle cores polling instead. It is the process's open file: it ends
    when closed or when the process dies, so it never outlives the run. Needs write access to
    /dev/cpu_dma_latency (root); without it, or off Linux, nothing is held and ``state`` says why.
    """

    def __init__(self, us: int | None, device: str = CPU_LATENCY_DEVICE):
        self._fd: int | None = None
        if us is None:
            self.state = "not requested"
            return
        try:
            fd = os.open(device, os.O_WRONLY)
        except OSError as e:
            self.state = f"not held ({device}: {e.strerror})"
            return
        try:
            os.write(fd, int(us).to_bytes(4, sys.byteorder, signed=True))
        except OSError as e:
            os.close(fd)
            self.state = f"not held ({device}: {e.strerror})"
            return
        self._fd, self.state = fd, f"{int(us)} us"

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def apply_rt_priority(value: str | None) -> str:
    """This process under SCHED_RR at priority ``value`` (1..99, $FLEXFORM_RT_PRIORITY);
    "normal" if unset. ValueError if value is not an integer in 1..99."""
    if not value:
        return "normal"
    try:
        prio = int(value)
    except ValueError:
        prio = 0
    if not 1 <= prio <= 99:
        raise ValueError(f"{ENV_RT_PRIORITY}={value!r}: expected an integer priority in 1..99")
    return set_rt_priority(0, prio)


def run(module: str, name: str) -> NoReturn:
    """A service's ``__main__``: import ``module`` and exit with its main()'s code; under
    cProfile if FLEXFORM_PROFILE is set. Importing here, after the USR1 handler, lets a
    node stuck while importing still say where.

    ``FLEXFORM_PROFILE=/tmp/prof flexform up paper-s1`` profiles every node of a run;
    read one with ``python -m pstats /tmp/prof/driver-1234.prof``.
    """
    # `kill -USR1 PID`: every thread's Python stack into the node's log (the supervisor does it
    # to a node that is not ready in time or whose run stalled)
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    global SCHED
    try:
        SCHED = apply_rt_priority(os.environ.get(ENV_RT_PRIORITY))
    except ValueError as e:
        sys.stderr.write(f"{name}: error: {e}\n")
        sys.exit(EXIT_BAD_INPUT)
    import importlib

    main: Callable[[], int] = importlib.import_module(module).main
    folder = os.environ.get(ENV_PROFILE)
    if not folder:
        sys.exit(main())
    import cProfile

    prof = cProfile.Profile()
    prof.enable()
    try:
        rc = main()
    finally:
        prof.disable()
        Path(folder).mkdir(parents=True, exist_ok=True)
        prof.dump_stats(Path(folder) / f"{name}-{os.getpid()}.prof")
    sys.exit(rc)


class NodeArgs(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(EXIT_BAD_INPUT)


def node_parser(prog: str) -> argparse.ArgumentParser:
    p = NodeArgs(prog=prog)
    p.add_argument("--scenario", required=True, help="scenario name or .toml path")
    p.add_argument("--ns", default="default", help="stack namespace (keys under flexform/<ns>/)")
    p.add_argument("--seed", type=int, help="seed (default: the scenario's)")
    p.add_argument("--realtime", action="store_true", help="wall-clock mode (default lockstep)")
    p.add_argument("--ready-timeout", type=float, default=60.0,
                   help="lockstep: wall seconds to wait for the other participants before tick 0")
    # Generous: a dead participant is noticed at once (its liveliness token goes); the deadline
    # only catches a live but stuck one, and must not fire on a merely slow, loaded machine,
    # or a lockstep run stops being reproducible (measured: 2 s fired at load 8 on 2 cores).
    p.add_argument("--deadline", type=float, default=10.0,
                   help="lockstep: wall seconds to wait for a live participant before treating it as absent")
    return p


def setup_logging(service: str) -> logging.Logger:
    """One line per event, service first, key=value (the supervisor keeps the file)."""
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s service={service} level=%(levelname)s %(message)s")
    log = logging.getLogger(f"flexform.{service}")
    (log.warning if SCHED.startswith("normal (") else log.info)("event=sched policy=%r", SCHED)
    return log


def load_or_exit(args: argparse.Namespace, service: str) -> Scenario:
    try:
        sc = load_scenario(args.scenario)
    except ConfigError as e:
        sys.stderr.write(f"{service}: error: {e}\n")
        sys.exit(EXIT_BAD_INPUT)
    if args.seed is not None:
        sc = sc.replace(seed=args.seed)
    return sc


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
        data = {**build(), "cpu_s": round(time.process_time(), 3), "pid": os.getpid(), "sched": SCHED}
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
    """One-way latencies per hop (receive wall time - the message's stamp_ns), in ms.

    Every process stamps with the same wall clock on one machine, so these are true
    one-way delays there; across machines they include the clock offset.
    """

    def __init__(self, keep: int = 20000):
        self.keep = keep
        self.samples: dict[str, Window] = {}

    def add(self, hop: str, stamp_ns: int) -> None:
        w = self.samples.get(hop)
        if w is None:
            w = self.samples[hop] = Window(self.keep)
        w.append((time.time_ns() - stamp_ns) / 1e6)

    def summary(self) -> dict[str, dict]:
        return {hop: w.percentiles(digits=4) for hop, w in self.samples.items()}
