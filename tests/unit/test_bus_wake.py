"""common.bus.Wake: threading.Event's semantics on one lock (the node loop's sleep)."""

import threading
import time

from common.bus import Wake


def test_raised_stays_raised_until_cleared():
    w = Wake()
    assert not w.is_set() and w.wait(0.0) is False
    w.set()
    w.set()  # raising twice is one raise
    assert w.is_set() and w.wait(0.0) is True and w.wait(None) is True  # waiting does not lower it
    w.clear()
    w.clear()
    assert not w.is_set() and w.wait(0.01) is False


def test_wait_times_out_then_wakes_on_another_threads_raise():
    w = Wake()
    t0 = time.monotonic()
    assert w.wait(0.05) is False
    assert time.monotonic() - t0 >= 0.04
    threading.Timer(0.05, w.set).start()
    t0 = time.monotonic()
    assert w.wait(5.0) is True
    assert time.monotonic() - t0 < 2.0


def test_a_raise_racing_the_waiter_is_never_lost():
    w = Wake()
    for _ in range(200):
        w.clear()
        t = threading.Thread(target=w.set)
        t.start()
        assert w.wait(5.0) is True
        t.join()
        assert w.is_set()
