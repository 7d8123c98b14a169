"""services.driver.core: command checks, saturation, the watchdog and braking to rest."""

import math

import numpy as np
import pytest

from common.braking import brake, braking_distance
from services.driver.core import REJECT_REASONS, DriverCore, StateReport

ALPHA, DT = 5.0, 0.01


def core_at(tick=10, v=(0.0, 0.0), **kw) -> DriverCore:
    c = DriverCore(3, ALPHA, DT, **kw)
    c.on_odom(tick, tick * DT, [1.0, 2.0], v)
    return c


# ---------------------------------------------------------------- odometry


def test_odom_yields_the_state_report_and_keeps_the_newest():
    c = DriverCore(3, ALPHA, DT)
    rep = c.on_odom(7, 0.07, [1.0, 2.0], [0.5, -0.5])
    assert isinstance(rep, StateReport)
    assert (rep.robot, rep.tick, rep.t) == (3, 7, 0.07)
    np.testing.assert_array_equal(rep.p, [1.0, 2.0])
    np.testing.assert_array_equal(rep.v, [0.5, -0.5])
    assert c.on_odom(7, 0.07, [9.0, 9.0], [0.0, 0.0]) is None  # repeated tick
    assert c.on_odom(5, 0.05, [9.0, 9.0], [0.0, 0.0]) is None  # late
    assert c.on_odom(8, 0.08, [1.0, math.nan], [0.0, 0.0]) is None
    assert c.on_odom(8, 0.08, [1.0, 2.0, 3.0], [0.0, 0.0]) is None
    assert c.odom.tick == 7 and c.odom.p[0] == 1.0
    assert c.odom_rejected == {"stale": 2, "non_finite": 1, "bad_shape": 1}
    assert c.on_odom(8, 0.08, [1.1, 2.0], [0.5, -0.5]).tick == 8


def test_report_does_not_alias_the_callers_arrays():
    c = DriverCore(0, ALPHA, DT)
    p = np.array([1.0, 2.0])
    rep = c.on_odom(1, 0.01, p, [0.0, 0.0])
    p[0] = 99.0
    assert rep.p[0] == 1.0


# ---------------------------------------------------------------- command checks


@pytest.mark.parametrize(("tick", "seq", "u", "reason"), [
    (10, 1, [math.nan, 0.0], "non_finite"),
    (10, 1, [0.0, math.inf], "non_finite"),
    (10, 1, [1.0, 2.0, 3.0], "bad_shape"),
    (10, 1, 1.0, "bad_shape"),
    (10, 1, "fast", "bad_shape"),
    (10, 1, None, "bad_shape"),
    (10.0, 1, [0.0, 0.0], "bad_header"),
    (True, 1, [0.0, 0.0], "bad_header"),
    (11, 1, [0.0, 0.0], "future"),
    (7, 1, [0.0, 0.0], "expired"),  # 3 ticks behind the robot: can never be fresh
])
def test_bad_commands_are_rejected_with_their_reason(tick, seq, u, reason):
    c = core_at(10)
    assert reason in REJECT_REASONS
    assert c.on_cmd(tick, seq, u) == (False, reason)
    assert c.rejected[reason] == 1 and c.accepted == 0
    assert c.actuation(10)[1] is True  # nothing to hold: brakes


def test_command_before_any_odometry_is_rejected():
    c = DriverCore(0, ALPHA, DT)
    assert c.on_cmd(0, 0, [1.0, 1.0]) == (False, "no_odom")


def test_stale_and_out_of_order_commands_are_ignored():
    c = core_at(10)
    assert c.on_cmd(9, 5, [1.0, 0.0]) == (True, "ok")
    assert c.on_cmd(10, 7, [2.0, 0.0]) == (True, "ok")
    assert c.on_cmd(10, 6, [-3.0, 0.0]) == (False, "stale")  # same tick, older seq
    assert c.on_cmd(9, 8, [-3.0, 0.0]) == (False, "stale")  # older tick, newer seq
    assert c.on_cmd(10, 7, [-3.0, 0.0]) == (False, "duplicate")
    np.testing.assert_array_equal(c.actuation(10)[0], [2.0, 0.0])  # the newest one
    assert c.on_cmd(10, 8, [1.5, 0.0]) == (True, "ok")  # same tick, newer seq: replaces
    c.on_odom(11, 0.11, [1.0, 2.0], [0.0, 0.0])
    assert c.on_cmd(11, 0, [0.5, 0.0]) == (True, "ok")  # restarted controller: seq from 0
    np.testing.assert_array_equal(c.actuation(11)[0], [0.5, 0.0])
    assert c.accepted == 4
    assert c.rejected == {"stale": 2, "duplicate": 1}


def test_commands_are_saturated_per_axis():
    c = core_at(10)
    assert c.on_cmd(10, 0, [12.0, -7.0]) == (True, "saturated")
    u, braking = c.actuation(10)
    np.testing.assert_array_equal(u, [ALPHA, -ALPHA])
    assert not braking
    assert c.on_cmd(10, 1, [4.0, -5.0]) == (True, "ok")  # at the limit is not saturated
    assert c.saturated == 1 and c.accepted == 2


def test_rejection_keeps_the_held_command():
    c = core_at(10)
    c.on_cmd(10, 0, [1.0, -1.0])
    c.on_cmd(10, 1, [math.nan, 0.0])
    c.on_cmd(12, 2, [3.0, 3.0])
    np.testing.assert_array_equal(c.actuation(10)[0], [1.0, -1.0])


def test_actuation_returns_a_copy():
    c = core_at(10)
    c.on_cmd(10, 0, [1.0, -1.0])
    c.actuation(10)[0][0] = 99.0
    np.testing.assert_array_equal(c.actuation(10)[0], [1.0, -1.0])


# ---------------------------------------------------------------- watchdog


@pytest.mark.parametrize("timeout", [1, 3, 5])
def test_command_is_held_until_exactly_the_timeout_then_the_robot_brakes(timeout):
    c = core_at(10, cmd_timeout_ticks=timeout)
    c.on_cmd(10, 0, [1.0, 2.0])
    for k in range(10, 10 + timeout):
        c.on_odom(k, k * DT, [1.0, 2.0], [0.3, -0.2])
        u, braking = c.actuation(k)
        assert not braking, f"tick {k}: command of tick 10 should still be fresh"
        np.testing.assert_array_equal(u, [1.0, 2.0])
    k = 10 + timeout
    c.on_odom(k, k * DT, [1.0, 2.0], [0.3, -0.2])
    u, braking = c.actuation(k)
    assert braking
    np.testing.assert_array_equal(u, brake(np.array([0.3, -0.2]), ALPHA, DT))
    np.testing.assert_array_equal(u, [-ALPHA, ALPHA])
    assert c.braking_ticks == 1


def test_braking_uses_the_newest_velocity_and_a_new_command_resumes():
    c = core_at(10)
    c.on_cmd(10, 0, [1.0, 1.0])
    c.on_odom(13, 0.13, [1.0, 2.0], [0.02, -1.0])
    u, braking = c.actuation(13)
    assert braking
    np.testing.assert_allclose(u, [-2.0, ALPHA])  # lands vx at 0, full limit on vy
    assert c.on_cmd(13, 1, [0.5, 0.5]) == (True, "ok")
    u, braking = c.actuation(13)
    assert not braking
    np.testing.assert_array_equal(u, [0.5, 0.5])


def test_no_odometry_yet_means_no_push():
    u, braking = DriverCore(0, ALPHA, DT).actuation(0)
    assert braking
    np.testing.assert_array_equal(u, [0.0, 0.0])


def test_lost_controller_robot_stops_within_its_braking_distance():
    """World (exact ZOH) -> odom -> driver; the controller dies after tick 20."""
    c = DriverCore(1, ALPHA, DT)
    p, v = np.zeros(2), np.zeros(2)
    cmd = np.array([4.0, -2.5])
    brake_start = None
    for k in range(400):
        c.on_odom(k, k * DT, p, v)
        if k <= 20:
            assert c.on_cmd(k, k, cmd)[0]
        u, braking = c.actuation(k)
        if braking and brake_start is None:
            brake_start, p0, v0 = k, p.copy(), v.copy()
        if brake_start is not None:
            assert braking and np.all(np.abs(u) <= ALPHA)
            assert np.all(v * v0 >= 0), "robot reversed while braking"
        p = p + v * DT + 0.5 * u * DT**2
        v = v + u * DT
    assert brake_start == 23  # last command tick 20 + timeout 3
    np.testing.assert_allclose(v0, 23 * DT * cmd)  # it had been accelerating until then
    np.testing.assert_array_equal(v, [0.0, 0.0])
    travelled = np.abs(p - p0)
    d = braking_distance(v0, ALPHA)
    assert np.all(travelled >= d * (1 - 1e-9))  # braked at the limit, not gentler
    assert np.all(travelled <= d + ALPHA * DT**2)  # one step of slack
    np.testing.assert_array_equal(c.actuation(399)[0], [0.0, 0.0])  # holds at rest


# ---------------------------------------------------------------- realtime


def test_realtime_watchdog_runs_on_receive_time_in_seconds():
    c = core_at(10, realtime=True)
    assert c.cmd_timeout == pytest.approx(3 * DT)
    with pytest.raises(ValueError, match="now="):
        c.on_cmd(10, 0, [1.0, 0.0])
    assert c.on_cmd(10, 0, [1.0, 0.0], now=100.0) == (True, "ok")
    u, braking = c.actuation(100.0)
    assert not braking
    np.testing.assert_array_equal(u, [1.0, 0.0])
    assert c.actuation(100.029)[1] is False
    u, braking = c.actuation(100.031)
    assert braking
    # The tick checks still apply: a command computed from an old state is refused.
    c.on_odom(20, 0.2, [1.0, 2.0], [0.0, 0.0])
    assert c.on_cmd(15, 1, [1.0, 0.0], now=100.05) == (False, "expired")
    assert c.on_cmd(21, 2, [1.0, 0.0], now=100.05) == (False, "future")


@pytest.mark.parametrize("kw", [dict(alpha=0.0), dict(alpha=math.nan), dict(dt=0.0),
                                dict(cmd_timeout_ticks=0), dict(cmd_timeout_ticks=2.5)])
def test_bad_parameters_are_refused(kw):
    args = dict(robot=0, alpha=ALPHA, dt=DT) | kw
    with pytest.raises(ValueError):
        DriverCore(**args)


def test_stats_are_flat_counters():
    c = core_at(10)
    c.on_cmd(10, 0, [9.0, 0.0])
    c.on_cmd(10, 0, [1.0, 0.0])
    c.actuation(20)
    assert c.stats() == {"accepted": 1, "saturated": 1, "braking_ticks": 1,
                         "rejected_duplicate": 1}


# ---------------------------------------------------------------- input forms and the node's digest


@pytest.mark.parametrize("form", [tuple, list, np.array, lambda x: [np.float64(a) for a in x]])
def test_every_vector_form_gives_the_same_report_and_command(form):
    c = DriverCore(0, ALPHA, DT)
    rep = c.on_odom(1, 0.01, form([1.5, -0.0]), form([0.25, 3.0]))
    assert (rep.p, rep.v) == ((1.5, 0.0), (0.25, 3.0))
    assert all(type(x) is float for x in (*rep.p, *rep.v))
    assert math.copysign(1.0, rep.p[1]) == -1.0  # -0.0 kept, as numpy keeps it
    assert c.on_cmd(1, 0, form([7.0, -0.0])) == (True, "saturated")
    u, braking = c.actuation(1)
    assert u.dtype == float and u.shape == (2,) and not braking
    assert u.tolist() == [ALPHA, 0.0] and math.copysign(1.0, u[1]) == -1.0


def test_digest_chain_checkpoints_equal_an_eager_running_sha256():
    """Same as hashing each entry at once and keeping (tick, hexdigest) for the last `keep`."""
    import hashlib
    from collections import deque

    from common.stats import DigestChain

    for n, keep in [(0, 5), (3, 5), (5, 5), (6, 5), (23, 5)]:
        chain, eager, kept = DigestChain(keep=keep), hashlib.sha256(), deque(maxlen=keep)
        for k in range(n):
            tick = k // 2  # a tick may come twice (a resent command): the later one wins
            entry = (tick, 0.1 * k, -1.0 / (k + 1))
            chain.add(tick, entry)
            eager.update(repr(entry).encode())
            kept.append((tick, eager.hexdigest()))
        got = chain.checkpoints()
        assert got == dict(kept) and list(got) == list(dict(kept))


# ---------------------------------------------------------------- acknowledgement (State.cmd_tick)


def test_applied_tick_is_the_command_behind_the_last_actuation_and_minus_1_when_braking():
    """Lockstep loop: state(k) carries applied_tick from actuation(k - 1) (issue 18)."""
    c = DriverCore(0, ALPHA, DT, cmd_timeout_ticks=3)
    acks = {}
    for k in range(12):
        c.on_odom(k, k * DT, [0.0, 0.0], [0.1, 0.0])
        acks[k] = c.applied_tick  # what the node puts in State(k)
        if k <= 4:  # the controller dies after cmd(4)
            assert c.on_cmd(k, k, [1.0, 0.0])[0]
        c.actuation(k)
    assert acks[0] == -1  # no actuation yet
    assert [acks[k] for k in range(1, 6)] == [0, 1, 2, 3, 4]
    # cmd(4) held by actuation(5), actuation(6); actuation(7) brakes: state(8) says -1
    assert [acks[k] for k in range(6, 12)] == [4, 4, -1, -1, -1, -1]
    c.on_odom(12, 0.12, [0.0, 0.0], [0.0, 0.0])
    assert c.on_cmd(12, 0, [0.5, 0.0]) == (True, "ok")  # a restarted controller
    c.actuation(12)
    assert c.applied_tick == 12


def test_rejected_commands_are_not_acknowledged():
    c = core_at(10)
    c.on_cmd(9, 0, [1.0, 0.0])
    c.on_cmd(11, 1, [2.0, 0.0])  # future: rejected
    c.on_cmd(10, 2, [math.nan, 0.0])
    c.actuation(10)
    assert c.applied_tick == 9


def test_realtime_applied_tick_follows_the_receive_time_watchdog():
    c = core_at(10, realtime=True)
    c.on_cmd(10, 0, [1.0, 0.0], now=100.0)
    c.actuation(100.0)
    assert c.applied_tick == 10
    c.actuation(100.031)  # past 3 periods: the watchdog brakes
    assert c.applied_tick == -1


def test_state_carries_cmd_tick_and_old_states_decode_as_minus_1():
    from common.messages import MessageError, State, decode, encode

    s = State(tick=5, t=0.05, stamp_ns=1, seq=5, robot=0, p=(0.0, 1.0), v=(0.0, 0.0), cmd_tick=4)
    assert decode(State, encode(s)).cmd_tick == 4
    old = b'{"tick":5,"t":0.05,"stamp_ns":1,"seq":5,"robot":0,"p":[0.0,1.0],"v":[0.0,0.0]}'
    assert decode(State, old).cmd_tick == -1  # recordings from before the field
    with pytest.raises(MessageError, match="cmd_tick"):
        decode(State, old[:-1] + b',"cmd_tick":-2}')
