"""common.topics: every key spelled as DESIGN §2 says, parsed back, bad names refused."""

from __future__ import annotations

import pytest

from common.topics import ROBOT_KINDS, Kind, ParsedKey, Topics, parse_key, parse_robot_key


def test_keys_match_the_design_table():
    t = Topics("lab")
    assert t.all() == "flexform/lab/**"
    assert t.clock() == "flexform/lab/world/clock"
    assert t.odom(2) == "flexform/lab/world/robot/2/odom"
    assert t.actuation(0) == "flexform/lab/world/robot/0/actuation"
    assert t.detections() == "flexform/lab/world/obstacles/detections"
    assert t.sheet() == "flexform/lab/world/sheet"
    assert t.events() == "flexform/lab/world/events"
    assert t.truth() == "flexform/lab/world/truth"
    assert t.state(3) == "flexform/lab/robot/3/state"
    assert t.cmd(1) == "flexform/lab/robot/1/cmd"
    assert t.tracks() == "flexform/lab/obstacles/tracks"
    assert t.status() == "flexform/lab/controller/status"
    assert t.target() == "flexform/lab/target"
    assert t.faults() == "flexform/lab/admin/faults"
    assert t.alive("driver-0") == "flexform/lab/alive/driver-0"
    assert t.alive() == "flexform/lab/alive/*"
    assert t.cmd() == "flexform/lab/robot/*/cmd"


@pytest.mark.parametrize("kind", [k for k in Kind if k is not Kind.ALIVE])
def test_every_kind_round_trips_through_parse(kind):
    t = Topics("ns-1")
    i = 4 if kind in ROBOT_KINDS else None
    key = t.for_kind(kind, i)
    assert t.parse(key) == ParsedKey("ns-1", kind, robot=i)


def test_parse_alive_and_robot_keys():
    assert parse_key("flexform/a/alive/world") == ParsedKey("a", Kind.ALIVE, service="world")
    assert parse_robot_key("flexform/a/robot/12/cmd") == (Kind.CMD, 12)
    with pytest.raises(ValueError, match="not a per-robot key"):
        parse_robot_key("flexform/a/world/clock")


@pytest.mark.parametrize("key", [
    "flexform", "other/a/world/clock", "flexform/a/world/nope", "flexform/a/robot/-1/cmd",
    "flexform/a/robot/01/cmd", "flexform/a/robot/x/cmd", "flexform/a/robot/*/cmd",
    "flexform/a/world/robot/1/cmd", "flexform/a/robot/1/odom", "flexform/a/alive/a/b",
])
def test_parse_refuses_foreign_or_malformed_keys(key):
    with pytest.raises(ValueError):
        parse_key(key)


def test_parse_checks_the_namespace():
    with pytest.raises(ValueError, match="namespace"):
        Topics("a").parse(Topics("b").clock())


@pytest.mark.parametrize("ns", ["", "a/b", "a*", "$x", "a#", "q?", "sp ace", "@adm", "tab\t"])
def test_bad_namespaces_are_refused(ns):
    with pytest.raises(ValueError, match="namespace"):
        Topics(ns)


@pytest.mark.parametrize("i", [-1, 1.0, "1", True])
def test_bad_robot_index_is_refused(i):
    with pytest.raises(ValueError):
        Topics("a").cmd(i)


@pytest.mark.parametrize("service", ["", "a/b", "a*", "x y"])
def test_bad_service_names_are_refused(service):
    with pytest.raises(ValueError, match="service"):
        Topics("a").alive(service)
