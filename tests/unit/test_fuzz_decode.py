"""Fuzzing the decode-and-validate path of every subscribed key (issue 5, acceptance 5).

Each payload goes where a sample from Zenoh goes: ``Subscription.push`` (what the
Zenoh callback calls) -> ``poll`` -> decode, key/robot check, tick plausibility ->
fault layer. The bus is a real one (a Zenoh session with no peers), in lockstep
with its clock set as the nodes do. Per key: 10,000 payloads from a seeded
generator (tests/fuzz_payloads.py, every category) plus HYPOTHESIS_EXAMPLES drawn
by hypothesis; every one must be counted in ``bus.rejected[key]``, none delivered,
nothing raised, and a valid message right after must still come through.
"""

from __future__ import annotations

import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.bus import Bus
from common.messages import decode
from common.topics import Kind
from tests.fuzz_payloads import CATEGORIES, SUBSCRIBED, applicable, encode, key_of, malformed, valid

PER_KEY = 10_000
HYPOTHESIS_EXAMPLES = 1000
LAST = 1000  # the newest valid tick on every key before the fuzzing starts
KINDS = sorted(SUBSCRIBED, key=lambda k: k.value)


@pytest.fixture(scope="module")
def bus():
    with Bus("fuzz", "fuzz-unit", connect=[], listen=[], mode="lockstep") as b:
        b.set_clock(LAST)  # as a lockstep node does every tick
        subs = {k: b.subscribe(key_of(b.topics, k), cls, n_robots=n)
                for k, (cls, n) in SUBSCRIBED.items() if k is not Kind.FAULTS}
        yield b, subs


def feed(bus_subs, kind: Kind, payloads) -> list:
    """Push payloads as Zenoh would and poll; returns the deliveries."""
    b, subs = bus_subs
    key = key_of(b.topics, kind)
    sub = b._admin if kind is Kind.FAULTS else subs[kind]  # admin/faults: the bus's own subscriber
    out = []
    for data in payloads:
        sub.push(key, data)
        if len(sub._fifo) >= 1000:
            out += b.poll()
    return out + b.poll()


def still_serves(bus_subs, kind: Kind, tick: int) -> None:
    b, _ = bus_subs
    msg = valid(kind, tick, seq=tick)
    got = feed(bus_subs, kind, [encode(msg)])
    if kind is Kind.FAULTS:  # a valid policy message changes the policy instead of being delivered
        assert [p.key for p in b.faults.policies] == ["robot/*/cmd"]
        b.faults.clear()
    else:
        assert [d.msg for d in got] == [msg]


@pytest.mark.parametrize("kind", KINDS, ids=[k.value for k in KINDS])
def test_every_malformed_payload_is_counted_and_the_key_keeps_serving(bus, kind):
    b, _ = bus
    key = key_of(b.topics, kind)
    still_serves(bus, kind, LAST)  # establishes the key's newest tick
    before = b.rejected.get(key, 0)
    rng = random.Random(f"fuzz-{kind.value}")
    cats = applicable(kind)
    payloads = [malformed(kind, rng, LAST, cats[i % len(cats)]) for i in range(PER_KEY)]
    assert {c for c, _ in payloads} == set(cats)  # every category of this key, ~evenly
    got = feed(bus, kind, [p for _, p in payloads])
    assert got == []
    assert b.rejected.get(key, 0) - before == PER_KEY
    still_serves(bus, kind, LAST + 1)
    assert b.fault_counts == {}


@pytest.mark.parametrize("kind", KINDS, ids=[k.value for k in KINDS])
def test_hypothesis_drawn_malformed_payloads(bus, kind):
    b, _ = bus
    key = key_of(b.topics, kind)
    still_serves(bus, kind, LAST + 2)
    last = LAST + 2 if kind not in (Kind.TARGET, Kind.FAULTS) else LAST
    cats = applicable(kind)

    @settings(max_examples=HYPOTHESIS_EXAMPLES, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(cat=st.sampled_from(cats), seed=st.integers(0, 2**64), raw=st.binary(max_size=64),
           use_raw=st.booleans())
    def check(cat, seed, raw, use_raw):
        if use_raw and not raw.lstrip().startswith(b"{"):
            payload = raw  # hypothesis' own bytes: never a JSON object, so never valid
        else:
            payload = malformed(kind, random.Random(seed), last, cat)[1]
        n0 = b.rejected.get(key, 0)
        assert feed(bus, kind, [payload]) == []
        assert b.rejected.get(key, 0) == n0 + 1

    check()
    still_serves(bus, kind, LAST + 3)


def test_generator_categories_cover_the_issue_list():
    assert {"bytes", "broken_json", "nan_inf", "wrong_size", "robot_id", "huge", "old_tick"} <= set(CATEGORIES)
    for kind in KINDS:
        cls, n = SUBSCRIBED[kind]
        assert decode(cls, encode(valid(kind, 5)), n_robots=n) == valid(kind, 5)


def test_realtime_bus_rejects_far_future_ticks_while_traffic_flows():
    with Bus("fuzz-rt", "fuzz-rt", connect=[], listen=[], mode="realtime") as b:
        sub = b.subscribe(b.topics.state(1), SUBSCRIBED[Kind.STATE][0], n_robots=4)
        sub.push(b.topics.state(1), encode(valid(Kind.STATE, 50)))
        assert len(b.poll()) == 1
        sub.push(b.topics.state(1), encode(valid(Kind.STATE, 50 + 5000)))
        sub.push(b.topics.state(1), encode(valid(Kind.STATE, 49)))
        sub.push(b.topics.state(1), encode(valid(Kind.STATE, 51)))
        assert [d.msg.tick for d in b.poll()] == [51]
        assert b.rejected == {b.topics.state(1): 2}
