"""The run's account: what was published against what the recording holds, per key.

Every process writes, when it closes its bus, <run>/published/<service>-<pid>.json with
the number of messages it put on each key (common.bus.write_ledger). The recording's
side is the number of messages per channel in its segments. A key is *checked* when
every process that published on it left a ledger: then published - recorded is exactly
what the recording lost, at the tail of a stream as well as in a gap. A process killed
before it could write one (kill -9) makes the keys of its service *unchecked*: the
recording may or may not hold all of them, and the account says so instead of guessing.

No Zenoh, no clock: ``account(ledgers, recorded, processes)`` is a pure function.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from mcap.reader import make_reader


def read_ledgers(run_dir: Path) -> list[dict]:
    """Every ledger of a run folder (unreadable ones are skipped: their process counts as
    having left none)."""
    out = []
    for f in sorted((Path(run_dir) / "published").glob("*.json")):
        try:
            d = json.loads(f.read_text())
            out.append({"service": str(d["service"]), "pid": int(d["pid"]),
                        "published": {str(k): int(v) for k, v in d["published"].items()}})
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue
    return out


def recorded_counts(files: Iterable[Path]) -> dict[str, int]:
    """Messages per topic over the segments: from each file's summary statistics when it was
    finished, else (a segment cut short by a crash) by reading it through."""
    from services.recorder.core import read_messages

    out: dict[str, int] = {}
    for f in files:
        stats = None
        try:
            with open(f, "rb") as fh:
                summary = make_reader(fh).get_summary()
            if summary is not None and summary.statistics is not None:
                stats = (summary.statistics.channel_message_counts, summary.channels)
        except Exception:  # noqa: BLE001 - no readable summary: count the records instead
            stats = None
        if stats is not None:
            counts, channels = stats
            for cid, n in counts.items():
                topic = channels[cid].topic
                out[topic] = out.get(topic, 0) + n
            continue
        for r in read_messages(f):
            out[r.topic] = out.get(r.topic, 0) + 1
    return out


def account_run(run_dir: Path, processes: list[tuple[str, int]]) -> dict:
    """account() of a run folder: its ledgers against its recording's segments (none: {})."""
    from services.recorder.core import segments

    try:
        files = segments(run_dir)
    except FileNotFoundError:
        files = []
    return {**account(read_ledgers(run_dir), recorded_counts(files), processes), "segments": len(files)}


def account(ledgers: list[dict], recorded: dict[str, int], processes: list[tuple[str, int]]) -> dict:
    """summary.json's `recording` block.

    ledgers: read_ledgers(); recorded: recorded_counts(); processes: (service, pid) of every
    process the run started (a restarted service appears once per pid).

    complete: every key checked and none lost. missing: {key: n} lost on checked keys (tail
    included). unchecked: {key: recorded} on keys whose publisher left no ledger for one of
    its processes, with the processes in `no_ledger`.
    """
    have = {(d["service"], d["pid"]) for d in ledgers}
    no_ledger = sorted({(s, p) for s, p in processes if (s, p) not in have})
    silent_services = {s for s, _ in no_ledger}
    published: dict[str, int] = {}
    owners: dict[str, set[str]] = {}
    for d in ledgers:
        for key, n in d["published"].items():
            published[key] = published.get(key, 0) + n
            owners.setdefault(key, set()).add(d["service"])
    unchecked = {k: recorded.get(k, 0) for k in published if owners[k] & silent_services}
    # recorded keys nobody accounts for: a publisher outside the run (a person's tool) or one
    # that died before its first ledger
    unchecked.update({k: n for k, n in recorded.items() if k not in published})
    checked = [k for k in published if k not in unchecked]
    missing = {k: published[k] - recorded.get(k, 0) for k in checked if published[k] > recorded.get(k, 0)}
    surplus = {k: recorded[k] - published[k] for k in checked if recorded.get(k, 0) > published[k]}
    return {
        "complete": not missing and not unchecked and not surplus,
        "published": sum(published[k] for k in checked),
        "recorded": sum(recorded.values()),
        "missing": dict(sorted(missing.items())),
        "surplus": dict(sorted(surplus.items())),  # more recorded than published: a bug somewhere
        "unchecked": dict(sorted(unchecked.items())),
        "no_ledger": [f"{s} pid {p}" for s, p in no_ledger],
    }
