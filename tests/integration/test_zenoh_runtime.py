"""Zenoh's thread pools in a flexform process: acceptor and network work handed to the
receive runtime (common.zenoh_conf.RUNTIME), unless ZENOH_RUNTIME says otherwise."""

import os
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from .stack_util import ROOT

pytestmark = [pytest.mark.timeout(60),
              pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="thread names from /proc")]

# Zenoh names its threads once they start, a moment after the session opens (a one-shot
# snapshot taken at once saw only ['app-', 'python'] on a busy machine): wait for the first
# runtime thread, then take the union of the names over the next 0.5 s.
CHILD = """
import os, sys, time
from common.bus import Bus

def names():
    out = set()
    for t in os.listdir("/proc/self/task"):
        try:
            out.add(open(f"/proc/self/task/{t}/comm").read().strip().rstrip("0123456789"))
        except OSError:  # a thread that ended meanwhile
            pass
    return out

with Bus("probe", sys.argv[1], listen=["tcp/127.0.0.1:0"], connect=[]) as bus:
    seen, deadline = names(), time.monotonic() + 20
    while not seen & {"rx-", "acc-", "net-"} and time.monotonic() < deadline:
        time.sleep(0.02)
        seen |= names()
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        time.sleep(0.02)
        seen |= names()
    print(os.environ["ZENOH_RUNTIME"], sorted(seen))
"""


def threads(env: dict) -> str:
    return subprocess.run([sys.executable, "-c", CHILD, f"t-rt-{uuid.uuid4().hex[:8]}"], cwd=ROOT, env=env,
                          capture_output=True, text=True, check=True, timeout=50).stdout


def test_acceptor_and_network_threads_are_handed_to_the_receive_runtime():
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    out = threads(env)
    assert out.startswith("(acc: (handover: rx), net: (handover: rx))")
    assert "'rx-'" in out and "'acc-'" not in out and "'net-'" not in out


def test_a_runtime_set_by_the_user_wins():
    out = threads({**os.environ, "ZENOH_RUNTIME": "(rx: (worker_threads: 1))"})
    assert out.startswith("(rx: (worker_threads: 1))")
    assert "'acc-'" in out or "'net-'" in out  # not handed over
