"""Driver hosts in the stack file and the access-control table (robots_per_process = K)."""

from __future__ import annotations

from dataclasses import replace

from common.acl import access_control, grants, may
from common.topics import Topics
from deploy.graph import ports_of, stack_grants
from deploy.stack import STACK_DIR, load_stack

NS = "t-hosts"
T = Topics(NS)


def driver_spec(k: int):
    stack = load_stack(STACK_DIR / "default.toml")
    return stack, replace(next(sp for sp in stack.processes if sp.per_robot), robots_per_process=k)


def test_groups_name_each_host_by_its_robots():
    _, one = driver_spec(1)
    assert one.groups(3) == [("driver-0", (0,)), ("driver-1", (1,)), ("driver-2", (2,))]
    _, five = driver_spec(5)
    assert five.groups(12) == [("drivers-0-4", (0, 1, 2, 3, 4)), ("drivers-5-9", (5, 6, 7, 8, 9)),
                               ("drivers-10-11", (10, 11))]
    assert five.groups(3) == [("drivers-0-2", (0, 1, 2))]
    assert five.bus_names(3) == ["driver-0", "driver-1", "driver-2"]  # what the others see


def test_a_host_may_put_only_its_robots_keys_and_speak_only_as_them():
    stack, spec = driver_spec(3)
    stack = replace(stack, processes=tuple(spec if sp.per_robot else sp for sp in stack.processes))
    table = stack_grants(stack, NS, 6)
    who = {g.identity for g in table}
    assert {"drivers-0-2", "drivers-3-5"} <= who and not any(w.startswith("driver-") for w in who)
    for i in range(6):
        host = "drivers-0-2" if i < 3 else "drivers-3-5"
        other = "drivers-3-5" if i < 3 else "drivers-0-2"
        assert may(table, host, "put", T.state(i)) and may(table, host, "put", T.actuation(i))
        assert not may(table, other, "put", T.state(i)) and not may(table, other, "sub", T.cmd(i))
        assert may(table, host, "speak", f"driver-{i}") and not may(table, other, "speak", f"driver-{i}")
    acl = access_control(NS, table, by="usernames")
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["drivers-3-5:token"]["key_exprs"] == [T.alive(f"driver-{i}") for i in (3, 4, 5)]
    assert rules["controller:token"]["key_exprs"] == [T.alive("controller")]
    # one per robot, as before: each driver-<i> its own name
    plain = grants(NS, [ports_of(sp.module) for sp in load_stack(STACK_DIR / "default.toml").processes], 2)
    assert may(plain, "driver-1", "speak", "driver-1") and not may(plain, "driver-1", "speak", "driver-0")


def test_keys_init_makes_the_hosts_certificates(tmp_path):
    import subprocess
    import sys

    from common.keys import check

    r = subprocess.run([sys.executable, "-m", "tools.cli", "keys", "init", str(tmp_path / "k"), "--robots", "5",
                        "--robots-per-process", "2"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    made = sorted(p.stem for p in (tmp_path / "k").glob("driver*.crt"))
    assert made == ["drivers-0-1", "drivers-2-3", "drivers-4-4"]
    check(tmp_path / "k", made)  # raises if one is missing, foreign or unreadable


def test_a_drivers_bad_robots_or_name_is_one_line_and_exit_2():
    import subprocess
    import sys

    for args, says in ((["--robots", "1,x"], "--robots: expected distinct robot indices"),
                       (["--robots", "1,1"], "--robots: expected distinct robot indices"),
                       (["--robots", "0,1", "--name", "a/b"], "--name: service name 'a/b'"),
                       (["--robot", "1", "--name", "x"], "--name names a host of several robots"),
                       (["--robots", "0,9"], "robot 9 outside [0, 4)")):
        r = subprocess.run([sys.executable, "-m", "services.driver", "--scenario", "paper-s1", *args],
                           capture_output=True, text=True, timeout=60)
        errors = [ln for ln in r.stderr.splitlines() if "error:" in ln]
        assert r.returncode == 2 and len(errors) == 1 and says in errors[0], (args, r.stderr)
