"""The router's refusal log: Zenoh's per-message ACL lines in, a few rate-limited lines out.
The input lines are Zenoh 1.10's own (captured from a router with a rogue, ANSI colours kept)."""

from services.router.refusals import Refusals

ZID = "5b21dda23d782cdb44e165873bea9765"
OK = (f"\x1b[2m2026-12-23T03:19:24.293956Z\x1b[0m \x1b[35mTRACE\x1b[0m rx-0 ThreadId(08) "
      f"zenoh::net::routing::interceptor::access_control: {ZID} on Interface(lo)+Username(driver-1)+"
      f"Transport(Tcp)+{ZID} is authorized to Put (ingress) on flexform/ns/robot/1/state")
DENIED = OK.replace("is authorized", "is unauthorized").replace("robot/1/state", "robot/2/state")
NO_SUBJECT = (f"2026-12-23T03:19:16.185832Z  INFO acc-0 ThreadId(05) zenoh::net::routing::interceptor::"
              f"access_control: {ZID} did not match any configured ACL subject. Default permission `Deny` "
              f"will be applied on all messages")
BAD_PASSWORD = ("2026-12-23T03:19:16.188619Z DEBUG acc-0 ThreadId(05) zenoh_transport::unicast::establishment"
                "::accept: UsrPwd extension - Recv OpenSyn. Invalid password. at /root/.cargo/x.rs:1")


def test_a_flood_of_denied_messages_is_one_line_then_one_count_a_period():
    r = Refusals(period_s=1.0)
    out = []
    for i in range(1000):
        out += r.take(DENIED, now=10.0 + i * 0.001)  # 1000 in one second
    out += r.flush(now=11.5)
    assert out == ["event=refused why=denied who=driver-1 action=Put flow=ingress key=flexform/ns/robot/2/state n=1",
                   "event=refused why=denied who=driver-1 action=Put flow=ingress key=flexform/ns/robot/2/state "
                   "n=999 more"]
    assert r.total == 1000
    assert r.flush(now=13.0) == []  # nothing new: nothing said


def test_authorised_traffic_says_nothing():
    r = Refusals()
    assert all(r.take(OK, now=float(i)) == [] for i in range(100)) and r.total == 0


def test_logins_that_match_no_subject_and_wrong_passwords_are_refusals():
    r = Refusals()
    assert r.take(NO_SUBJECT, 0.0) == [f"event=refused why=no_acl_subject who=zid:{ZID} n=1"]
    assert r.take(BAD_PASSWORD, 0.0) == ["event=refused why=login_refused who=wrong_password n=1"]
    assert r.take(BAD_PASSWORD, 0.1) == []  # counted, said at the next period
    assert r.flush(2.0) == ["event=refused why=login_refused who=wrong_password n=1 more"]
    no_login = BAD_PASSWORD.replace("Recv OpenSyn. Invalid password.", "Recv InitSyn. Expected extension.")
    assert r.take(no_login, 2.1) == ["event=refused why=login_refused who=no_credentials n=1"]
    no_cert = ("2026-12-23T03:35:51Z  WARN acc-0 ThreadId(05) zenoh_link_tls::unicast: peer sent no certificates. "
               "Hint: increase the system open file limit.")
    assert r.take(no_cert, 2.2) == ["event=refused why=tls_refused who=peer_sent_no_certificates n=1"]


def test_other_warnings_pass_once_a_period():
    r = Refusals(period_s=1.0)
    warn = "2026-12-23T03:19:16Z  WARN rx-0 zenoh::net: something odd"
    assert r.take(warn, 0.0) == ["event=zenoh zenoh::net: something odd"]
    assert r.take(warn, 0.5) == []
    assert r.take(warn, 1.5) == ["event=zenoh zenoh::net: something odd"]
    assert r.take("2026-12-23T03:19:16Z DEBUG zenoh::net: chatter", 2.0) == []


def test_working_out_the_cache_is_not_a_refusal_but_a_cached_denial_is():
    """Zenoh logs every action's permission for a key as it caches them (most of them
    'unauthorized'), then the decision itself as 'Using cached result'."""
    r = Refusals()
    head = "2026-12-23T03:33:32Z TRACE rx-1 ThreadId(09) zenoh::net::routing::interceptor::access_control: "
    key = "flexform/ns/world/truth"
    lines = [f"{head}ACL (ingress): caching permissions for `{key}` ..."]
    lines += [f"{head}{ZID} on Interface(lo)+Username(supervisor)+Transport(Tcp)+{ZID} is unauthorized to {a} "
              f"(ingress) on {key}" for a in ("Query", "Reply", "Put", "Delete")]
    lines += [f"{head}{ZID} on Interface(lo)+Username(supervisor)+Transport(Tcp)+{ZID} is authorized to "
              f"Declare Subscriber (ingress) on {key}",
              f"{head}Using cached result: {ZID} is authorized to Declare Subscriber (ingress) on {key}"]
    assert [x for ln in lines for x in r.take(ln, 0.0)] == [] and r.total == 0
    denied = f"{head}Using cached result: {ZID} is unauthorized to Put (ingress) on {key}"
    assert r.take(denied, 0.1) == [f"event=refused why=denied who=supervisor action=Put flow=ingress key={key} n=1"]



def test_authorised_lines_take_the_fast_way_and_a_cache_being_worked_out_does_not():
    r = Refusals()
    assert all(r.take(OK, float(i)) == [] for i in range(100)) and r.total == 0
    r.take("rx-0 ThreadId(08) zenoh::net::routing::interceptor::access_control: ACL (ingress): caching "
           "permissions for `flexform/ns/robot/2/state`", 0.0)
    assert r.caching  # then every line is read: the cache's own decisions are not refusals
    assert r.take(DENIED, 1.0) == [] and r.total == 0
    assert r.take(OK, 2.0) == [] and not r.caching  # a decision on another key ends the working-out
    assert r.take(DENIED, 3.0) and r.total == 1
