"""common.messages: round trips, every class of malformed payload, fuzzed decode."""

from __future__ import annotations

import json
import math

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import messages as m
from common.topics import Kind, Topics

H = {"tick": 7, "t": 0.21, "stamp_ns": 1_700_000_000_000_000_000, "seq": 3}
FUZZ = settings(max_examples=300, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow])


def samples() -> dict[str, m.Message]:
    """One valid message of every registered type, built as decode would return it."""
    return {
        "Clock": m.Clock(**H, dt=0.03),
        "Odom": m.Odom(**H, robot=1, p=(1.0, -2.0), v=(0.1, 0.0)),
        "Actuation": m.Actuation(**H, robot=0, u=(0.5, -5.0), braking=True),
        "Detections": m.Detections(**H, obstacles=[m.Detection(id=2, p=(3.0, 4.0), r=0.5)]),
        "Sheet": m.Sheet(**H, nx=2, ny=3, positions=[(float(i), 0.0) for i in range(6)],
                         strain_max=0.2, strains=[0.1, 0.2, -0.05]),
        "Event": m.Event(**H, kind="contact", detail="robot 1 - obstacle 0", data={"d": 0.3}),
        "Truth": m.Truth(**H, min_dist_agent_agent=1.4, min_dist_agent_obstacle=None,
                         max_pair_dist=4.9, contact_agent_agent=0, contact_agent_obstacle=1,
                         contact_object_obstacle=2, max_strain=0.04,
                         robots=[(0.0, 0.0), (1.0, 0.0)], obstacles=[]),
        "State": m.State(**H, robot=1, p=(0.0, 1.0), v=(-1.0, 0.5)),
        "Cmd": m.Cmd(**H, robot=1, u=(0.0, 1.0), fallback="brake"),
        "Tracks": m.Tracks(**H, tracks=[m.Track(id=0, p=(1.0, 1.0), v=(0.0, 0.1), r=0.4,
                                                cov=[float(i == j) for i in range(4) for j in range(4)],
                                                age=0.06)]),
        "ControllerStatus": m.ControllerStatus(
            **H, gamma=0.1, e_s=-0.2, e_theta=0.05, e_g=(0.3, -0.4), e_g_norm=0.5,
            min_h={"agent": 0.2, "obstacle": 1.0}, qp_ms=1.4, tick_ms=2.0, slack=0.0,
            fallback="", infeasible=False, active=[("agent", 0, 1), ("box", 2, -1)],
            reached=False, mode="lockstep"),
        "Target": m.Target(**H, P_d=[(0.0, 0.0), (2.0, 0.0)], s_d=1.0, theta_d=-math.pi / 2),
        "FaultPolicyMsg": m.FaultPolicyMsg(**H, op="set", key_expr="flexform/x/robot/*/cmd",
                                           params={"drop": 0.1, "delay": 2.0}),
    }


def as_dict(msg: m.Message) -> dict:
    return json.loads(m.encode(msg))


def rejects(msg_type, payload, *, n_robots=None) -> str:
    if isinstance(payload, dict):
        payload = json.dumps(payload).encode()
    with pytest.raises(m.MessageError) as info:
        m.decode(msg_type, payload, n_robots=n_robots)
    return info.value.reason


def test_registry_covers_every_kind_and_every_sample():
    assert set(samples()) == set(m.MESSAGE_TYPES)
    assert set(m.TYPE_BY_KIND) == set(Kind) - {Kind.ALIVE}
    t = Topics("reg")
    assert m.type_for_key(t.state(3)) is m.State
    assert m.type_for_key(t.status()) is m.ControllerStatus
    assert m.type_for_key(t.alive("world")) is None
    assert m.type_for_key("other/thing") is None


@pytest.mark.parametrize("name", sorted(samples()))
def test_roundtrip_every_type(name):
    msg = samples()[name]
    data = m.encode(msg)
    back = m.decode(type(msg), data, n_robots=2)
    assert back == msg
    assert m.encode(back) == data


@pytest.mark.parametrize("name", sorted(samples()))
def test_schema_is_json_schema_with_the_fields(name):
    cls = m.MESSAGE_TYPES[name]
    sch = m.schema(cls)
    props = sch["$defs"][name]["properties"]
    assert set(props) == set(cls.__struct_fields__)
    json.dumps(sch)


def test_numpy_inputs_encode_like_python_numbers():
    msg = m.Odom(**H, robot=np.int64(1), p=np.array([1.0, 2.0]), v=np.zeros(2, np.float32))
    back = m.decode(m.Odom, m.encode(msg))
    assert back.p == (1.0, 2.0) and back.v == (0.0, 0.0) and back.robot == 1


@pytest.mark.parametrize("payload", [b"", b"{", b"null", b"[]", b'"cmd"', b"\xff\xfe",
                                     b'{"tick": 1} trailing'])
def test_rejects_malformed_json(payload):
    rejects(m.Cmd, payload)


def test_rejects_non_bytes_payload():
    rejects(m.Cmd, "{}")


@pytest.mark.parametrize("name", sorted(samples()))
def test_rejects_each_missing_required_field(name):
    msg = samples()[name]
    cls = type(msg)
    required = [f.name for f in msgspec.structs.fields(cls) if f.required]
    assert {"tick", "t"} <= set(required)
    for fld in required + ["stamp_ns", "seq"]:  # header stamps default to "never stamped"
        d = as_dict(msg)
        del d[fld]
        rejects(cls, d)


@pytest.mark.parametrize("name", sorted(samples()))
def test_rejects_unknown_field(name):
    d = as_dict(samples()[name])
    d["surprise"] = 1
    assert "unknown field" in rejects(m.MESSAGE_TYPES[name], d)


@pytest.mark.parametrize("fld,value", [
    ("robot", "1"), ("robot", 1.0), ("robot", True), ("u", "up"), ("u", [1, "2"]),
    ("u", {"x": 1}), ("fallback", 3), ("tick", 1.5), ("t", None),
])
def test_rejects_wrong_types(fld, value):
    d = as_dict(samples()["Cmd"])
    d[fld] = value
    rejects(m.Cmd, d)


@pytest.mark.parametrize("token", [b"NaN", b"Infinity", b"-Infinity", b"1e400", b"-1e999"])
def test_rejects_non_finite_numbers(token):
    good = m.encode(samples()["Odom"])
    bad = good.replace(b'"p":[1.0,', b'"p":[' + token + b",")
    assert bad != good
    rejects(m.Odom, bad)


def rejects_with(name: str, path: tuple, value) -> None:
    """The sample message `name` with the field at `path` set to `value` must be rejected."""
    d = as_dict(samples()[name])
    node = d
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    rejects(m.MESSAGE_TYPES[name], d)


@pytest.mark.parametrize("name,path,value", [
    ("Odom", ("p",), [1.0]), ("Odom", ("p",), [1.0, 2.0, 3.0]), ("Odom", ("v",), []),
    ("Tracks", ("tracks", 0, "cov"), [0.0] * 15), ("Tracks", ("tracks", 0, "cov"), [0.0] * 17),
    ("Sheet", ("positions",), [[0.0, 0.0]] * 5), ("Sheet", ("nx",), 0),
    ("ControllerStatus", ("active", 0), ["agent", 0]), ("Target", ("P_d",), []),
])
def test_rejects_wrong_sizes(name, path, value):
    rejects_with(name, path, value)


@pytest.mark.parametrize("name,path,value", [
    ("Odom", ("p", 0), 1.5e6), ("Odom", ("v", 1), -2e6), ("Sheet", ("strains", 0), 1e300),
    ("Event", ("data", "d"), 1e7), ("Truth", ("max_pair_dist",), 1e9), ("Clock", ("dt",), 0.0),
    ("Clock", ("dt",), -0.01), ("Odom", ("tick",), -1), ("Odom", ("seq",), -1),
    ("Odom", ("tick",), 2**60), ("Odom", ("t",), -0.5), ("Detections", ("obstacles", 0, "r"), -1.0),
    ("Truth", ("contact_agent_agent",), -1), ("Target", ("s_d",), 0.0),
    ("FaultPolicyMsg", ("op",), "explode"), ("FaultPolicyMsg", ("key_expr",), ""),
    ("Event", ("kind",), ""), ("Tracks", ("tracks", 0, "age"), -0.1),
])
def test_rejects_out_of_range_values(name, path, value):
    rejects_with(name, path, value)


def test_robot_index_range_is_checked_when_n_robots_is_known():
    for name in ("Odom", "Actuation", "State", "Cmd"):
        data = m.encode(samples()[name])
        robot = samples()[name].robot
        assert m.decode(m.MESSAGE_TYPES[name], data, n_robots=robot + 1)
        assert "outside" in rejects(m.MESSAGE_TYPES[name], data, n_robots=robot)
    assert "expected 3" in rejects(m.Truth, m.encode(samples()["Truth"]), n_robots=3)
    assert "expected 1" in rejects(m.Target, m.encode(samples()["Target"]), n_robots=1)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), 2e6])
def test_encode_refuses_what_a_receiver_would_reject(bad):
    with pytest.raises(m.MessageError, match="refusing to encode Cmd"):
        m.encode(m.Cmd(**H, robot=0, u=(0.0, bad)))


def test_encode_refuses_unstamped_message_but_can_skip_the_check():
    msg = m.Cmd(tick=0, t=0.0, robot=0, u=(0.0, 0.0))
    with pytest.raises(m.MessageError, match="stamp_ns"):
        m.encode(msg)
    assert b'"seq":-1' in m.encode(msg, check=False)


# -- fuzz: decode may only ever fail with MessageError ---------------------------------------

TYPES = st.sampled_from(sorted(m.MESSAGE_TYPES.values(), key=lambda c: c.__name__))
JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=True)
    | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=8), kids, max_size=5),
    max_leaves=20,
)


def _decode_only_message_error(cls, payload, n_robots=None):
    try:
        msg = m.decode(cls, payload, n_robots=n_robots)
    except m.MessageError:
        return
    # Whatever decode accepts must be a message we could send again unchanged.
    assert m.decode(cls, m.encode(msg), n_robots=n_robots) == msg


@FUZZ
@given(cls=TYPES, payload=st.binary(max_size=300))
def test_fuzz_random_bytes(cls, payload):
    _decode_only_message_error(cls, payload)


@FUZZ
@given(cls=TYPES, value=JSON)
def test_fuzz_random_json(cls, value):
    _decode_only_message_error(cls, json.dumps(value).encode())


@FUZZ
@given(name=st.sampled_from(sorted(samples())), data=st.data(), value=JSON,
       n_robots=st.none() | st.integers(0, 3))
def test_fuzz_one_field_of_a_valid_message_replaced(name, data, value, n_robots):
    d = as_dict(samples()[name])
    fld = data.draw(st.sampled_from(sorted(d)))
    d[fld] = value
    _decode_only_message_error(m.MESSAGE_TYPES[name], json.dumps(d).encode(), n_robots)
