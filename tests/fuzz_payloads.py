"""Malformed payloads for every subscribed key: each one must be rejected by the bus.

``SUBSCRIBED`` lists what the nodes subscribe (key, message type, n_robots as the
node passes it). ``malformed(kind, rng, last_tick)`` returns one payload that is
invalid *for sure* - a mutation that can never leave a valid message - in one of
the ``CATEGORIES``: random bytes, broken JSON, wrong JSON type, NaN/inf, huge
values, wrong types, missing or unknown fields, wrong array sizes, robot ids that
are unknown or not the key's, unstamped headers, old ticks and far-future ticks
(these two only on keys whose ticks come from the world's clock).
"""

from __future__ import annotations

import copy
import functools
import json
import math
import random

import msgspec

from common import messages as m
from common.bus import MAX_TICKS_AHEAD
from common.topics import Kind, Topics

N = 4  # robots, as the node would be told by its scenario
ROBOT = 1  # the robot index of per-robot keys
OPERATOR = {Kind.TARGET, Kind.FAULTS}  # operator ticks: no old/future tick rule

# kind -> (message type, n_robots the subscribing node passes); who subscribes, in the comment
SUBSCRIBED: dict[Kind, tuple[type[m.Message], int | None]] = {
    Kind.ACTUATION: (m.Actuation, N),  # world
    Kind.ODOM: (m.Odom, N),  # driver
    Kind.CMD: (m.Cmd, N),  # driver
    Kind.DETECTIONS: (m.Detections, None),  # tracker
    Kind.STATE: (m.State, N),  # controller
    Kind.TRACKS: (m.Tracks, None),  # controller
    Kind.TARGET: (m.Target, N),  # controller
    Kind.TRUTH: (m.Truth, N),  # supervisor
    Kind.STATUS: (m.ControllerStatus, None),  # supervisor, monitor
    Kind.EVENTS: (m.Event, None),  # supervisor, monitor
    Kind.SHEET: (m.Sheet, None),  # monitor, recorder
    Kind.FAULTS: (m.FaultPolicyMsg, None),  # every bus (its fault layer)
}


def key_of(topics: Topics, kind: Kind) -> str:
    return topics.for_kind(kind, ROBOT if kind in (Kind.ACTUATION, Kind.ODOM, Kind.CMD, Kind.STATE) else None)


def valid(kind: Kind, tick: int, seq: int = 0) -> m.Message:
    """A message of kind that the subscriber accepts (header stamped, robot = ROBOT)."""
    H = dict(tick=tick, t=tick * 0.01, stamp_ns=1_700_000_000_000_000_000 + seq, seq=seq)
    vec = (0.5, -1.25)
    return {
        Kind.ACTUATION: lambda: m.Actuation(**H, robot=ROBOT, u=vec, braking=False),
        Kind.ODOM: lambda: m.Odom(**H, robot=ROBOT, p=vec, v=(0.1, 0.0)),
        Kind.CMD: lambda: m.Cmd(**H, robot=ROBOT, u=vec),
        Kind.STATE: lambda: m.State(**H, robot=ROBOT, p=vec, v=(0.0, 0.2)),
        Kind.DETECTIONS: lambda: m.Detections(**H, obstacles=[m.Detection(id=0, p=vec, r=0.6)]),
        Kind.TRACKS: lambda: m.Tracks(**H, tracks=[m.Track(
            id=0, p=vec, v=(0.1, 0.1), r=0.6, cov=[float(i == j) * 1e-3 for i in range(4) for j in range(4)],
            age=0.0)]),
        Kind.TARGET: lambda: m.Target(**H, P_d=[(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)], s_d=1.0,
                                      theta_d=0.1),
        Kind.TRUTH: lambda: m.Truth(**H, min_dist_agent_agent=1.4, min_dist_agent_obstacle=2.0,
                                    max_pair_dist=3.0, contact_agent_agent=0, contact_agent_obstacle=0,
                                    contact_object_obstacle=0, max_strain=0.01,
                                    robots=[(float(i), 0.0) for i in range(N)], obstacles=[(5.0, 5.0)]),
        Kind.STATUS: lambda: m.ControllerStatus(
            **H, gamma=0.1, e_s=-0.2, e_theta=0.05, e_g=(0.3, -0.4), e_g_norm=0.5, min_h={"agent_agent": 0.2},
            qp_ms=1.4, tick_ms=2.0, slack=0.0, fallback="", infeasible=False, active=[("agent_agent", 0, 1)],
            reached=False, mode="lockstep"),
        Kind.EVENTS: lambda: m.Event(**H, kind="contact", detail="robot 1 - obstacle 0", data={"d": 0.3}),
        Kind.SHEET: lambda: m.Sheet(**H, nx=2, ny=2, positions=[(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)],
                                    strain_max=0.3, strains=[0.1, 0.2, 0.3]),
        Kind.FAULTS: lambda: m.FaultPolicyMsg(**H, op="set", key_expr="robot/*/cmd", params={"drop": 0.1}),
    }[kind]()


def encode(msg: m.Message) -> bytes:
    return m.encode(msg)


# ---------------------------------------------------------------- mutations (each one invalid)

def _leaves(node, path=()):
    """(path, value) of every scalar leaf under node."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _leaves(v, (*path, i))
    else:
        yield path, node


def _set(d, path, value):
    for p in path[:-1]:
        d = d[p]
    d[path[-1]] = value


def _get(d, path):
    for p in path:
        d = d[p]
    return d


FIXED_TOP = {Kind.TRUTH: "robots", Kind.TARGET: "P_d", Kind.SHEET: "positions"}  # n or nx*ny long


def _fixed_lists(d: dict, kind: Kind) -> list[tuple]:
    """Paths of the lists whose length is part of the schema (any other length is invalid)."""
    out: set[tuple] = set()

    def walk(node, path):
        if isinstance(node, list):
            if len(node) == 2 and all(isinstance(x, float) for x in node):
                out.add(path)  # a Vec2 (valid() keeps every variable-length float list at 3+)
            if path and path[-1] == "cov":
                out.add(path)  # 4x4
            if kind is Kind.STATUS and len(path) == 2 and path[0] == "active":
                out.add(path)  # (label, i, j)
            for i, v in enumerate(node):
                walk(v, (*path, i))
        elif isinstance(node, dict):
            for k, v in node.items():
                walk(v, (*path, k))

    walk(d, ())
    if kind in FIXED_TOP:
        out.add((FIXED_TOP[kind],))
    return sorted(out, key=str)


def _numbers(d):
    return [(p, v) for p, v in _leaves(d) if isinstance(v, int | float) and not isinstance(v, bool)]


@functools.cache
def _required(kind: Kind):
    t = SUBSCRIBED[kind][0]
    info = msgspec.structs.fields(t)
    # stamp_ns / seq have defaults but a missing one reads "never stamped": rejected too
    return [f.name for f in info if f.required or f.name in ("stamp_ns", "seq")]


@functools.lru_cache(maxsize=256)
def _base(kind: Kind, tick: int) -> bytes:
    return encode(valid(kind, tick))


CATEGORIES = ("bytes", "broken_json", "json_type", "nan_inf", "huge", "wrong_type", "missing",
              "unknown_field", "wrong_size", "robot_id", "unstamped", "old_tick", "future_tick", "semantic")


@functools.cache
def applicable(kind: Kind) -> tuple[str, ...]:
    cats = list(CATEGORIES)
    if kind in OPERATOR:
        cats.remove("old_tick")
        cats.remove("future_tick")
    if kind not in (Kind.ACTUATION, Kind.ODOM, Kind.CMD, Kind.STATE):
        cats.remove("robot_id")
    if not _fixed_lists(msgspec.to_builtins(valid(kind, 1)), kind):
        cats.remove("wrong_size")
    if kind not in (Kind.FAULTS, Kind.TARGET):
        cats.remove("semantic")
    return tuple(cats)


def malformed(kind: Kind, rng: random.Random, last_tick: int, cat: str | None = None) -> tuple[str, bytes]:
    """(category, payload) of one invalid payload for a key of kind whose newest tick is last_tick."""
    cat = cat or rng.choice(applicable(kind))
    d = msgspec.json.decode(_base(kind, last_tick if kind not in OPERATOR else 1))
    d["seq"] = rng.randrange(10**6)
    if cat == "bytes":
        n = rng.randrange(0, 200)
        data = rng.randbytes(n)
        return cat, data if not data.strip().startswith(b"{") else b"\x00" + data
    if cat == "broken_json":
        text = json.dumps(d)
        choice = rng.randrange(4)
        if choice == 0:
            return cat, text[: rng.randrange(0, len(text) - 1)].encode()  # a strict prefix of an object
        if choice == 1:
            return cat, (text + rng.choice(["x", "}", ",", " {", "]"])).encode()
        if choice == 2:
            return cat, ("[" * rng.randrange(500, 5000)).encode()
        return cat, text.replace(":", "=", 1).encode()
    if cat == "json_type":
        return cat, json.dumps(rng.choice([[], [1, 2], 3, -1.5, "state", None, True, list(d.values())])).encode()
    if cat == "nan_inf":
        path, _ = rng.choice(_numbers(d))
        _set(d, path, rng.choice([math.nan, math.inf, -math.inf]))
        return cat, json.dumps(d).replace("Infinity", rng.choice(["Infinity", "1e999"])).encode()
    if cat == "huge":
        path, v = rng.choice(_numbers(d))
        if isinstance(v, float):
            _set(d, path, rng.choice([-1, 1]) * (m.LIMIT + 1.0) * 10 ** rng.uniform(0, 300))
        else:
            _set(d, path, rng.choice([2**63 + rng.randrange(10**6), -2 - rng.randrange(10**6)]))  # > every int bound
        return cat, json.dumps(d).encode()
    if cat == "wrong_type":
        path, v = rng.choice(list(_leaves(d)))
        if isinstance(v, str):
            _set(d, path, rng.choice([7, 1.5, [], {}]))
        else:
            _set(d, path, rng.choice(["x", "1.0", [], {"a": 1}, [1, 2, 3]]))
        return cat, json.dumps(d).encode()
    if cat == "missing":
        del d[rng.choice(_required(kind))]
        return cat, json.dumps(d).encode()
    if cat == "unknown_field":
        d[f"bogus_{rng.randrange(1000)}"] = rng.choice([1, "x", None, [1]])
        return cat, json.dumps(d).encode()
    if cat == "wrong_size":
        path = rng.choice(_fixed_lists(d, kind))
        lst = _get(d, path)
        n = len(lst)
        new = rng.choice([k for k in (0, 1, n - 1, n + 1, n + 5) if k != n and k >= 0])
        filler = lst[0] if lst else 0.0
        _set(d, path, (lst + [copy.deepcopy(filler)] * new)[:new])
        return cat, json.dumps(d).encode()
    if cat == "robot_id":
        d["robot"] = rng.choice([r for r in range(N + 3) if r != ROBOT] + [100_001, -1])
        return cat, json.dumps(d).encode()
    if cat == "unstamped":
        d[rng.choice(["stamp_ns", "seq"])] = -1
        return cat, json.dumps(d).encode()
    if cat == "old_tick":
        d["tick"] = rng.randrange(0, last_tick)
        return cat, json.dumps(d).encode()
    if cat == "future_tick":
        d["tick"] = last_tick + MAX_TICKS_AHEAD + 1 + rng.randrange(m.MAX_INT // 2)
        return cat, json.dumps(d).encode()
    if cat == "semantic":  # decodes, but the subscriber must still refuse it
        if kind is Kind.TARGET:
            d["P_d"] = d["P_d"][: rng.choice([1, 2, 3])] if rng.random() < 0.5 else d["P_d"] * 2
        else:
            d.update(rng.choice([
                {"key_expr": "world/truth"}, {"key_expr": "admin/faults"}, {"key_expr": "robot//cmd"},
                {"key_expr": "flexform/x/robot/0/cmd"}, {"params": {"dorp": 0.1}},
                {"params": {"drop": 1.0 + rng.uniform(0.001, 100)}}, {"params": {"delay": -rng.uniform(0.1, 9)}},
                {"params": {"from_tick": 10.0, "to_tick": 5.0}}, {"params": {"from_tick": 1.5}},
                {"op": "clear", "params": {"drop": 0.1}}, {"op": "clear", "key_expr": "world/events"}]))
        return cat, json.dumps(d).encode()
    raise ValueError(cat)
