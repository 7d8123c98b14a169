"""Real-time scheduling of a node (SCHED_RR) and the CPU latency request of a run.

``CURRENT`` is this process's scheduling once ``common.node.run`` has applied it: "normal",
"rr:<p>" or why not (in every stats file and in the node's log).
"""

from __future__ import annotations

import os
import sys

from common.env import ENV_RT_PRIORITY

CURRENT = "normal"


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
