"""The secure profile's access control (common/acl.py): the table, and a real Zenoh router
that enforces it on its clients (usrpwd), in this process."""

from __future__ import annotations

import json
import socket
import time

import pytest

from common.acl import access_control, grants, may
from common.topics import Topics
from deploy.graph import ports_of
from deploy.stack import STACK_DIR, load_stack

NS, N = "t-acl", 4
T = Topics(NS)


@pytest.fixture(scope="module")
def table():
    stack = load_stack(STACK_DIR / "default.toml")
    return grants(NS, [ports_of(sp.module) for sp in stack.processes], N)


def putters(table, key):
    return sorted({g.identity for g in table if g.verb == "put" and may(table, g.identity, "put", key)})


def test_who_may_put_each_key(table):
    assert putters(table, T.state(1)) == ["driver-1"]  # not another robot's
    assert putters(table, T.actuation(2)) == ["driver-2"]
    assert putters(table, T.cmd(0)) == ["controller"]
    assert putters(table, T.status()) == ["controller"]
    assert putters(table, T.tracks()) == ["tracker"]
    assert putters(table, T.faults()) == ["admin"]
    assert putters(table, T.target()) == ["admin"]
    assert putters(table, T.supervisor_events()) == ["supervisor"]
    for key in (T.truth(), T.sheet(), T.odom(3), T.clock(), T.detections(), T.events()):
        assert putters(table, key) == ["world"], key
    for who in ("recorder", "monitor"):  # observers only
        assert not [g for g in table if g.identity == who and g.verb == "put"]
    assert may(table, "recorder", "sub", T.cmd(2)) and may(table, "monitor", "sub", T.truth())
    assert not may(table, "driver-1", "sub", T.cmd(2))  # a driver hears its own robot's commands


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_router_with_the_table_refuses_the_wrong_roles(table, tmp_path):
    zenoh = pytest.importorskip("zenoh")
    ep = f"tcp/127.0.0.1:{free_port()}"
    users = {"driver-1": "p1", "driver-2": "p2", "tracker": "pt", "recorder": "pr", "world": "pw", "controller": "pc"}
    creds = tmp_path / "credentials"
    creds.write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    creds.chmod(0o600)
    conf = {"mode": "router", "listen": {"endpoints": [ep]}, "scouting": {"multicast": {"enabled": False}},
            "transport": {"auth": {"usrpwd": {"dictionary_file": str(creds)}}},
            "access_control": access_control(NS, table, by="usernames")}

    def client(user: str):
        c = {"mode": "client", "connect": {"endpoints": [ep]}, "scouting": {"multicast": {"enabled": False}},
             "transport": {"auth": {"usrpwd": {"user": user, "password": users[user]}}}}
        return zenoh.open(zenoh.Config.from_json5(json.dumps(c)))

    router = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    sessions, subs = [], []
    try:
        sessions = [client(u) for u in ("controller", "driver-2", "world", "driver-1", "tracker", "recorder")]
        ctl, d2, world, d1, tracker, recorder = sessions
        listen = {"state": (ctl, T.state()), "cmd": (d2, T.cmd(2)), "faults": (world, T.faults())}
        subs = {k: s.declare_subscriber(key, zenoh.handlers.FifoChannel(10_000)) for k, (s, key) in listen.items()}
        tokens = ctl.liveliness().declare_subscriber(T.alive(), history=True, handler=zenoh.handlers.FifoChannel(100))
        sends = [(d1, T.state(1), "state"),  # allowed
                 (d1, T.state(2), "state"),  # driver-1 as robot 2
                 (tracker, T.cmd(2), "cmd"),  # the tracker commanding a robot
                 (recorder, T.faults(), "faults")]  # the recorder changing the fault policy
        pubs = [(s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK), key, what)
                for s, key, what in sends]
        rogue_token = tracker.liveliness().declare_token(T.alive("controller"))
        deadline = time.monotonic() + 10
        while not pubs[0][0].matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        for _ in range(200):
            for pub, _key, _what in pubs:
                pub.put(b"x")
        # Each sender's own token, after its messages on the same link: once the router has
        # passed it, it has judged every message sent before it (no time bound to guess).
        own = [s.liveliness().declare_token(T.alive(who)) for s, who in ((d1, "driver-1"), (tracker, "tracker"),
                                                                          (recorder, "recorder"))]
        got: dict[str, int] = {}
        seen: set[str] = set()
        while ({T.alive(w) for w in ("driver-1", "tracker", "recorder")} - seen or got.get(T.state(1), 0) < 200) \
                and time.monotonic() < deadline + 20:
            for sub in subs.values():
                while (s := sub.try_recv()) is not None:
                    got[str(s.key_expr)] = got.get(str(s.key_expr), 0) + 1
            while (s := tokens.try_recv()) is not None:
                seen.add(str(s.key_expr))
            time.sleep(0.01)  # polling the channels, not a wait for time to pass
        for t in own:
            t.undeclare()
        rogue_token.undeclare()
        tokens.undeclare()
    finally:
        for sub in (subs.values() if isinstance(subs, dict) else []):
            sub.undeclare()
        for s in sessions:
            s.close()
        router.close()
    assert got == {T.state(1): 200}, got  # every rogue message refused, the allowed one all there
    assert seen == {T.alive(w) for w in ("driver-1", "tracker", "recorder")}, seen  # a token only under one's own name
