"""common.wake.Wake: threading.Event's semantics on one lock (the node loop's sleep), and Alarm."""

import threading
import time

import pytest

from common.wake import Alarm, Wake


def test_raised_stays_raised_until_cleared():
    w = Wake()
    assert not w.is_set() and w.wait(0.0) is False
    assert w.set() is True
    assert w.set() is False  # raising twice is one raise (the second says so: no second kick)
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


# -- Alarm: the timeout of a loop sleeping in a Zenoh channel --------------------------------

class Fired:
    def __init__(self):
        self.at: list[float] = []
        self.event = threading.Event()

    def __call__(self):
        self.at.append(time.monotonic())
        self.event.set()


@pytest.fixture
def alarm():
    """(Alarm, what it fired); the alarm's thread is stopped and joined afterwards."""
    fired = Fired()
    a = Alarm(fired)
    yield a, fired
    a.close()
    assert not a._thread.is_alive()


def test_alarm_fires_once_at_its_deadline(alarm):
    alarm, fired = alarm
    due = time.monotonic() + 0.05
    alarm.arm(due)
    assert fired.event.wait(5.0)
    time.sleep(0.1)
    assert len(fired.at) == 1 and fired.at[0] >= due


def test_a_disarmed_or_rearmed_later_alarm_does_not_fire_early(alarm):
    alarm, fired = alarm
    alarm.arm(time.monotonic() + 0.05)
    alarm.disarm()  # the wait ended sooner (a sample came)
    time.sleep(0.15)
    assert fired.at == []
    alarm.arm(time.monotonic() + 0.05)
    later = time.monotonic() + 0.3
    alarm.arm(later)  # the loop's next wait, armed without waking the thread
    assert fired.event.wait(5.0)
    assert fired.at[0] >= later


def test_an_earlier_deadline_wakes_the_alarm_thread(alarm):
    alarm, fired = alarm
    alarm.arm(time.monotonic() + 60.0)  # the thread sleeps for a minute
    time.sleep(0.05)
    t0 = time.monotonic()
    alarm.arm(t0 + 0.05)
    assert fired.event.wait(5.0)
    assert t0 + 0.05 <= fired.at[0] < t0 + 2.0
