"""Where a lockstep tick's wall time goes, from a run's recording.

Every message carries the sender's wall-clock ``stamp_ns`` (taken just before it is
put), so a recording of a one-machine run tells, tick by tick, when each stage of the
chain world -> drivers -> controller -> drivers -> world let its messages go. Times are
relative to the tick's first detections message (the world's first put after its
physics step), medians over the run's ticks:

    odom_last    the world's last odometry put          (world publishes)
    state_last   the last driver's state put            (world -> drivers -> state)
    tracks       the tracker's tracks put               (world -> tracker, in parallel)
    cmd_first    the controller's first command put     (-> controller -> its QP)
    act_last     the last driver's actuation put        (controller -> drivers)
    next_tick    the next tick's first detections put   (drivers -> world -> its step)

`flexform bench stack` prints them for the median lockstep run; across machines the
offsets include the clock offset of the senders.
"""

from __future__ import annotations

import statistics
from pathlib import Path

from common.messages import MessageError
from common.topics import Kind, parse_key
from services.recorder.core import read_header, read_messages

# (label, kind, first or last put of that kind within the tick)
STAGES = (("odom_last", Kind.ODOM, max), ("state_last", Kind.STATE, max), ("tracks", Kind.TRACKS, max),
          ("cmd_first", Kind.CMD, min), ("act_last", Kind.ACTUATION, max))
KINDS = {Kind.DETECTIONS, *(kind for _, kind, _ in STAGES)}


def tick_phases(recording: str | Path, skip: int = 50) -> dict[str, float] | None:
    """Median ms from each tick's first detections put to each stage (module docstring);
    None if the recording holds no complete tick. The first and last `skip` ticks (start-up,
    the end of the run) are left out."""
    stamps: dict[int, dict[Kind, list[int]]] = {}
    for rec in read_messages(recording):
        try:
            kind = parse_key(rec.topic).kind
        except ValueError:
            continue
        if kind not in KINDS:
            continue
        try:
            h = read_header(rec.data)
        except MessageError:
            continue
        stamps.setdefault(h.tick, {}).setdefault(kind, []).append(h.stamp_ns)
    ticks = sorted(stamps)[skip:-skip or None]
    rows: dict[str, list[float]] = {label: [] for label, _, _ in STAGES}
    rows["next_tick"] = []
    for k in ticks:
        now, nxt = stamps[k], stamps.get(k + 1, {})
        if not all(kind in now for kind in KINDS) or Kind.DETECTIONS not in nxt:
            continue  # a tick with a stage missing (a restart, the run's end) says nothing
        t0 = min(now[Kind.DETECTIONS])
        for label, kind, pick in STAGES:
            rows[label].append((pick(now[kind]) - t0) / 1e6)
        rows["next_tick"].append((min(nxt[Kind.DETECTIONS]) - t0) / 1e6)
    if not rows["next_tick"]:
        return None
    out = {label: round(statistics.median(v), 3) for label, v in rows.items()}
    out["ticks"] = len(rows["next_tick"])
    return out
