"""The recorder in a real stack, kill -9 of the recorder, replay -> record -> report determinism."""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest
from mcap.reader import make_reader

from common.messages import MESSAGE_TYPES, decode, schema
from common.topics import Topics
from services.recorder.core import (
    META_RUN,
    META_SEQ,
    ReadStats,
    decode_recorded,
    read_messages,
    read_metadata,
    segments,
)

from .stack_util import ROOT, Up, alive, scenario_variant

pytestmark = pytest.mark.timeout(300)
SUMMARY_FIELDS = ("reached", "t_reached", "t_end", "final", "min_dist", "max_pair_dist", "violations",
                  "contacts", "max_strain")
BEST_EFFORT = ("world/sheet",)  # published with CongestionControl.DROP by the world


def recorder_stack(tmp_path: Path, scenario: Path) -> Path:
    """deploy/stacks/default.toml (the recorder is its first process: started first, stopped last)
    on the given scenario."""
    text = (ROOT / "deploy" / "stacks" / "default.toml").read_text()
    assert 'module = "services.recorder"' in text.partition("[[process]]")[2].partition("[[process]]")[0]
    text = re.sub(r'(?m)^scenario = .*$', f'scenario = "{scenario}"', text)
    path = tmp_path / "stack-rec.toml"
    path.write_text(text)
    return path


def run_with_recorder(tmp_path: Path, t_max: float, ns: str, up_args=()):
    sc = scenario_variant(tmp_path, "paper-s1", t_max=t_max)
    stack = recorder_stack(tmp_path, sc)
    up = Up(str(stack), *up_args, out=tmp_path / "run", ns=ns)  # the supervisor sets FLEXFORM_STACK_FILE
    return up, sc, stack


def wait_recorded(up: Up, run: Path, n: int, timeout: float = 60.0) -> None:
    """Until the recorder's stats say it has written more than n messages (or timeout)."""
    up.wait_log(r"event=ready service=controller", 90)
    stats = run / "stats" / "recorder.json"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if stats.exists() and json.loads(stats.read_text()).get("written", 0) > n:
            return
        time.sleep(0.05)


def per_tick_keys(ns: str, n: int) -> set[str]:
    T = Topics(ns)
    keys = {T.clock(), T.detections(), T.truth(), T.sheet(), T.tracks(), T.status()}
    for i in range(n):
        keys |= {T.odom(i), T.actuation(i), T.state(i), T.cmd(i)}
    return keys


def report(src: Path, out: Path, figures: bool = False) -> dict:
    args = [] if figures else ["--no-figures"]
    r = subprocess.run([sys.executable, "-m", "tools.report", str(src), "--out", str(out), *args],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A short run with one core kept busy by another process the whole time (issue 17: the
    recording must still be complete, and the report agree with the summary)."""
    tmp = tmp_path_factory.mktemp("recorded")
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        up, sc, stack = run_with_recorder(tmp, 3.0, "t-rec")
        try:
            rc, s = up.wait(180)
        finally:
            up.close()
    finally:
        hog.kill()
        hog.wait()
    return tmp / "run", s, sc, stack


def test_recording_has_every_key_all_messages_and_valid_payloads(recorded):
    run, s, sc, stack = recorded
    assert s["t_end"] == pytest.approx(3.0) and s["stack"]["services"]["recorder"]["restarts"] == 0
    path = run / "recording.mcap"
    assert segments(run) == [path]
    with open(path, "rb") as f:  # the mcap library's own reader opens it, summary and all
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        topics = {c.topic for c in summary.channels.values()}
        seqs: dict[str, list[int]] = defaultdict(list)
        for sch, ch, m in reader.iter_messages(log_time_order=False):
            cls = MESSAGE_TYPES[sch.name]
            assert sch.encoding == "jsonschema" and json.loads(sch.data) == schema(cls)
            assert ch.message_encoding == "json"
            msg = decode(cls, m.data)  # validates against the channel's type (what its schema says)
            assert (m.publish_time, m.sequence) == (msg.stamp_ns, msg.seq)
            assert m.log_time >= m.publish_time  # received after sent (one host, one wall clock)
            seqs[ch.topic].append(m.sequence)
    wanted = per_tick_keys("t-rec", 4)
    assert wanted <= topics, wanted - topics
    assert "event=end" in (run / "logs" / "world.log").read_text()  # the world ended the run, said so
    assert Topics("t-rec").events() in topics
    # Every publisher's seq runs 0, 1, ... n-1 without a hole: the recorder got all it sent.
    for topic, got in seqs.items():
        if topic.endswith(BEST_EFFORT):
            assert got == sorted(set(got)) and len(got) >= 0.95 * (got[-1] + 1), topic
        else:
            assert got == list(range(len(got))), topic
    stats = {p.stem: json.loads(p.read_text()) for p in (run / "stats").glob("*.json")}
    T = Topics("t-rec")
    assert len(seqs[T.status()]) == stats["controller"]["ticks"]  # the controller's own count
    assert len(seqs[T.clock()]) in (stats["world"]["tick"], stats["world"]["tick"] + 1)  # published ticks
    # The recorder's accounting agrees, in its stats file and in the finish record.
    rec = stats["recorder"]
    meta = {name: d for _, name, d in read_metadata(path)}
    for books in (rec["channels"], json.loads(meta[META_SEQ]["seq"])["channels"]):
        assert {k: b["count"] for k, b in books.items()} == {k: len(v) for k, v in seqs.items()}
        assert all(b["gaps"] == 0 for k, b in books.items() if not k.endswith(BEST_EFFORT))
    run_meta = meta[META_RUN]
    assert run_meta["scenario_toml"] == Path(sc).read_text()
    assert run_meta["stack_toml"] == Path(stack).read_text()
    assert (run_meta["seed"], run_meta["mode"], run_meta["ns"]) == ("1", "lockstep", "t-rec")
    assert set(json.loads(run_meta["versions"])) >= {"eclipse-zenoh", "mcap", "msgspec", "numpy", "cvxpy", "pymunk"}
    assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?|unknown", run_meta["git_commit"])
    # One end: nothing in the recording after the end tick; every message published is in it.
    assert max(decode_recorded(r).tick for r in read_messages(run)) == s["end_tick"] == 300
    assert s["recording"]["complete"] and s["recording"]["missing"] == {}
    assert s["recording"]["recorded"] == sum(len(v) for v in seqs.values())
    # The report recomputes summary.json's fields from the recording alone, and agrees.
    m = report(run, run / "report", figures=True)
    assert {k: m[k] for k in SUMMARY_FIELDS} == {k: s[k] for k in SUMMARY_FIELDS}
    agreement = json.loads((run / "report" / "agreement.json").read_text())
    assert agreement["disagree"] == [] and agreement["fields"] > len(SUMMARY_FIELDS)
    for name in ("trajectories", "snapshots", "errors", "distances", "qp_time"):
        png = run / "report" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000, name


def test_replay_then_record_gives_the_same_report(recorded, tmp_path):
    run, s, sc, stack = recorded
    out = tmp_path / "replayed"
    out.mkdir()
    replay = subprocess.Popen([sys.executable, "-m", "tools.replay", str(run), "--asap", "--ns", "t-replay",
                               "--wait-for", "recorder"], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True,
                              env={k: v for k, v in os.environ.items() if k != "FLEXFORM_ZENOH_CONNECT"})
    rec = None
    try:
        line = replay.stdout.readline()
        ep = re.search(r"listening on (tcp/127\.0\.0\.1:\d+)", line)
        assert ep, line
        env = {**os.environ, "FLEXFORM_ZENOH_CONNECT": ep.group(1), "FLEXFORM_RUN_DIR": str(out),
               "FLEXFORM_STACK_FILE": str(stack)}
        rec = subprocess.Popen([sys.executable, "-m", "services.recorder", "--scenario", str(sc), "--ns", "t-replay"],
                               cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        text, _ = replay.communicate(timeout=120)
        assert replay.returncode == 0, line + text
        sent = int(re.search(r"done sent=(\d+)", text).group(1))
        deadline = time.monotonic() + 30
        stats = out / "stats" / "recorder.json"
        while time.monotonic() < deadline:  # the recorder rewrites its stats once a second
            if stats.exists() and json.loads(stats.read_text())["written"] >= sent:
                break
            time.sleep(0.1)
        rec.send_signal(signal.SIGINT)
        assert rec.wait(timeout=30) == 0
    finally:
        for p in (replay, rec):
            if p is not None and p.poll() is None:
                p.kill()
    original = list(read_messages(run))
    replayed = list(read_messages(out))
    assert sent == len(original) == len(replayed)
    assert all(r.topic.startswith("flexform/t-replay/") for r in replayed)

    def streams(recs):  # payloads per key under the namespace, in order
        out = defaultdict(list)
        for r in recs:
            out[r.topic.split("/", 2)[2]].append(r.data)
        return out

    assert streams(replayed) == streams(original)  # byte for byte, per key, in order
    a, b = run / "report-a", out / "report-b"
    assert report(run, a) == report(out, b)
    assert (a / "metrics.json").read_bytes() == (b / "metrics.json").read_bytes()


def test_kill_9_of_the_recorder_loses_at_most_a_second(tmp_path):
    # long enough that the restarted recorder joins well before the end, also at 3x real time
    up, sc, stack = run_with_recorder(tmp_path, 15.0, "t-rec-kill")
    run = tmp_path / "run"
    try:
        wait_recorded(up, run, 2500)  # well into the run: the recorder has written a few seconds
        # The stats file is written right after a flush: kill at a random phase of the flush period.
        phase = time.monotonic() + random.uniform(0.0, 1.0)
        while time.monotonic() < phase:
            time.sleep(0.01)
        victim = up.pid("recorder")
        t_kill = time.time_ns()
        os.kill(victim, signal.SIGKILL)
        up.wait_log(r"event=restart service=recorder pid=(\d+)", 30)
        rc, s = up.wait(180)
    finally:
        up.close()
    assert not alive(victim)
    assert s["t_end"] == pytest.approx(15.0), s  # the run went on to its end
    assert s["stack"]["services"]["recorder"]["restarts"] == 1
    first, second = segments(run)
    assert (first.name, second.name) == ("recording.mcap", "recording-1.mcap")
    st = ReadStats([], [])
    before = list(read_messages(first, stats=st))
    assert st.truncated == [str(first)]  # no summary: it was killed
    lost_s = (t_kill - max(r.log_time for r in before)) / 1e9
    print(f"kill -9: last recorded message {lost_s:.3f} s before the kill, {len(before)} messages kept")
    assert 0 <= lost_s <= 1.0
    by_topic = defaultdict(list)
    for r in before:
        by_topic[r.topic].append(r.sequence)
    assert all(v == list(range(len(v))) for k, v in by_topic.items() if not k.endswith(BEST_EFFORT))
    with open(second, "rb") as f:  # the restarted recorder wrote a complete, indexed segment
        reader = make_reader(f)
        assert reader.get_summary() is not None
        after = defaultdict(list)
        for _, ch, m in reader.iter_messages(log_time_order=False):
            after[ch.topic].append((m.sequence, m.log_time))
    clock = Topics("t-rec-kill").clock()
    assert after[clock][0][0] > by_topic[clock][-1]  # it joined mid-run, on the same publishers
    # Joining a running mesh, a subscriber can miss a few messages while its direct links to the
    # publishers come up (Zenoh's switch-over): the recorder counts them as gaps; after that, none.
    books = json.loads({n: d for _, n, d in read_metadata(second)}[META_SEQ]["seq"])["channels"]
    t_settled = min(t for v in after.values() for _, t in v) + 1e9
    for k, v in after.items():
        seq = [q for q, _ in v]
        assert seq == sorted(set(seq)), k
        assert books[k]["missing"] == seq[-1] - seq[0] + 1 - len(seq), k
        late = [q for q, t in v if t > t_settled]
        if not k.endswith(BEST_EFFORT) and late:
            assert late == list(range(late[0], late[0] + len(late))), k
    meta = [(seg, d["segment"]) for seg, name, d in read_metadata(run) if name == META_RUN]
    assert meta == [(0, "0"), (1, "1")]


def test_a_busy_machine_and_a_recorder_paused_3_s_lose_nothing_silently(tmp_path):
    """One core busy with another process for the whole run, and the recorder stopped
    (SIGSTOP) for 3 s mid-run: the summary's account says exactly what the recording lacks,
    per key and tail included (here: nothing), nothing carries a tick after the end, and the
    report agrees with the summary."""
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        up, sc, stack = run_with_recorder(tmp_path, 10.0, "t-rec-busy")
        run = tmp_path / "run"
        try:
            wait_recorded(up, run, 3000)  # well into the run
            victim = up.pid("recorder")
            os.kill(victim, signal.SIGSTOP)
            try:
                time.sleep(3.0)
            finally:
                os.kill(victim, signal.SIGCONT)
            rc, s = up.wait(240)
        finally:
            up.close()
    finally:
        hog.kill()
        hog.wait()
    acc = s["recording"]
    print("recording account:", {k: acc[k] for k in ("complete", "published", "recorded", "missing",
                                                     "arrival_lag_ms", "queue_lag_ms", "most_queued")})
    assert s["t_end"] == pytest.approx(10.0) and not s["interrupted"]  # (not reached by 10 s: rc 1)
    assert acc["no_ledger"] == [] and acc["unchecked"] == {} and acc["surplus"] == {}
    assert acc["arrival_lag_ms"]["max"] > 2000  # the pause is seen: messages waited for the recorder
    # The account, checked against the files and the publishers' own ledgers independently.
    seqs: dict[str, list[int]] = defaultdict(list)
    top = -1
    for r in read_messages(run):
        seqs[r.topic].append(r.sequence)
        top = max(top, decode_recorded(r).tick)
    published: dict[str, int] = defaultdict(int)
    for f in (run / "published").glob("*.json"):
        for k, n in json.loads(f.read_text())["published"].items():
            published[k] += n
    lost = {k: n - len(seqs.get(k, [])) for k, n in published.items() if n > len(seqs.get(k, []))}
    assert acc["missing"] == lost
    assert acc["complete"] == (not lost)
    for k, got in seqs.items():
        if k not in lost:
            assert got == list(range(published[k])), k  # complete: every seq, in order
    assert top <= s["end_tick"]
    # The report agrees with the summary on a complete recording. On one that lost messages
    # (seen once in CI: after the pause the controller's stream stopped reaching the recorder,
    # 538 of 1001 statuses lost, counted exactly above) it may not (it has less to go on), and
    # then it says so (exit 1); its own account of the loss equals the summary's either way.
    r = subprocess.run([sys.executable, "-m", "tools.report", str(run), "--out", str(run / "report"),
                        "--no-figures"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    disagree = json.loads((run / "report" / "agreement.json").read_text())["disagree"]
    assert r.returncode == (1 if disagree else 0), r.stdout + r.stderr
    assert not [d for d in disagree if d.startswith("recording.")], disagree
    if acc["complete"]:
        assert disagree == [], disagree
