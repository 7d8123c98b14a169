"""common.faults: seeded, pure fault decisions; policy files and the CLI syntax."""

from __future__ import annotations

import math
import random
from types import SimpleNamespace

import numpy as np
import pytest

from common.faults import (
    BLOCK,
    FaultLayer,
    FaultPolicy,
    check_key,
    load_faults,
    make_policy,
    parse_assignments,
    parse_faults,
)
from common.toml_fields import ConfigError

N = 20_000


def msg(k: int, seq: int | None = None):
    return SimpleNamespace(tick=k, seq=k if seq is None else seq)


def layer(seed: int = 1, **params) -> FaultLayer:
    return FaultLayer([make_policy("robot/*/state", params)], seed=seed)


def decisions(lay: FaultLayer, seqs, key="robot/0/state", lockstep=True):
    return [tuple(at for at, _ in lay.decide(key, msg(s), s, lockstep)) for s in seqs]


def lost(lay: FaultLayer, n: int = N, key="robot/0/state") -> np.ndarray:
    return np.array([not lay.decide(key, msg(s), s, True) for s in range(n)])


def within(count: int, n: int, p: float, sigmas: float = 4.5) -> bool:
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1


# ---------------------------------------------------------------- determinism


def test_decisions_are_a_pure_function_of_seed_key_and_seq():
    params = dict(drop=0.2, delay=2, jitter=2, reorder=0.1, **{"burst.p_enter": 0.05, "burst.p_leave": 0.3})
    seqs = list(range(3 * BLOCK))
    a = decisions(layer(7, **params), seqs)
    shuffled = seqs[:]
    random.Random(3).shuffle(shuffled)  # any order, fresh layer: same answer per seq (burst chain too)
    b = dict(zip(shuffled, decisions(layer(7, **params), shuffled), strict=True))
    assert a == [b[s] for s in seqs]
    assert a != decisions(layer(8, **params), seqs)  # another seed, another run
    assert a != decisions(layer(7, **params), seqs, key="robot/1/state")  # keys independent


def test_no_policy_or_no_match_delivers_now_and_counts_nothing():
    lay = FaultLayer([], seed=1)
    assert lay.decide("robot/0/state", msg(5), 5, True) == [(5, msg(5))]
    lay = layer(drop=1.0)
    assert lay.decide("robot/0/cmd", msg(5), 5, True) == [(5, msg(5))]
    assert lay.counts == {}


def test_protected_keys_are_never_faulted_and_cannot_be_targeted():
    lay = FaultLayer([make_policy("**", {"drop": 1.0})], seed=1)
    for key in ("world/truth", "world/events", "admin/faults", "controller/status", "supervisor/events"):
        assert lay.decide(key, msg(1), 1, True) == [(1, msg(1))]
    assert lay.decide("world/clock", msg(1), 1, True) == []
    for key in ("world/truth", "admin/faults", "world/events", "controller/status", "supervisor/events"):
        with pytest.raises(ConfigError, match="never faulted"):
            check_key(key)


# ---------------------------------------------------------------- rates and bursts


def test_independent_drop_rate():
    for p in (0.1, 0.3):
        assert within(int(lost(layer(2, drop=p)).sum()), N, p)
    assert not lost(layer(drop=0.0), 2000).any() and lost(layer(drop=1.0), 2000).all()


def test_gilbert_elliott_loss_rate_and_burst_lengths():
    p_enter, p_leave = 0.02, 0.25
    gone = lost(layer(3, **{"burst.p_enter": p_enter, "burst.p_leave": p_leave}), 60_000)
    pi_bad = p_enter / (p_enter + p_leave)
    assert abs(gone.mean() - pi_bad) < 0.2 * pi_bad
    edges = np.flatnonzero(np.diff(np.concatenate(([0], gone.astype(int), [0]))))
    runs = edges[1::2] - edges[::2]
    assert abs(runs.mean() - 1 / p_leave) < 0.15 / p_leave  # geometric bursts, mean 1/p_leave
    iid = lost(layer(3, drop=gone.mean()), 60_000)
    assert runs.mean() > 2.5 * (np.diff(np.flatnonzero(np.diff(np.concatenate(([0], iid, [0])))))[::2]).mean()


def test_burst_loss_in_the_bad_state_is_partial():
    full = lost(layer(4, **{"burst.p_enter": 0.05, "burst.p_leave": 0.2}))
    half = lost(layer(4, **{"burst.p_enter": 0.05, "burst.p_leave": 0.2, "burst.loss": 0.5}))
    assert within(int(half.sum()), int(full.sum()), 0.5)
    assert not (half & ~full).any()  # same chain: only bad-state messages may go


# ---------------------------------------------------------------- delays, jitter, reordering


def test_lockstep_delay_counts_ticks_from_the_message_tick():
    lay = layer(delay=3)
    assert lay.decide("robot/0/state", msg(10), 10, True) == [(13, msg(10))]
    assert lay.decide("robot/0/state", msg(11), 20, True) == [(20, msg(11))]  # already late: now
    assert lay.counts == {"robot/0/state": {"dropped": 0, "delayed": 1}}
    assert layer(delay=2.2).decide("robot/0/state", msg(0), 0, True)[0][0] == 3  # rounds up


def test_lockstep_jitter_is_uniform_over_whole_ticks():
    at = np.array(decisions(layer(5, delay=3, jitter=2), range(N))).ravel()
    values, counts = np.unique(at - np.arange(N), return_counts=True)
    assert list(values) == [1, 2, 3, 4, 5]
    assert all(within(int(c), N, 0.2) for c in counts)


def test_realtime_delay_and_jitter_are_milliseconds_from_arrival():
    lay = layer(6, delay=20, jitter=10)
    now = 1000.0
    at = np.array([lay.decide("robot/0/state", msg(k), now, False)[0][0] for k in range(N)]) - now
    assert at.min() >= 0.010 - 1e-12 and at.max() <= 0.030 + 1e-12
    assert abs(at.mean() - 0.020) < 0.0005 and at.std() > 0.005


def test_reordering_holds_some_messages_back_past_the_next():
    at = np.array(decisions(layer(7, reorder=0.2), range(N))).ravel()
    held = at - np.arange(N)
    assert within(int((held == 2).sum()), N, 0.2)
    order = np.argsort(at, kind="stable")  # release order (ties: arrival order)
    assert (np.diff(order) < 0).sum() > 0.1 * N  # some overtaken
    assert not layer(delay=4).decide("robot/0/state", msg(0), 0, True)[0][0] != 4


def test_window_limits_a_policy_to_from_tick_up_to_to_tick():
    lay = layer(drop=1.0, from_tick=100, to_tick=200)
    gone = lost(lay, 300)
    assert not gone[:100].any() and gone[100:200].all() and not gone[200:].any()
    assert lay.counts["robot/0/state"]["dropped"] == 100


def test_policies_on_one_key_compose():
    lay = FaultLayer([make_policy("robot/**", {"delay": 2}), make_policy("robot/0/state", {"delay": 3})], seed=1)
    assert lay.decide("robot/0/state", msg(0), 0, True)[0][0] == 5
    assert lay.decide("robot/1/state", msg(0), 0, True)[0][0] == 2
    lay.set(make_policy("robot/0/state", {"drop": 1.0}))
    assert lay.decide("robot/0/state", msg(1), 1, True) == []


# ---------------------------------------------------------------- the live table


def test_set_replaces_the_same_expression_and_clear_removes_what_it_covers():
    lay = FaultLayer([], seed=1)
    assert lay.set(make_policy("robot/*/cmd", {"drop": 0.5}))
    assert not lay.set(make_policy("robot/*/cmd", {"drop": 0.5}))  # a repeat changes nothing
    assert lay.set(make_policy("robot/*/cmd", {"delay": 1}))
    lay.set(make_policy("robot/*/state", {"delay": 1}))
    lay.set(make_policy("obstacles/tracks", {"delay": 1}))
    assert [p.key for p in lay.policies] == ["robot/*/cmd", "robot/*/state", "obstacles/tracks"]
    assert lay.policies[0].drop == 0.0  # replaced as a whole
    assert lay.clear("robot/**") == 2 and [p.key for p in lay.policies] == ["obstacles/tracks"]
    assert lay.clear() == 1 and lay.policies == []
    assert lay.decide("robot/0/cmd", msg(3), 3, True) == [(3, msg(3))]


def test_params_round_trip_through_the_flat_form():
    pol = make_policy("robot/*/state", {"drop": 0.1, "delay": 3, "jitter": 1, "burst.p_enter": 0.01,
                                        "from_tick": 5, "to_tick": 9})
    assert make_policy(pol.key, pol.params()) == pol
    assert FaultPolicy("x").params() == {}


# ---------------------------------------------------------------- files and the CLI syntax


def test_load_faults_reads_a_policy_file(tmp_path):
    f = tmp_path / "f.toml"
    f.write_text('[[fault]]\nkey = "robot/*/state"\ndrop = 0.1\ndelay = 3\njitter = 1\n'
                 'burst = { p_enter = 0.01, p_leave = 0.2, loss = 0.9 }\nfrom_tick = 10\nto_tick = 20\n'
                 '[[fault]]\nkey = "obstacles/tracks"\ndelay = 10\n')
    a, b = load_faults(f)
    assert (a.key, a.drop, a.delay, a.jitter, a.burst_p_enter, a.burst_p_leave, a.burst_loss,
            a.from_tick, a.to_tick) == ("robot/*/state", 0.1, 3.0, 1.0, 0.01, 0.2, 0.9, 10, 20)
    assert b == FaultPolicy("obstacles/tracks", delay=10.0)
    assert load_faults(_write(tmp_path, "")) == ()


def _write(tmp_path, text: str, name: str = "bad.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("text,field", [
    ('[[fault]]\nkey = "robot/*/state"\ndrop = 1.5\n', "fault[0].drop"),
    ('[[fault]]\nkey = "robot/*/state"\ndrop = "lots"\n', "fault[0].drop"),
    ('[[fault]]\nkey = "robot/*/state"\ndelay = -1\n', "fault[0].delay"),
    ('[[fault]]\nkey = "robot/*/state"\nlatency = 3\n', "fault[0].latency"),
    ('[[fault]]\ndrop = 0.1\n', "fault[0].key"),
    ('[[fault]]\nkey = "robot//state"\n', "fault[0].key"),
    ('[[fault]]\nkey = "flexform/x/robot/0/cmd"\n', "fault[0].key"),
    ('[[fault]]\nkey = "world/truth"\ndrop = 0.5\n', "fault[0].key"),
    ('[[fault]]\nkey = "robot/*/cmd"\nburst = 0.3\n', "fault[0].burst"),
    ('[[fault]]\nkey = "robot/*/cmd"\nburst = { p_enter = 2.0 }\n', "fault[0].burst.p_enter"),
    ('[[fault]]\nkey = "robot/*/cmd"\nburst = { length = 3 }\n', "fault[0].burst.length"),
    ('[[fault]]\nkey = "robot/*/cmd"\nfrom_tick = 10\nto_tick = 10\n', "fault[0].to_tick"),
    ('[[fault]]\nkey = "robot/*/cmd"\nfrom_tick = 1.5\n', "fault[0].from_tick"),
    ('[[fault]]\nkey = "robot/*/cmd"\nreorder = 1.01\n', "fault[0].reorder"),
    ('fault = 3\n', "fault"),
    ('fault = [1]\n', "fault[0]"),
    ('faults = []\n', "faults"),
    ('[[fault]\nkey = 1\n', "(file)"),
])
def test_bad_fault_files_name_the_file_and_the_field(tmp_path, text, field):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_faults(path)
    assert e.value.field == field and e.value.source == str(path)
    assert str(e.value).startswith(f"{path}: {field}: ") and "\n" not in str(e.value)


def test_unreadable_or_missing_fault_files(tmp_path):
    with pytest.raises(ConfigError, match="no such faults file"):
        load_faults(tmp_path / "nope.toml")
    (tmp_path / "dir.toml").mkdir()
    with pytest.raises(ConfigError, match="unreadable"):
        load_faults(tmp_path / "dir.toml")
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ConfigError, match="unreadable"):
        load_faults(tmp_path / "bin.toml")


def test_cli_assignments():
    assert parse_assignments(["drop=0.1", "delay=3", "burst.p_enter=0.01"]) == \
        {"drop": 0.1, "delay": 3.0, "burst.p_enter": 0.01}
    for words, field in ((["drop"], "drop"), (["drop=lots"], "drop"), (["=3"], "=3")):
        with pytest.raises(ConfigError) as e:
            parse_assignments(words)
        assert e.value.field == field
    with pytest.raises(ConfigError, match="unknown fault parameter"):
        make_policy("robot/*/cmd", parse_assignments(["dorp=0.1"]), "flexform faults set")


def test_parse_faults_accepts_an_empty_table():
    assert parse_faults({}) == ()
