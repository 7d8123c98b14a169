"""No Zenoh call is made on a Zenoh callback's thread (the Zenoh docs forbid it: it can deadlock
the session). common.wake.no_zenoh_here guards every call flexform makes; these tests drive every
path that wakes a node loop from a callback and check nothing was tried there, and that the
guard does catch a call made from a real callback."""

from __future__ import annotations

import threading
import time

from common import wake
from common.bus import Bus
from common.messages import Cmd, State

from .test_bus import WAIT, free_port, wait_until


def cmd(k: int) -> Cmd:
    return Cmd(tick=k, t=0.01 * k, robot=0, u=(0.0, 0.0))


def state(k: int) -> State:
    return State(tick=k, t=0.01 * k, robot=0, p=(0.0, 0.0), v=(0.0, 0.0))


def test_callback_samples_and_presence_wake_a_loop_asleep_in_its_channel_without_a_zenoh_call():
    del wake.VIOLATIONS[:]
    ns, ep = f"t-cb-{time.monotonic_ns() % 10**9}", f"tcp/127.0.0.1:{free_port()}"
    with Bus("rx", ns, listen=[ep]) as rx, Bus("tx", ns, connect=[ep]) as tx:
        rx.subscribe(rx.topics.cmd(0), Cmd, wake=True)  # the loop sleeps in this channel
        rx.subscribe(rx.topics.state(0), State)  # these come through a callback: they kick it
        watch = rx.watch_alive("*")
        rx.announce()
        tx.announce()
        assert watch.wait_for({"tx"}, WAIT)
        pubs = tx.publisher(tx.topics.cmd(0), Cmd), tx.publisher(tx.topics.state(0), State)
        assert all(p.wait_matched(WAIT) for p in pubs)
        got: list[int] = []
        seen = threading.Event()  # the loop saw the late token

        def send():
            for k in range(50):
                time.sleep(0.005)  # pacing, not a wait: most of them come while the loop sleeps
                pubs[1].put(state(k))
            with Bus("late", ns, connect=[ep]) as late:  # a token comes and goes: presence wakes
                late.announce()
                seen.wait(WAIT)  # until the loop has seen it, however late it runs
            pubs[0].put(cmd(0))

        t = threading.Thread(target=send)
        t.start()
        deadline = time.monotonic() + 30
        seen_late = False
        while time.monotonic() < deadline and not (len(got) == 51 and seen_late and not t.is_alive()):
            for d in rx.recv(timeout=0.5):  # each recv sleeps in the cmd channel
                got.append(d.msg.tick)
            seen_late |= "late" in watch.alive
            if seen_late:
                seen.set()
        t.join()
        assert sorted(got) == sorted([*range(50), 0]) and seen_late, (got, seen_late)
    assert wake.VIOLATIONS == []


def test_the_guard_catches_a_zenoh_call_from_a_real_callback():
    del wake.VIOLATIONS[:]
    ns, ep = f"t-cb2-{time.monotonic_ns() % 10**9}", f"tcp/127.0.0.1:{free_port()}"
    with Bus("rx", ns, listen=[ep]) as rx, Bus("tx", ns, connect=[ep]) as tx:
        echo = rx.publisher(rx.topics.state(0), State)
        tried = threading.Event()

        def bad(sample):  # a callback that publishes: what flexform must never do
            tried.set()
            echo.put(state(0))

        sub = rx.session.declare_subscriber(rx.topics.cmd(0), wake.callback(bad))
        try:
            pub = tx.publisher(tx.topics.cmd(0), Cmd)
            assert pub.wait_matched(WAIT)
            pub.put(cmd(0))
            assert tried.wait(WAIT)
            assert wait_until(lambda: wake.VIOLATIONS != [])
        finally:
            sub.undeclare()
    assert [what for _, what in wake.VIOLATIONS] == ["put"]
    assert echo.published == 0  # the guard stopped it before Zenoh
    del wake.VIOLATIONS[:]
