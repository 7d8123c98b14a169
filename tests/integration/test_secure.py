"""A secure stack (security = "usrpwd"): a router with the ACL of common/acl.py, every process
its client with its own login. Rogues mid-run change nothing: the run's digests equal those of
the same run without them, and the recording holds none of their messages."""

from __future__ import annotations

import json
import re
import stat
import threading

import pytest
from mcap.reader import make_reader

from common.messages import Cmd, FaultPolicyMsg, State, encode
from common.topics import Topics

from .stack_util import ROOT, Up, scenario_variant

pytestmark = pytest.mark.timeout(300)


def secure_stack(tmp_path, sc) -> str:
    text = (ROOT / "deploy" / "stacks" / "default.toml").read_text()
    text = text.replace('scenario = "paper-s1"', f'scenario = "{sc}"\nsecurity = "usrpwd"')
    text = re.sub(r"(?m)^rt_priority = \d+", "", text)  # lockstep: the same run at any priority
    path = tmp_path / "secure.toml"
    path.write_text(text)
    return str(path)


def counts(run_dir) -> dict[str, int]:
    out: dict[str, int] = {}
    with open(run_dir / "recording.mcap", "rb") as f:
        for _schema, channel, _msg in make_reader(f).iter_messages():
            key = channel.topic.split("/", 2)[2]  # without flexform/<ns>/
            out[key] = out.get(key, 0) + 1
    return out


def rogues(endpoint: str, ns: str, creds_file, stop: threading.Event, report: dict) -> None:
    """Each rogue of the issue, 1000 messages each, while the run goes on."""
    import zenoh

    T = Topics(ns)
    logins = dict(line.split(":", 1) for line in creds_file.read_text().splitlines())

    def session(user: str | None, password: str | None):
        c = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}}
        if user is not None:
            c["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
        return zenoh.open(zenoh.Config.from_json5(json.dumps(c)))

    for label, user, password in (("no credentials", None, None), ("wrong password", "driver-1", "guess")):
        try:
            session(user, password).close()
            report[label] = "opened"
        except Exception as e:  # zenoh.ZError: refused at the handshake
            report[label] = f"refused: {str(e)[:60]}"
    wrong_role = [("driver-1", T.state(2), State(tick=50, t=0.5, stamp_ns=1, seq=1, robot=2, p=(0.0, 0.0), v=(0.0, 0.0))),
                  ("tracker", T.cmd(0), Cmd(tick=50, t=0.5, stamp_ns=1, seq=1, robot=0, u=(5.0, 5.0))),
                  ("recorder", T.faults(), FaultPolicyMsg(tick=0, t=0.0, stamp_ns=1, seq=1, op="set",
                                                          key_expr="**", params={"drop": 1.0}))]
    for user, key, msg in wrong_role:
        s = session(user, logins[user].strip())
        try:
            pub = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for _ in range(1000):
                pub.put(encode(msg))
            report[f"{user} -> {key}"] = "sent 1000"
        finally:
            s.close()


def test_rogues_change_nothing_on_a_secure_run(tmp_path):
    sc = scenario_variant(tmp_path, "paper-s1", t_max=4.0)
    stack = secure_stack(tmp_path, sc)
    results = {}
    for name in ("quiet", "rogues"):
        up = Up(stack, out=tmp_path / name, ns=f"t-secure-{name}")
        try:
            report: dict = {}
            if name == "rogues":
                up.wait_log(r"event=ready service=controller", 60)
                creds = tmp_path / name / "credentials"
                assert stat.S_IMODE(creds.stat().st_mode) == 0o600
                rogues(f"tcp/127.0.0.1:{up.port()}", f"t-secure-{name}", creds, threading.Event(), report)
            rc, summary = up.wait(timeout=200)
        finally:
            up.close()
        assert rc == 1 and summary["t_end"] == pytest.approx(4.0), up.output  # t_max, not reached: exit 1
        results[name] = (summary, counts(tmp_path / name), report)
    (quiet, c_quiet, _), (loud, c_loud, report) = results["quiet"], results["rogues"]
    assert report["no credentials"].startswith("refused"), report
    assert report["wrong password"].startswith("refused"), report
    assert loud["stack"]["digests"] == quiet["stack"]["digests"]
    assert loud["stack"]["rejected"] == 0  # nothing reached a node to be rejected
    assert c_loud == c_quiet  # the recording holds none of the rogues' messages
    assert loud["faults"] == quiet["faults"]
    for name in ("quiet", "rogues"):  # never printed or logged
        password = (tmp_path / name / "credentials").read_text().splitlines()[0].split(":", 1)[1]
        for f in [*(tmp_path / name / "logs").iterdir(), tmp_path / name / "stack.json",
                  tmp_path / name / "summary.json"]:
            assert password not in f.read_text(), f
