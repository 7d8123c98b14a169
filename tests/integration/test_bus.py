"""common.bus over real Zenoh sessions, most of them in real separate processes.

Each test gets its own namespace and a free loopback port; every child process is
killed by PID in a finally. Children are tests/integration/bus_child.py.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from common.bus import Bus
from common.messages import Cmd, State, encode

pytestmark = pytest.mark.timeout(60)
REPO = Path(__file__).resolve().parents[2]
WAIT = 15.0  # generous deadline for anything that crosses processes


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred, timeout: float = WAIT, step: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


@pytest.fixture
def net():
    """(namespace, rendezvous endpoint) unique to this test."""
    return f"t-{uuid.uuid4().hex[:10]}", f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def spawn(tmp_path):
    procs: list[subprocess.Popen] = []

    def start(role, ns, service, *, connect=None, listen=None, extra=()):
        args = [sys.executable, "-m", "tests.integration.bus_child", role, "--ns", ns,
                "--service", service, *extra]
        args += ["--connect", connect] if connect else []
        args += ["--listen", listen] if listen else []
        out = open(tmp_path / f"{service}.out", "w+")
        err = open(tmp_path / f"{service}.err", "w+")
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        p = subprocess.Popen(args, cwd=REPO, stdout=out, stderr=err, env=env)
        p.out, p.err = out, err
        procs.append(p)
        return p

    try:
        yield start
    finally:
        for p in procs:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
            p.out.close()
            p.err.close()


def read(f) -> str:
    f.flush()
    f.seek(0)
    return f.read()


def exits_within(p: subprocess.Popen, timeout: float) -> int:
    """The child's return code; on a hang, fail with its thread stacks (faulthandler, USR1)."""
    try:
        return p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.kill(p.pid, signal.SIGUSR1)
        time.sleep(1.0)  # let faulthandler write before we read
        pytest.fail(f"child {p.args[3:7]} still running {timeout}s after the signal:\n"
                    + read(p.err)[-8000:])


def cmd(tick: int, robot: int, u=(1.0, 2.0)) -> Cmd:
    return Cmd(tick=tick, t=0.03 * tick, robot=robot, u=u)


def collect(bus: Bus, want: int, timeout: float = WAIT) -> list:
    got, deadline = [], time.monotonic() + timeout
    while len(got) < want and time.monotonic() < deadline:
        got += bus.recv(timeout=deadline - time.monotonic())
    return got


@pytest.mark.parametrize("wake", [False, True], ids=["callbacks", "waker"])
def test_messages_flow_between_processes_that_all_connect_to_one_listener(net, spawn, wake):
    ns, ep = net
    flag = ["--wake"] if wake else []
    hub = spawn("idle", ns, "hub", listen=ep)
    spawn("echo", ns, "echo-a", connect=ep, extra=["--robots", "0", *flag])
    spawn("echo", ns, "echo-b", connect=ep, extra=["--robots", "1", *flag])
    with Bus("probe", ns, connect=[ep]) as bus:
        alive = bus.watch_alive()
        states = bus.subscribe(bus.topics.state(), State, n_robots=4, wake=wake)
        pubs = [bus.publisher(bus.topics.cmd(i), Cmd) for i in (0, 1)]
        bus.announce()
        assert alive.wait_for({"hub", "echo-a", "echo-b"}, WAIT), alive.alive
        # Seeing a node's token means its subscriptions are in place: the first message counts.
        pubs[0].put(cmd(0, 0, (0.5, 0.25)))
        pubs[1].put(cmd(0, 1, (-1.0, 3.0)))
        got = {d.msg.robot: d.msg for d in collect(bus, 2)}
        assert got[0].p == (0.5, 0.25) and got[1].p == (-1.0, 3.0)
        assert got[0].tick == got[1].tick == 0

        # The rendezvous is only that: with it gone the peers still talk directly.
        os.kill(hub.pid, signal.SIGTERM)
        assert hub.wait(timeout=WAIT) == 0
        assert alive.wait_for({"hub"}, WAIT, present=False)
        for p in pubs:
            p.put(cmd(1, p.key.split("/")[-2] == "1" and 1 or 0))
        got = collect(bus, 2)
        assert sorted((d.msg.robot, d.msg.tick) for d in got) == [(0, 1), (1, 1)]
        assert states.key_expr.endswith("robot/*/state")


def test_liveliness_delete_is_seen_when_a_child_is_killed(net, spawn):
    ns, ep = net
    with Bus("watcher", ns, listen=[ep]) as bus:
        alive = bus.watch_alive("idle-*")
        child = spawn("idle", ns, "idle-1", connect=ep)
        assert alive.wait_for({"idle-1"}, WAIT)
        bus.recv(timeout=0)  # consume the "presence changed" of the appearance
        os.kill(child.pid, signal.SIGKILL)
        t0 = time.monotonic()
        assert bus.recv(timeout=WAIT) == [] and time.monotonic() - t0 < WAIT / 2  # woken early
        assert alive.wait_for({"idle-1"}, WAIT, present=False)
        assert ("idle-1", False) not in alive.poll()  # wait_for already consumed the change
        assert "idle-1" not in alive.alive


def test_garbage_is_counted_per_key_logged_rate_limited_and_never_raised(net, spawn):
    ns, ep = net
    n_garbage = 40
    with Bus("sender", ns, listen=[ep]) as bus:
        alive = bus.watch_alive()
        states = bus.subscribe(bus.topics.state(0), State)
        good = bus.publisher(bus.topics.cmd(0), Cmd)
        bus.announce()
        child = spawn("echo", ns, "echo", connect=ep, extra=["--robots", "0", "--n-robots", "2"])
        assert alive.wait_for({"echo"}, WAIT)
        key = bus.topics.cmd(0)
        bad = [b"not json", b"{}", b'{"tick": -1}',
               encode(Cmd(tick=1, t=0.0, robot=1, u=(0, 0), stamp_ns=1, seq=0)),  # wrong robot key
               b'{"robot":0,"u":[NaN,0],"tick":1,"t":0,"stamp_ns":1,"seq":0}']
        for k in range(n_garbage):
            bus.session.put(key, bad[k % len(bad)])  # a raw Zenoh put, bypassing validation
        good.put(cmd(5, 0))  # same session and key: it arrives after all the garbage
        got = collect(states and bus, 1)
        assert [d.msg.tick for d in got] == [5]
        os.kill(child.pid, signal.SIGTERM)
        assert child.wait(timeout=WAIT) == 0
    counters = json.loads(read(child.out).strip().splitlines()[-1])
    assert counters["rejected"] == {key: n_garbage}
    assert counters["received"] == {key: n_garbage + 1}
    lines = [ln for ln in read(child.err).splitlines() if "event=rejected" in ln]
    # 40 rejections within about a second: logged at most once per REJECT_LOG_PERIOD (1 s), so
    # 1-3 lines, not 40 (a flood of garbage must not flood the log); the counter above is exact
    assert 1 <= len(lines) <= 3, lines
    assert lines[0].startswith("service=echo event=rejected key=" + key)


def signalled_child(net, spawn, extra: list[str], sig) -> tuple[subprocess.Popen, int, bool]:
    """Start an echo child, wait until it is alive, send it sig: (child, exit code, token gone)."""
    ns, ep = net
    with Bus("supervisor", ns, listen=[ep]) as bus:
        alive = bus.watch_alive()
        child = spawn("echo", ns, "echo", connect=ep, extra=extra)
        assert alive.wait_for({"echo"}, WAIT)
        os.kill(child.pid, sig)
        code = exits_within(child, 5.0)
        return child, code, alive.wait_for({"echo"}, WAIT, present=False)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
@pytest.mark.parametrize("wake", [[], ["--wake"]], ids=["callbacks", "waker"])
def test_child_with_subscriber_exits_promptly_on_signal(net, spawn, sig, wake):
    # waker: the signal arrives while the loop sleeps in Zenoh's channel (its handler runs
    # there and kicks the channel)
    child, code, gone = signalled_child(net, spawn, wake, sig)
    assert code == 0 and gone
    assert json.loads(read(child.out).strip().splitlines()[-1])["rejected"] == {}
    assert "event=bus_closed" in read(child.err)


@pytest.mark.parametrize("flags,sig", [(["--no-close"], signal.SIGTERM),
                                        (["--no-signals"], signal.SIGINT),
                                        (["--no-close", "--wake"], signal.SIGTERM),
                                        (["--no-signals", "--wake"], signal.SIGINT)])
def test_child_exits_even_without_close_or_without_our_handlers(net, spawn, flags, sig):
    # --no-close: the exit hook closes the session (else the interpreter hangs at exit);
    # --no-signals: Ctrl-C raises KeyboardInterrupt out of recv and the finally closes.
    child, _, gone = signalled_child(net, spawn, flags, sig)
    assert gone and "event=bus_closed" in read(child.err)


# -- in-process, two real sessions: filter, clock, latest-only, limits ----------------------

@pytest.fixture
def pair(net):
    ns, ep = net
    with Bus("rx", ns, listen=[ep]) as rx, Bus("tx", ns, connect=[ep]) as tx:
        assert rx.watch_alive().wait_for({"tx"}, WAIT) if tx.announce() is None else False
        yield rx, tx


def test_lockstep_filter_drops_and_delays_by_tick_and_still_records_arrival(pair):
    rx, tx = pair
    sub = rx.subscribe(rx.topics.cmd(0), Cmd)
    rx.announce()
    assert tx.watch_alive().wait_for({"rx"}, WAIT)

    def faults(key, msg, now):  # seq%3: 0 pass, 1 drop, 2 delay 2 ticks
        return [[(now, msg)], [], [(now + 2, msg)]][msg.seq % 3]

    rx.set_receive_filter(faults)
    rx.set_clock(0)
    pub = tx.publisher(tx.topics.cmd(0), Cmd)
    for k in range(6):
        pub.put(cmd(k, 0))
    assert wait_until(lambda: rx.received.get(pub.key, 0) == 6)
    assert [d.msg.seq for d in sub.poll()] == [0, 3]
    assert rx.last_tick[pub.key] == 5  # the withheld ones still arrived
    rx.set_clock(1)
    assert rx.poll() == []
    rx.set_clock(2)
    assert [d.msg.seq for d in rx.recv(timeout=0)] == [2, 5]


@pytest.mark.parametrize("wake", [False, True], ids=["callbacks", "waker"])
def test_realtime_delay_wakes_recv_when_the_message_falls_due(pair, wake):
    rx, tx = pair
    sub = rx.subscribe(rx.topics.cmd(0), Cmd, wake=wake)
    rx.announce()
    assert tx.watch_alive().wait_for({"rx"}, WAIT)
    rx.set_receive_filter(lambda key, msg, now: [(now + 0.3, msg)])
    tx.publisher(tx.topics.cmd(0), Cmd).put(cmd(0, 0))
    t0 = time.monotonic()
    got = sub.recv(timeout=WAIT)  # Bus.recv could return early on a presence change
    assert [d.msg.tick for d in got] == [0]
    assert 0.25 < time.monotonic() - t0 < 5.0


def test_latest_only_keeps_the_newest_per_key_and_fifo_overflow_is_counted(pair):
    rx, tx = pair
    latest = rx.subscribe(rx.topics.cmd(), Cmd, latest_only=True)
    small = rx.subscribe(rx.topics.state(0), State, capacity=3)
    rx.announce()
    assert tx.watch_alive().wait_for({"rx"}, WAIT)
    cmds = [tx.publisher(tx.topics.cmd(i), Cmd) for i in (0, 1)]
    st = tx.publisher(tx.topics.state(0), State)
    for k in range(5):
        for i, p in enumerate(cmds):
            p.put(cmd(k, i))
    for k in range(10):
        st.put(State(tick=k, t=0.0, robot=0, p=(0, 0), v=(0, 0)))
    assert wait_until(lambda: sum(rx.received.values()) == 20)
    assert sorted((d.msg.robot, d.msg.tick) for d in latest.poll()) == [(0, 4), (1, 4)]
    assert [d.msg.tick for d in small.poll()] == [7, 8, 9]
    assert rx.overflowed == {st.key: 7}


def test_publisher_guards_types_robot_keys_and_namespace(pair):
    rx, tx = pair
    pub = tx.publisher(tx.topics.cmd(1), Cmd)
    with pytest.raises(ValueError, match="robot 1's key"):
        pub.put(cmd(0, 2))
    with pytest.raises(TypeError):
        pub.put(State(tick=0, t=0.0, robot=1, p=(0, 0), v=(0, 0)))
    with pytest.raises(ValueError, match="outside"):
        tx.publisher("flexform/elsewhere/robot/1/cmd", Cmd)
    sent = [pub.put(cmd(k, 1)) for k in range(3)]
    assert [s.seq for s in sent] == [0, 1, 2] and all(s.stamp_ns > 0 for s in sent)
    tx.close()
    tx.close()  # idempotent
    assert tx.closed and tx.stopping and rx.recv(timeout=0) == []


def test_typed_by_key_subscription_decodes_each_key_and_rejects_odd_keys(pair):
    rx, tx = pair
    everything = rx.subscribe(rx.topics.all(), None, n_robots=2)
    rx.announce()
    assert tx.watch_alive().wait_for({"rx"}, WAIT)
    tx.publisher(tx.topics.cmd(1), Cmd).put(cmd(3, 1))
    tx.publisher(tx.topics.state(0), State).put(State(tick=3, t=0.0, robot=0, p=(0, 0), v=(0, 0)))
    odd = [f"{tx.topics.prefix}/robot/x/cmd", f"{tx.topics.prefix}/no/such/key", tx.topics.cmd(5)]
    robot5 = encode(Cmd(tick=3, t=0.0, robot=5, u=(0, 0), stamp_ns=1, seq=0))
    for key in odd:  # unparseable index, unknown key, robot out of range: rejected, not raised
        tx.session.put(key, robot5)
    assert wait_until(lambda: sum(rx.received.values()) == 5)
    got = {type(d.msg).__name__: d.key for d in everything.poll()}
    assert got == {"Cmd": tx.topics.cmd(1), "State": tx.topics.state(0)}
    assert rx.rejected == dict.fromkeys(odd, 1)


def test_stop_request_ends_recv_but_not_a_presence_wait(pair):
    rx, tx = pair
    watch = rx.watch_alive()
    assert watch.wait_for({"tx"}, WAIT)
    rx.request_stop()
    t0 = time.monotonic()
    assert rx.recv(timeout=WAIT) == [] and time.monotonic() - t0 < 1.0
    tx.close()  # a stopping supervisor must still be able to wait for its children to leave
    assert watch.wait_for({"tx"}, WAIT, present=False)


# -- the waker: a loop sleeping in one subscription's Zenoh channel --------------------------

def test_waker_gets_its_samples_in_order_and_every_other_wake_source_reaches_it(pair, net):
    rx, tx = pair
    cmds = rx.subscribe(rx.topics.cmd(), Cmd, n_robots=4, wake=True)
    states = rx.subscribe(rx.topics.state(0), State)  # a callback subscription beside it
    watch = rx.watch_alive()
    rx.announce()
    assert watch.wait_for({"tx"}, WAIT)
    pub_cmd, pub_state = tx.publisher(tx.topics.cmd(1), Cmd), tx.publisher(tx.topics.state(0), State)
    seen_remotely = []  # every sample the other session gets: kicks must never leave rx's process
    spy = tx.session.declare_subscriber(tx.topics.all(), lambda smp: seen_remotely.append(str(smp.key_expr)))

    t0 = time.monotonic()  # a timeout (the alarm thread's kick), nothing received
    assert cmds.recv(timeout=0.2) == [] and 0.15 < time.monotonic() - t0 < 2.0  # (Bus.recv would
    # also return at the presence changes still coming from the watch's history)

    for k in range(50):  # the waker's own samples, in order, counted once taken
        pub_cmd.put(cmd(k, 1))
    got = collect(rx, 50)
    assert [d.msg.tick for d in got] == list(range(50)) and all(d.key == pub_cmd.key for d in got)
    assert rx.received[pub_cmd.key] == 50 and cmds.poll() == []

    def woken_by(action, recv=rx.recv, until=lambda out: True) -> tuple[list, float]:
        """Sleep in the cmd channel (WAIT = 15 s) while another thread does action after 0.2 s.
        until: recv again while it is False (Bus.recv also returns, empty, at a presence change)."""
        timer = threading.Timer(0.2, action)
        timer.start()
        t0 = time.monotonic()
        out = recv(timeout=WAIT)
        while not until(out) and time.monotonic() - t0 < WAIT:
            out = recv(timeout=WAIT)
        timer.join()
        return out, time.monotonic() - t0

    out, took = woken_by(lambda: pub_state.put(State(tick=0, t=0.0, robot=0, p=(1, 2), v=(0, 0))),
                         until=bool)
    assert [type(d.msg).__name__ for d in out] == ["State"] and took < 5.0  # another subscription
    assert states.poll() == []
    late: list[Bus] = []

    def a_node_joins() -> None:  # a third session whose liveliness token rx watches
        late.append(Bus("late", net[0], connect=[net[1]]))
        late[0].announce()

    out, took = woken_by(a_node_joins, until=lambda out: "late" in watch.alive)
    try:
        assert out == [] and took < 5.0  # a liveliness token came: the loop re-checks who is alive
    finally:
        for b in late:
            b.close()
    assert watch.wait_for({"late"}, WAIT, present=False)
    out, took = woken_by(rx.request_stop, cmds.recv)  # a stop request from another thread
    # (cmds.recv: a subscription's recv does not return at presence changes, only at its own
    # samples, a stop or its timeout)
    assert out == [] and rx.stopping and took < 5.0
    time.sleep(0.2)
    spy.undeclare()
    assert seen_remotely == [pub_cmd.key] * 50 + [pub_state.key]  # tx's own puts, no kick


def test_wakers_take_whole_chunk_wildcards_only_and_each_wakes_its_own_wait(pair):
    """Two wakers (a lockstep driver's odometry and commands): recv() sleeps in the first one's
    channel, the second's Subscription.recv in its own; a stop wakes either."""
    rx, tx = pair
    with pytest.raises(ValueError, match="whole-chunk wildcards"):
        rx.subscribe(rx.topics.prefix + "/robot/dri$*/cmd", Cmd, wake=True)
    first = rx.subscribe(rx.topics.cmd(), Cmd, wake=True)
    second = rx.subscribe(rx.topics.state(), State, wake=True)
    rx.subscribe(rx.topics.odom(), None)  # a callback subscription beside them is still fine
    rx.announce()
    assert tx.watch_alive().wait_for({"rx"}, WAIT)
    pc, ps = tx.publisher(tx.topics.cmd(0), Cmd), tx.publisher(tx.topics.state(0), State)
    assert pc.wait_matched(WAIT) and ps.wait_matched(WAIT)
    ps.put(State(tick=0, t=0.0, robot=0, p=(0.0, 0.0), v=(0.0, 0.0)))
    got = second.recv(timeout=WAIT)  # asleep in the second's channel: its sample wakes it
    assert [d.msg.tick for d in got] == [0]
    pc.put(cmd(0, 0))
    got, deadline = [], time.monotonic() + WAIT
    while not got and time.monotonic() < deadline:  # recv returns early (empty) on a presence change
        got = rx.recv(timeout=WAIT)  # asleep in the first's channel
    assert [d.key for d in got] == [pc.key]
    assert first is rx._waker
    t = threading.Timer(0.2, rx.request_stop)
    t.start()
    t0 = time.monotonic()
    assert second.recv(timeout=30) == [] and time.monotonic() - t0 < 10  # a stop wakes it too
    t.join()
