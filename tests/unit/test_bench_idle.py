"""`flexform bench --wait-idle LOAD`: wait for a quiet machine, or say it never was one."""

import subprocess
import sys

import pytest

from tools.bench import wait_idle


class Clock:
    """Fake load average falling by one step per sleep; records the sleeps."""

    def __init__(self, loads):
        self.loads, self.slept = list(loads), []

    def load(self):
        return [self.loads[0], 0.0, 0.0]

    def sleep(self, s):
        self.slept.append(s)
        if len(self.loads) > 1:
            self.loads.pop(0)


def test_waits_until_the_load_falls_to_the_limit(capsys):
    c = Clock([4.2, 3.1, 1.5, 0.9])
    assert wait_idle(1.0, timeout=600, poll=5.0, load=c.load, sleep=c.sleep) is True
    assert c.slept == [5.0, 5.0, 5.0]
    assert "now 4.2" in capsys.readouterr().out


def test_an_idle_machine_or_one_without_load_average_does_not_wait():
    c = Clock([0.3])
    assert wait_idle(1.0, load=c.load, sleep=c.sleep) is True and c.slept == []
    assert wait_idle(1.0, load=lambda: None, sleep=c.sleep) is True and c.slept == []


def test_a_busy_machine_is_measured_anyway_after_the_timeout_and_said(capsys):
    c = Clock([5.0])
    assert wait_idle(1.0, timeout=20, poll=5.0, load=c.load, sleep=c.sleep) is False
    assert c.slept == [5.0] * 4
    assert "machine not idle: load average 5.0 > 1.0 after 20 s" in capsys.readouterr().out


@pytest.mark.parametrize("bad", ["-1", "nan", "inf", "idle"])
def test_a_bad_limit_is_a_usage_error_naming_the_option(bad):
    r = subprocess.run([sys.executable, "-m", "tools.cli", "bench", "stack", "--wait-idle", bad],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert f"argument --wait-idle: '{bad}' is not a load average" in r.stderr
