"""One run over two hosts: a "base" network namespace (router, controller, tracker, recorder,
supervisor) and a "robot" one (world and drivers, `flexform up --join`), joined by a veth pair
(tools/twohosts.py). Lockstep gives the single-host run's digests; realtime reaches the target
through 5 % packet loss at the link and through a 2 s partition, and the summary shows the
outage. Needs root, iproute2 and nftables (`make test` installs nftables as root on Debian)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time

import pytest

from tools.twohosts import BASE_ADDR, TwoHosts, missing

from .stack_util import ROOT, Up, scenario_variant
from .test_secure import secure_stack

pytestmark = [pytest.mark.timeout(300),
              pytest.mark.skipif(missing() is not None, reason=f"two hosts: {missing()}")]

BASE_SERVICES, ROBOT_SERVICES = "recorder,tracker,controller", "world,driver"


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "tools.cli", *args]


class Split:
    """The base host's `flexform up` and the robot host's `flexform up --join`, each in its namespace."""

    def __init__(self, hosts: TwoHosts, stack: str, run_dir, ns: str, *extra: str, robot_dir=None):
        """robot_dir: the robot host joins its own copy of the run folder (stack.json and the
        credentials copied there, as on real machines) instead of the base's."""
        self.run_dir = run_dir
        self.base = subprocess.Popen(hosts.base_cmd(cli("up", stack, "--secure", "--host", BASE_ADDR, *extra,
                                                        "--only", BASE_SERVICES, "--out", str(run_dir),
                                                        "--ns", ns, "--quiet")),
                                     cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        if robot_dir is not None:
            deadline = time.monotonic() + 60
            while not ((run_dir / "stack.json").exists() and (run_dir / "credentials").exists()):
                assert self.base.poll() is None and time.monotonic() < deadline, self.base.stdout.read()
                time.sleep(0.05)
            robot_dir.mkdir()
            for name in ("stack.json", "credentials"):
                shutil.copy2(run_dir / name, robot_dir / name)  # the credentials keep their mode 0600
        self.robot = subprocess.Popen(hosts.robot_cmd(cli("up", stack, "--join", str(robot_dir or run_dir),
                                                          "--only", ROBOT_SERVICES)),
                                      cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def wait_started(self, timeout: float = 60) -> None:
        """Until the world has started its clock (its log says so)."""
        deadline = time.monotonic() + timeout
        log = self.run_dir / "logs" / "world.log"
        while time.monotonic() < deadline:
            if log.exists() and "event=start" in log.read_text():
                return
            assert self.base.poll() is None and self.robot.poll() is None, self.output()
            time.sleep(0.05)
        raise AssertionError(f"the world did not start within {timeout} s\n{self.output()}")

    def wait_tick(self, tick: int, timeout: float = 120) -> None:
        """Until the world's stats (rewritten each second) say it has stepped past ``tick``: a
        point of the run itself, whatever the machine's speed."""
        deadline = time.monotonic() + timeout
        stats = self.run_dir / "stats" / "world.json"
        while time.monotonic() < deadline:
            try:
                if json.loads(stats.read_text())["tick"] >= tick:
                    return
            except (OSError, ValueError, KeyError):
                pass  # not written yet, or being replaced
            assert self.base.poll() is None and self.robot.poll() is None, self.output()
            time.sleep(0.05)
        raise AssertionError(f"the world did not reach tick {tick} within {timeout} s\n{self.output()}")

    def wait(self, timeout: float = 200) -> tuple[int, int, dict]:
        try:
            base = self.base.wait(timeout)
            robot = self.robot.wait(30)
        finally:
            self.close()
        return base, robot, json.loads((self.run_dir / "summary.json").read_text())

    def output(self) -> str:
        logs = "".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted((self.run_dir / "logs").glob("*.log")))
        return logs

    def close(self) -> None:
        for p in (self.robot, self.base):  # ours: by PID, SIGINT first (they stop their children)
            if p.poll() is None:
                p.send_signal(2)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


def test_a_lockstep_run_over_two_hosts_is_the_single_host_run(tmp_path):
    sc = scenario_variant(tmp_path, "paper-s1", t_max=4.0)
    stack = secure_stack(tmp_path, sc, "usrpwd")
    one = Up(stack, out=tmp_path / "one", ns="t-2h-one")
    try:
        rc_one, single = one.wait(timeout=200)
    finally:
        one.close()
    with TwoHosts() as hosts:
        # the robot host in its own copy of the run folder, as on real machines: what the base's
        # summary has of the world and the drivers came over the bus (deploy/run_files.py)
        split = Split(hosts, stack, tmp_path / "two", "t-2h-two", robot_dir=tmp_path / "robot-host")
        base, robot, two = split.wait()
    assert (rc_one, base, robot) == (1, 1, 0), split.output()  # t_max, not reached: 1; the joined host: 0
    assert not (tmp_path / "two" / "logs" / "world.log").exists()  # the world's log stayed on its host
    assert (tmp_path / "robot-host" / "stats" / "driver-0.json").exists()
    assert "event=joined_files" in (tmp_path / "two" / "logs" / "supervisor.log").read_text()
    assert two["stack"]["digests"] == single["stack"]["digests"]
    assert two["recording"]["complete"], two["recording"]  # the robot host's ledgers came too
    assert two["t_end"] == pytest.approx(4.0) and not any(two["contacts"].values())
    hops = two["stack"]["hops_ms"]
    assert {"world->driver", "driver->world", "driver->controller", "controller->driver"} <= set(hops)
    assert all(v["n"] > 0 and v["p50"] > 0 for v in hops.values()), hops
    assert set(two["stack"]["services"]) == {"recorder", "tracker", "controller"}  # the base's own
    assert two["outage"]["tokens_lost"] == {}, two["outage"]


def test_realtime_over_two_hosts_rides_out_link_loss_and_a_partition(tmp_path):
    """paper-s1 in realtime with 5 % of the packets across the link dropped all along, and the
    link cut for 2 s mid-run: the robots brake on their watchdogs, the sessions hold, the run
    reaches the target with no contact, and summary.json shows the gap."""
    # t_max 90 s, not 45: with the link's loss and a cut the run gets there later (40 s alone,
    # past 45 s once under a busy core); what is tested is that it gets there, safely
    sc = scenario_variant(tmp_path, "paper-s1", t_max=90.0)
    stack = secure_stack(tmp_path, sc, "usrpwd", realtime=True)
    # TCP's minimum retransmission timeout down from Linux's 200 ms to 10 ms on the link's route,
    # as docs/security.md tells people to do on a lossy link: with 200 ms every lost segment
    # stalls its stream for 200 ms or more, and at 5 % loss the run is safe but does not get
    # there in t_max (measured: e_g 6.0 m at 45 s, 0 contacts, 0 violations)
    with TwoHosts(rto_min_ms=10) as hosts:
        split = Split(hosts, stack, tmp_path / "run", "t-2h-rt", "--realtime")
        try:
            split.wait_started()
            hosts.loss(5)
            split.wait_tick(800)  # mid-run: 8 s of sim time (the target is held from ~40 s)
            hosts.partition()
            time.sleep(2.0)  # not a wait for anything: the partition lasts 2 s of wall time
            hosts.loss(5)
        except BaseException:
            split.close()
            raise
        base, robot, s = split.wait()
    # the base's exit code is 1 for a violation too: a partition may cost the bounds' margins
    # (robots that brake on their own keep no row), never a contact (measured under a starved
    # machine: 89 virtual-obstacle violation ticks, 11 mm, reached, no contact)
    assert base in (0, 1) and robot == 0, split.output()
    assert s["reached"] and not any(s["contacts"].values()), {k: s[k] for k in ("final", "min_dist", "outage")}
    out = s["outage"]
    # every link across the veth was silent for the partition (the world<->driver loop too: it
    # goes through the base's router), and no more than a few seconds
    # (upper bound: the link came back well inside the run. TCP backs off exponentially while the
    # link is cut, so a stream may wait for its next retransmission up to about twice the cut, and
    # longer when the RTT estimate grew under the loss and a loaded machine: 2.2-2.8 s alone, up
    # to 9.3 s in one fresh-clone CI run of 2026-12-24, reached and no contact)
    for hop in ("world->driver", "driver->world", "driver->controller", "controller->driver"):
        assert 2000 <= out["longest_gap_ms"][hop] < 15000, out
    # no command reached a driver, no actuation the world: both watchdogs braked
    assert out["onboard_brake_ticks"] > 0 and all(n > 100 for n in out["driver_braking_ticks"].values()), out
    assert out["tokens_lost"] == {}, out  # a 2 s cut is shorter than Zenoh's lease
