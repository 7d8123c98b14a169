"""services.controller.control_status: who is controlled, why, and since when (issue 18)."""

from __future__ import annotations

import numpy as np
import pytest

from services.controller.control_status import REASONS, ControlStatus

T = 6  # the drivers' watchdog, in control periods
N = 3


class Loop:
    """The lockstep loop as the controller node sees it: per tick K, every live driver's state(K)
    acknowledging cmd(K - 1); `alive`, `frozen` and `deaf` (commands not applied) per robot."""

    def __init__(self, n: int = N):
        self.cs = ControlStatus(n, T)
        self.n = n
        self.alive = [True] * n
        self.frozen = [False] * n  # its states stop (SIGSTOP)
        self.deaf = [False] * n  # its commands are lost: the watchdog brakes (cmd_tick -1)
        self.state_tick = [0] * n
        self.cmd_tick = [-1] * n
        self.held = [-1] * n  # the driver's held command
        self.log: list[np.ndarray] = []

    def tick(self, K: int) -> np.ndarray:
        for i in range(self.n):
            if self.alive[i] and not self.frozen[i]:
                self.state_tick[i] = K
                self.cmd_tick[i] = self.held[i] if self.held[i] >= K - T else -1  # actuation(K - 1)
        mask = self.cs.update(K, self.alive, self.state_tick, self.cmd_tick)
        self.cs.sent(K)
        for i in range(self.n):  # the driver takes cmd(K) (then actuation(K) applies it)
            if self.alive[i] and not self.frozen[i] and not self.deaf[i]:
                self.held[i] = K
        self.log.append(mask.copy())
        return mask

    def restart(self, i: int) -> None:
        self.alive[i], self.held[i], self.cmd_tick[i] = True, -1, -1


def test_a_normal_run_flags_nobody_from_tick_0():
    loop = Loop()
    for K in range(500):
        assert not loop.tick(K).any(), K
    assert loop.cs.uncontrolled == [] and loop.cs.changes == []


def test_start_up_before_the_first_command_is_fine():
    cs = ControlStatus(2, T)
    # tick 0, nothing sent yet, no actuation yet: cmd_tick = -1
    assert not cs.update(0, [True, True], [0, 0], [-1, -1]).any()
    cs.sent(0)
    # realtime: the first command took a while; states 1..T still carry -1
    for K in range(1, T + 1):
        assert not cs.update(K, [True, True], [K, K], [-1, -1]).any(), K
        cs.sent(K)
    # the first acknowledgement ends start-up
    assert not cs.update(T + 1, [True, True], [T + 1, T + 1], [T, T]).any()


def test_no_driver_from_the_first_tick_without_its_token_until_it_acknowledges_again():
    loop = Loop()
    for K in range(100):
        loop.tick(K)
    loop.alive[1] = False  # kill -9: the token goes
    assert loop.tick(100).tolist() == [False, True, False]
    v = loop.cs.verdict(1)
    assert (v.controlled, v.why, v.since) == (False, "no_driver", 100)
    assert loop.cs.uncontrolled == [(1, "no_driver")]
    for K in range(101, 150):
        assert loop.tick(K).tolist() == [False, True, False]
    loop.restart(1)  # back, first state: cmd_tick -1 -> still uncontrolled, still "no_driver"
    assert loop.tick(150)[1] and loop.cs.verdict(1).why == "no_driver"
    # state(151) acknowledges cmd(150), sent while it was uncontrolled: controlled again
    assert not loop.tick(151).any()
    assert [(i, v.controlled) for i, v in loop.cs.changes] == [(1, True)]
    assert loop.cs.verdict(1).since is None


def test_a_frozen_driver_keeps_its_token_and_goes_stale_after_cmd_timeout_periods():
    loop = Loop()
    for K in range(50):
        loop.tick(K)
    loop.frozen[2] = True  # SIGSTOP: token stays, states stop at 49
    for K in range(50, 49 + T):
        assert not loop.tick(K)[2], K  # age < T: its watchdog may still be holding a command
    assert loop.tick(49 + T)[2]
    assert (loop.cs.verdict(2).why, loop.cs.verdict(2).since) == ("stale_state", 49 + T)
    for K in range(50 + T, 250):
        assert loop.tick(K)[2]
    loop.frozen[2] = False  # SIGCONT: its first state acknowledges the command it held (<= 49)
    assert loop.tick(250)[2] and loop.cs.verdict(2).why == "stale_state"
    assert not loop.tick(251)[2]  # ... then it acknowledges cmd(250)


def test_a_short_freeze_is_not_flagged():
    loop = Loop()
    for K in range(50):
        loop.tick(K)
    loop.frozen[0] = True
    for K in range(50, 49 + T):
        loop.tick(K)
    loop.frozen[0] = False
    for K in range(49 + T, 100):
        assert not loop.tick(K).any()


def test_no_ack_when_the_commands_are_not_applied():
    loop = Loop()
    for K in range(50):
        loop.tick(K)
    loop.deaf[0] = True  # from cmd(50) on nothing reaches driver 0: it holds cmd(49), then brakes
    flagged = None
    for K in range(50, 80):
        if loop.tick(K)[0] and flagged is None:
            flagged = K
    # it held cmd(49) through actuation(49 + T - 1), and its watchdog braked actuation(49 + T):
    # state(50 + T) says so (cmd_tick -1), with more than T commands sent before it
    assert flagged == 50 + T
    assert loop.cs.verdict(0).why == "no_ack"
    loop.deaf[0] = False
    assert loop.tick(80)[0]  # it takes cmd(80); state(81) says so
    assert not loop.tick(81)[0]


def test_acknowledgements_a_few_commands_behind_are_fine():
    """Realtime: the command path is a period or two late; delayed commands are still applied."""
    cs = ControlStatus(1, T)
    for K in range(200):
        lag = 1 + K % 3  # state(K) acknowledges cmd(K - 1 - lag)
        assert not cs.update(K, [True], [K], [K - 1 - lag if K > 1 + lag else -1])[0], K
        cs.sent(K)


def test_no_ack_counts_commands_sent_not_tick_numbers():
    """A controller that skips ticks (realtime) or has just restarted is judged on what it sent."""
    cs = ControlStatus(1, T)
    for K in range(1000, 1000 + 10 * T, 10):  # one command every 10 ticks: T commands
        cs.sent(K)
    assert cs.unacked(1000 + 10 * T, -1) == T
    assert not cs.update(1000 + 10 * T, [True], [1000 + 10 * T], [-1])[0]
    cs.sent(1000 + 10 * T)
    assert cs.unacked(1001 + 10 * T, -1) == T + 1
    assert cs.update(1001 + 10 * T, [True], [1001 + 10 * T], [-1])[0]
    assert cs.verdict(0).why == "no_ack"
    # commands sent after the state (tick >= its tick) cannot have been acknowledged by it
    assert cs.unacked(1000, -1) == 0


def test_stale_uses_the_newest_state_that_crossed_not_the_newest_delivered():
    """States withheld by the fault layer (dropped / delayed) still prove the driver runs."""
    cs = ControlStatus(1, T)
    for K in range(100):
        cs.sent(K)
    # delivered state is 40 ticks old, its ack consistent with it; but state(99) crossed
    assert not cs.update(100, [True], [60], [59], heard=[99])[0]
    assert cs.update(101, [True], [60], [59])[0]  # without heard: stale
    assert cs.verdict(0).why == "stale_state"


def test_the_first_reason_that_holds_opens_the_stretch_and_is_kept():
    cs = ControlStatus(1, T)
    for K in range(100):
        cs.sent(K)
    cs.update(100, [False], [90], [-1])  # gone, stale and unacknowledged: no_driver first
    assert cs.verdict(0).why == "no_driver"
    cs.update(101, [True], [90], [-1])  # back but stale: still the same stretch
    assert cs.verdict(0).why == "no_driver" and cs.changes == []
    assert set(REASONS) == {"no_driver", "stale_state", "no_ack"}


def test_acknowledging_an_old_command_does_not_end_the_stretch():
    cs = ControlStatus(1, T)
    for K in range(100):
        cs.update(K, [True], [K], [K - 1])
        cs.sent(K)
    cs.update(100, [False], [99], [98])
    cs.sent(100)
    # back, fresh, and acknowledging cmd(99): sent before the stretch began (tick 100)
    assert cs.update(101, [True], [101], [99])[0]
    cs.sent(101)
    assert not cs.update(102, [True], [102], [101])[0]


def test_the_mask_is_a_copy_and_bad_timeout_is_refused():
    cs = ControlStatus(2, T)
    m = cs.update(0, [False, True], [0, 0], [-1, -1])
    m[:] = False
    assert cs.update(1, [False, True], [1, 1], [-1, -1]).tolist() == [True, False]
    with pytest.raises(ValueError):
        ControlStatus(2, 0)


def test_stale_after_the_onboard_watchdog_when_it_is_shorter():
    """The node passes stale_after = the robot's onboard watchdog (3 periods): a frozen driver's
    robot brakes after that long, so the controller must stop counting on it as soon."""
    loop = Loop()
    loop.cs = ControlStatus(N, T, stale_after=3)
    for K in range(50):
        loop.tick(K)
    loop.frozen[1] = True  # states stop at 49
    assert not loop.tick(50)[1] and not loop.tick(51)[1]
    assert loop.tick(52)[1] and loop.cs.verdict(1).why == "stale_state"
    with pytest.raises(ValueError, match="stale_after"):
        ControlStatus(N, T, stale_after=0)
