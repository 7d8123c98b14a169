"""The fault layer inside common.bus: environment, live policies, lockstep clock, ordering.

Buses here have a Zenoh session but no peers; payloads go in through
``Subscription.push``, where Zenoh's callback would put them.
"""

from __future__ import annotations

import json

import pytest

from common.bus import Bus
from common.messages import Cmd, FaultPolicyMsg, Odom, encode
from common.toml_fields import ConfigError

H = dict(t=0.0, stamp_ns=1)


def cmd(k: int) -> bytes:
    return encode(Cmd(tick=k, robot=0, u=(0.0, 0.0), seq=k, **H))


def odom(k: int) -> bytes:
    return encode(Odom(tick=k, robot=0, p=(0.0, 0.0), v=(0.0, 0.0), seq=k, **H))


def policy(op="set", key="robot/*/cmd", seq=0, **params) -> bytes:
    return encode(FaultPolicyMsg(tick=0, op=op, key_expr=key, params=params, seq=seq, **H))


@pytest.fixture
def lockstep(monkeypatch, tmp_path):
    monkeypatch.setenv("FLEXFORM_RUN_DIR", str(tmp_path))
    monkeypatch.setenv("FLEXFORM_SEED", "4")
    monkeypatch.delenv("FLEXFORM_FAULTS", raising=False)
    with Bus("driver-0", "t-bf", connect=[], listen=[], mode="lockstep") as bus:
        cmds = bus.subscribe(bus.topics.cmd(0), Cmd, n_robots=4)
        odoms = bus.subscribe(bus.topics.odom(0), Odom, n_robots=4)
        yield bus, cmds, odoms, tmp_path


def admin(bus: Bus, data: bytes) -> None:
    bus._admin.push(bus.topics.faults(), data)
    bus.poll()


def test_live_policy_delays_in_ticks_and_the_clock_follows_the_newest_tick(lockstep):
    bus, cmds, odoms, run = lockstep
    admin(bus, policy(delay=2))
    cmds.push(bus.topics.cmd(0), cmd(0))
    assert bus.poll() == [] and bus.last_tick[bus.topics.cmd(0)] == 0  # withheld, but arrived
    odoms.push(bus.topics.odom(0), odom(2))  # tick 2 on another key moves the clock: cmd(0) is due
    got = bus.poll()
    assert [(type(d.msg).__name__, d.msg.tick) for d in got] == [("Cmd", 0), ("Odom", 2)]  # oldest first
    assert bus.fault_counts == {"robot/0/cmd": {"dropped": 0, "delayed": 1}}
    written = json.loads((run / "faults" / "driver-0.json").read_text())
    assert written["seed"] == 4 and written["mode"] == "lockstep"
    assert [(p["key"], p["delay"]) for p in written["policies"]] == [("robot/*/cmd", 2.0)]


def test_recv_returns_early_when_a_message_arrived_but_was_withheld(lockstep):
    bus, cmds, _, _ = lockstep
    admin(bus, policy(drop=1.0))
    cmds.push(bus.topics.cmd(0), cmd(5))
    assert cmds.recv(timeout=5.0) == [] and bus.last_tick[bus.topics.cmd(0)] == 5
    assert bus.fault_counts["robot/0/cmd"]["dropped"] == 1


def test_bad_policy_messages_are_rejected_and_clear_removes_what_it_covers(lockstep):
    bus, cmds, _, _ = lockstep
    key = bus.topics.faults()
    admin(bus, policy(drop=2.0))
    admin(bus, policy(key="world/truth", drop=0.5))
    admin(bus, policy(op="clear", key="robot/**", drop=0.1))
    assert bus.rejected[key] == 3 and bus.faults.policies == []
    admin(bus, policy(drop=1.0))
    admin(bus, policy(key="robot/*/state", delay=1))
    admin(bus, policy(op="clear", key="robot/*/cmd"))
    assert [p.key for p in bus.faults.policies] == ["robot/*/state"]
    cmds.push(bus.topics.cmd(0), cmd(1))
    assert [d.msg.tick for d in bus.poll()] == [1]


def test_policies_from_the_environment(monkeypatch, tmp_path):
    f = tmp_path / "f.toml"
    f.write_text('[[fault]]\nkey = "robot/*/cmd"\ndrop = 1.0\n')
    monkeypatch.setenv("FLEXFORM_FAULTS", str(f))
    monkeypatch.setenv("FLEXFORM_MODE", "lockstep")
    monkeypatch.delenv("FLEXFORM_RUN_DIR", raising=False)
    with Bus("x", "t-bf-env", connect=[], listen=[]) as bus:
        assert bus.mode == "lockstep" and [p.key for p in bus.faults.policies] == ["robot/*/cmd"]
        sub = bus.subscribe(bus.topics.cmd(1), Cmd)
        sub.push(bus.topics.cmd(1), encode(Cmd(tick=3, robot=1, u=(0.0, 0.0), seq=0, **H)))
        assert bus.poll() == []
    with Bus("observer", "t-bf-env", connect=[], listen=[], fault_layer=False) as bus:
        assert bus.faults is None and bus.fault_counts == {} and bus._admin is None
    f.write_text('[[fault]]\nkey = "robot/*/cmd"\ndrop = 3\n')
    with pytest.raises(ConfigError, match=r"fault\[0\]\.drop"):
        Bus("x", "t-bf-env", connect=[], listen=[])
    monkeypatch.setenv("FLEXFORM_FAULTS", str(tmp_path / "f.toml"))
    monkeypatch.setenv("FLEXFORM_MODE", "sometimes")
    with pytest.raises(ValueError, match="FLEXFORM_MODE"):
        Bus("x", "t-bf-env", connect=[], listen=[])
