"""Recorder core without Zenoh: seq accounting, segments, schemas, metadata, crash tolerance."""

from __future__ import annotations

import io
import json

import msgspec
import pytest
from mcap.reader import make_reader

from common.messages import Clock, Odom, Truth, encode, schema
from common.topics import Topics
from services.recorder.core import (
    META_RUN,
    META_SEQ,
    ChannelBook,
    RecorderCore,
    open_next_segment,
    read_messages,
    read_metadata,
    segment_path,
    segments,
)
from tools.replay import rewrite, schedule, selected

T = Topics("unit")


def clock(k: int, seq: int | None = None) -> bytes:
    return encode(Clock(tick=k, t=k * 0.01, dt=0.01, stamp_ns=1_000 + k, seq=k if seq is None else seq))


def odom(i: int, k: int) -> bytes:
    return encode(Odom(tick=k, t=k * 0.01, robot=i, p=(float(i), 0.5), v=(0.0, 0.0), stamp_ns=2_000 + k, seq=k))


def book(seqs) -> ChannelBook:
    b = ChannelBook()
    for s in seqs:
        b.observe(s)
    return b


# ------------------------------------------------------------------ seq accounting

def test_contiguous_seq_has_no_gaps():
    b = book(range(100))
    assert (b.count, b.first_seq, b.last_seq, b.gaps, b.missing, b.sessions) == (100, 0, 99, 0, 0, 1)


def test_a_jump_is_a_gap_counting_what_it_skipped():
    b = book([0, 1, 2, 5, 6, 10])
    assert (b.gaps, b.missing, b.count) == (2, 2 + 3, 6)


def test_a_drop_to_zero_is_a_new_publisher_session_not_a_gap():
    b = book([0, 1, 2, 3, 0, 1, 2])
    assert (b.gaps, b.missing, b.sessions, b.count) == (0, 0, 2, 7)


def test_a_restarted_publisher_that_lost_its_first_messages_is_a_gap():
    b = book([0, 1, 2, 3, 2, 3])  # the new session's 0 and 1 never arrived
    assert (b.sessions, b.gaps, b.missing) == (2, 1, 2)


def test_joining_mid_stream_is_not_a_gap_but_shows_in_first_seq():
    b = book([40, 41, 42])
    assert (b.first_seq, b.gaps, b.missing) == (40, 0, 0)


# ------------------------------------------------------------------ segments

def test_segments_never_overwrite(tmp_path):
    base = tmp_path / "recording.mcap"
    names = []
    for k in range(3):
        path, seg, f = open_next_segment(base)
        f.write(f"segment {k}".encode())
        f.close()
        names.append((path.name, seg))
    assert names == [("recording.mcap", 0), ("recording-1.mcap", 1), ("recording-2.mcap", 2)]
    assert (tmp_path / "recording.mcap").read_bytes() == b"segment 0"
    assert segment_path(base, 12).name == "recording-12.mcap"


def test_run_dir_segments_in_numeric_order(tmp_path):
    for name in ("recording-10.mcap", "recording.mcap", "recording-2.mcap", "recording-x.mcap", "other.mcap"):
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in segments(tmp_path)] == ["recording.mcap", "recording-2.mcap", "recording-10.mcap"]
    assert segments(tmp_path / "other.mcap") == [tmp_path / "other.mcap"]
    with pytest.raises(FileNotFoundError):
        segments(tmp_path / "missing")


# ------------------------------------------------------------------ writing

def record(stream, items, meta=None, finish=True) -> RecorderCore:
    core = RecorderCore(stream, meta if meta is not None else {"scenario_toml": "name = 'x'", "seed": "3"})
    for key, data, t in items:
        core.add(key, data, t)
    if finish:
        core.finish()
    return core


def test_channels_schemas_and_message_fields():
    buf = io.BytesIO()
    items = [(T.clock(), clock(k), 10_000 + k) for k in range(5)]
    items += [(T.odom(i), odom(i, k), 20_000 + k) for k in range(3) for i in range(4)]
    core = record(buf, items)
    assert core.written == 17
    buf.seek(0)
    reader = make_reader(buf)
    summary = reader.get_summary()
    assert sorted(c.topic for c in summary.channels.values()) == sorted([T.clock(), *[T.odom(i) for i in range(4)]])
    assert {s.name for s in summary.schemas.values()} == {"Clock", "Odom"}  # one schema per type
    for s in summary.schemas.values():
        assert s.encoding == "jsonschema"
        assert json.loads(s.data) == schema({"Clock": Clock, "Odom": Odom}[s.name])
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    msgs = list(reader.iter_messages(topics=[T.clock()]))
    assert [m.sequence for _, _, m in msgs] == [0, 1, 2, 3, 4]
    assert [m.publish_time for _, _, m in msgs] == [1_000 + k for k in range(5)]  # the message's stamp_ns
    assert [m.log_time for _, _, m in msgs] == [10_000 + k for k in range(5)]  # receive time
    assert msgs[2][2].data == clock(2)  # the bytes as they crossed Zenoh
    assert summary.statistics.message_count == 17


def test_metadata_records_run_info_and_seq_accounting():
    buf = io.BytesIO()
    items = [(T.clock(), clock(k), k) for k in (0, 1, 2, 4)]  # seq 3 missing
    record(buf, items, meta={"scenario_toml": "name = 'x'", "seed": "3", "git_commit": "abc"})
    buf.seek(0)
    meta = {m.name: m.metadata for m in make_reader(buf).iter_metadata()}
    assert meta[META_RUN] == {"scenario_toml": "name = 'x'", "seed": "3", "git_commit": "abc"}
    seq = json.loads(meta[META_SEQ]["seq"])
    assert seq["channels"][T.clock()] == {"count": 4, "first_seq": 0, "last_seq": 4, "gaps": 1, "missing": 1,
                                          "sessions": 1}
    assert (seq["written"], seq["gaps"], seq["missing"]) == (4, 1, 1)


def test_invalid_payloads_are_counted_not_written():
    unstamped = encode(Clock(tick=1, t=0.01, dt=0.01), check=False)
    bad_value = msgspec.json.encode({"tick": 1, "t": 0.01, "dt": -1.0, "stamp_ns": 5, "seq": 0})
    buf = io.BytesIO()
    core = record(buf, [(T.clock(), b"not json", 1), (T.clock(), unstamped, 2), (T.clock(), bad_value, 3),
                        (T.truth(), clock(0), 4),  # a Clock on the truth key
                        ("flexform/unit/no/such/key", clock(0), 5),
                        (T.clock(), clock(0), 6)])
    assert core.written == 1
    assert core.rejected == {T.clock(): 3, T.truth(): 1, "flexform/unit/no/such/key": 1}
    buf.seek(0)
    assert [c.topic for c in make_reader(buf).get_summary().channels.values()] == [T.clock(), T.truth()]


def test_a_crash_loses_only_what_was_not_flushed(tmp_path):
    buf = io.BytesIO()
    core = RecorderCore(buf, {"seed": "1"})
    for k in range(50):
        core.add(T.clock(), clock(k), k)
    core.flush()
    flushed = buf.getvalue()  # what a kill -9 leaves on disk right after a flush
    for k in range(50, 80):
        core.add(T.clock(), clock(k), k)  # still in the chunk being built
    assert buf.getvalue() == flushed
    cut = tmp_path / "recording.mcap"
    cut.write_bytes(flushed)
    got = list(read_messages(cut))
    assert [r.sequence for r in got] == list(range(50))
    assert read_metadata(cut) == [(0, META_RUN, {"seed": "1"})]
    # a chunk torn in the middle of its write: the earlier chunks still read
    core.flush()
    torn = buf.getvalue()[: len(flushed) + (len(buf.getvalue()) - len(flushed)) // 2]
    cut.write_bytes(torn)
    from services.recorder.core import ReadStats

    st = ReadStats([], [])
    assert [r.sequence for r in read_messages(cut, stats=st)] == list(range(50))
    assert st.truncated == [str(cut)]


def test_segments_read_in_order_as_one_recording(tmp_path):
    for k, seqs in enumerate([range(0, 10), range(15, 20)]):
        path, _, f = open_next_segment(tmp_path / "recording.mcap")
        record(f, [(T.clock(), clock(s), s) for s in seqs], meta={"segment": str(k)})
        f.close()
    got = list(read_messages(tmp_path))
    assert [r.sequence for r in got] == [*range(10), *range(15, 20)]
    assert [r.segment for r in got] == [0] * 10 + [1] * 5
    assert [(seg, d["segment"]) for seg, name, d in read_metadata(tmp_path) if name == META_RUN] == [(0, "0"), (1, "1")]


def test_truth_with_none_distances_round_trips():
    data = encode(Truth(tick=0, t=0.0, min_dist_agent_agent=1.0, min_dist_agent_obstacle=None, max_pair_dist=None,
                        contact_agent_agent=0, contact_agent_obstacle=0, contact_object_obstacle=0, max_strain=0.0,
                        robots=[(0.0, 0.0)] * 3, obstacles=[], stamp_ns=1, seq=0))
    buf = io.BytesIO()
    assert record(buf, [(T.truth(), data, 1)]).written == 1


# ------------------------------------------------------------------ replay helpers

def test_replay_rewrites_namespace_and_selects_keys():
    assert rewrite("flexform/run-a/robot/2/state", "r2") == ("run-a", "flexform/r2/robot/2/state")
    assert rewrite("flexform/run-a/world/clock", None) == ("run-a", "flexform/run-a/world/clock")
    assert selected("flexform/a/robot/2/state", ["robot/*/state"])
    assert not selected("flexform/a/robot/2/cmd", ["robot/*/state", "world/truth"])
    assert selected("flexform/a/robot/2/cmd", None)


def test_replay_schedule_keeps_timing_scaled_and_monotone():
    lt = [1_000_000_000, 1_500_000_000, 1_490_000_000, 3_000_000_000]  # a receive stamp that jittered back
    assert schedule(lt, 1.0) == pytest.approx([0.0, 0.5, 0.5, 2.0])
    assert schedule(lt, 2.0) == pytest.approx([0.0, 0.25, 0.25, 1.0])
    assert schedule(lt, None) == [0.0] * 4
