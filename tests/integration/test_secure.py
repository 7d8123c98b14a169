"""A secure stack: a router with the ACL of common/acl.py, every process its client under its own
name (security = "usrpwd": a password each; "mtls": a certificate each). Rogues mid-run change
nothing: the run's digests equal those of the same run without them, and the recording holds
none of their messages."""

from __future__ import annotations

import json
import re
import stat

import pytest
from mcap.reader import make_reader

from common.keys import client_tls, init
from common.messages import Cmd, FaultPolicyMsg, State, encode
from common.topics import Topics

from .stack_util import ROOT, Up, scenario_variant

pytestmark = pytest.mark.timeout(300)


def secure_stack(tmp_path, sc, security: str, keys=None, realtime: bool = False) -> str:
    text = (ROOT / "deploy" / "stacks" / "default.toml").read_text()
    extra = f'security = "{security}"' + (f'\nkeys = "{keys}"' if keys else "")
    text = text.replace('scenario = "paper-s1"', f'scenario = "{sc}"\n{extra}')
    if not realtime:
        text = re.sub(r"(?m)^rt_priority = \d+", "", text)  # lockstep: the same run at any priority
    path = tmp_path / f"{security}.toml"
    path.write_text(text)
    return str(path)


def counts(run_dir) -> dict[str, int]:
    out: dict[str, int] = {}
    with open(run_dir / "recording.mcap", "rb") as f:
        for _schema, channel, _msg in make_reader(f).iter_messages():
            key = channel.topic.split("/", 2)[2]  # without flexform/<ns>/
            out[key] = out.get(key, 0) + 1
    return out


WRONG_ROLE = [("driver-1", "state", 2), ("tracker", "cmd", 0), ("recorder", "faults", None)]


def rogues(endpoint: str, ns: str, run_dir, keys, tmp_path) -> dict:
    """Each rogue of the issue (1000 messages each for the wrong roles) while the run goes on."""
    import zenoh

    T = Topics(ns)
    logins = {} if keys else dict(ln.split(":", 1) for ln in (run_dir / "credentials").read_text().splitlines())

    def session(who: str | None, password: str | None = None, folder=None):
        c = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}}
        if keys:
            c["transport"] = {"link": {"tls": client_tls(folder, who) if who else
                                       {"root_ca_certificate": str(keys / "ca.crt"), "verify_name_on_connect": False}}}
        elif who is not None:
            c["transport"] = {"auth": {"usrpwd": {"user": who, "password": password}}}
        return zenoh.open(zenoh.Config.from_json5(json.dumps(c)))

    report = {}
    if keys:
        init(tmp_path / "other-ca", ["driver-1"])
        tries = [("no certificate", None, None, None), ("another CA", "driver-1", None, tmp_path / "other-ca")]
    else:
        tries = [("no credentials", None, None, None), ("wrong password", "driver-1", "guess", None)]
    for label, who, password, folder in tries:
        try:
            session(who, password, folder).close()
            report[label] = "opened"
        except zenoh.ZError as e:  # refused at the handshake
            report[label] = f"refused: {str(e)[:60]}"
    msgs = {"state": State(tick=50, t=0.5, stamp_ns=1, seq=1, robot=2, p=(0.0, 0.0), v=(0.0, 0.0)),
            "cmd": Cmd(tick=50, t=0.5, stamp_ns=1, seq=1, robot=0, u=(5.0, 5.0)),
            "faults": FaultPolicyMsg(tick=0, t=0.0, stamp_ns=1, seq=1, op="set", key_expr="**", params={"drop": 1.0})}
    for who, what, robot in WRONG_ROLE:
        s = session(who, logins.get(who, "").strip(), keys)
        try:
            key = getattr(T, what)(robot) if robot is not None else getattr(T, what)()
            pub = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for _ in range(1000):
                pub.put(encode(msgs[what]))
            report[f"{who} -> {what}"] = "sent 1000"
        finally:
            s.close()
    return report


def run(tmp_path, name: str, stack: str, keys=None, with_rogues=False):
    up = Up(stack, out=tmp_path / name, ns=f"t-secure-{name}")
    report = {}
    try:
        if with_rogues:
            up.wait_log(r"event=ready service=controller", 60)
            report = rogues(f"{'tls' if keys else 'tcp'}/127.0.0.1:{up.port()}", f"t-secure-{name}",
                            tmp_path / name, keys, tmp_path)
        rc, summary = up.wait(timeout=200)
    finally:
        up.close()
    assert rc == 1 and summary["t_end"] == pytest.approx(4.0), up.output  # t_max, not reached: exit 1
    return summary, counts(tmp_path / name), report


def test_rogues_change_nothing_on_a_secure_run(tmp_path):
    sc = scenario_variant(tmp_path, "paper-s1", t_max=4.0)
    keys = tmp_path / "keys"
    init(keys, ["router", "world", *(f"driver-{i}" for i in range(4)), "tracker", "controller", "recorder",
                "monitor", "supervisor", "admin"])
    quiet, c_quiet, _ = run(tmp_path, "quiet", secure_stack(tmp_path, sc, "usrpwd"))
    creds = tmp_path / "quiet" / "credentials"
    assert stat.S_IMODE(creds.stat().st_mode) == 0o600
    password = creds.read_text().splitlines()[0].split(":", 1)[1]
    for f in [*(tmp_path / "quiet" / "logs").iterdir(), tmp_path / "quiet" / "stack.json",
              tmp_path / "quiet" / "summary.json"]:
        assert password not in f.read_text(), f  # never printed or logged
    for security in ("usrpwd", "mtls"):
        loud, c_loud, report = run(tmp_path, security, secure_stack(tmp_path, sc, security, keys if security == "mtls"
                                                                    else None),
                                   keys if security == "mtls" else None, with_rogues=True)
        refused = [v for k, v in report.items() if "->" not in k]
        assert len(refused) == 2 and all(v.startswith("refused") for v in refused), report
        assert loud["stack"]["digests"] == quiet["stack"]["digests"], security
        assert loud["stack"]["rejected"] == 0  # nothing reached a node to be rejected
        assert c_loud == c_quiet, security  # the recording holds none of the rogues' messages
        assert loud["faults"] == quiet["faults"]
        # the router says what it refused, a few lines for 3000 messages (rate-limited)
        said = [ln for ln in (tmp_path / security / "logs" / "router.log").read_text().splitlines()
                if "event=refused" in ln]
        for who, what, robot in WRONG_ROLE:
            key = getattr(Topics(f"t-secure-{security}"), what)(*([robot] if robot is not None else []))
            mine = [ln for ln in said if f"who={who} action=Put flow=ingress key={key} " in ln]
            # (the rogue closes its session right after its puts: some may never leave it)
            assert mine and 0 < sum(int(re.search(r" n=(\d+)", ln).group(1)) for ln in mine) <= 1000, (who, said)
        refused_at_the_door = ["who=no_credentials", "who=wrong_password"] if security == "usrpwd" else ["why=tls_refused"]
        assert all(any(w in ln for ln in said) for w in refused_at_the_door), said
        assert len(said) <= 12, said
    quiet_said = [ln for ln in (tmp_path / "quiet" / "logs" / "router.log").read_text().splitlines()
                  if "event=refused" in ln]
    assert quiet_said == []  # a stack that keeps to its table is refused nothing
