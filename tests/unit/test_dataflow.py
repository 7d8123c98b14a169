"""common.dataflow's declarations and graph, and deploy.graph's check of a stack (no Zenoh)."""

from dataclasses import replace

import pytest

from common.dataflow import Graph, In, Ports, Process, Role
from common.messages import Cmd, State
from common.toml_fields import ConfigError
from deploy.graph import check_stack, ports_of, stack_graph
from deploy.stack import STACK_DIR, load_stack


@pytest.fixture(scope="module")
def default():
    return load_stack(STACK_DIR / "default.toml")


def test_every_service_of_the_default_stack_declares_its_ports(default):
    for sp in default.processes:
        ports = ports_of(sp.module)
        assert ports is not None and ports.service == sp.name, sp.module
    assert ports_of("tools.monitor").inputs["all"].topic == "all"


def test_the_default_stack_needs_nothing_it_lacks(default):
    assert stack_graph(default).problems() == []
    check_stack(default)  # no error


def test_the_default_graph_says_who_needs_what_every_tick(default):
    g = stack_graph(default)
    edges = set((pub, topic, con, role) for pub, topic, con, role in g.edges())
    assert ("world", "odom", "driver", Role.TICK) in edges
    assert ("driver", "state", "controller", Role.TICK) in edges
    assert ("controller", "cmd", "driver", Role.TICK) in edges
    assert ("driver", "actuation", "world", Role.TICK) in edges
    assert ("tracker", "tracks", "controller", Role.TICK) in edges
    assert ("world", "*", "recorder", Role.EVENT) in edges  # the recorder takes everything
    text = g.text()
    assert "driver (one per robot)" in text and "<- robot/*/cmd                every tick from controller" in text
    mermaid = g.mermaid()
    assert mermaid.startswith("flowchart LR\n") and 'controller -->|"robot/*/cmd (every tick)"| driver' in mermaid


@pytest.mark.parametrize("drop", ["controller", "world", "tracker"])
def test_a_stack_missing_a_required_publisher_is_refused_naming_process_and_key(default, drop):
    broken = replace(default, processes=tuple(sp for sp in default.processes if sp.name != drop))
    with pytest.raises(ConfigError) as e:
        check_stack(broken)
    msg = str(e.value)
    assert default.source in msg and f"from {drop}" in msg, msg
    want = {"controller": ("world", "controller/status"), "world": ("driver", "world/robot/*/odom"),
            "tracker": ("controller", "obstacles/tracks")}[drop]
    assert f"process {want[0]!r}" in msg and want[1] in msg, msg


def test_a_publisher_that_does_not_publish_the_key_is_named():
    driver = Ports("driver", per_robot=True, inputs={"cmd": In("cmd", Cmd, Role.TICK, owner="controller", own=True)})
    mute = Ports("controller", inputs={"state": In("state", State, Role.TICK, owner="driver")})
    problems = Graph([Process("driver", driver), Process("controller", mute)]).problems()
    assert len(problems) == 2 and "which does not publish it" in problems[0][2]


def test_a_tick_input_names_its_owner():
    with pytest.raises(ValueError, match="names its owner"):
        In("cmd", Cmd, Role.TICK)


def test_up_refuses_a_broken_stack_before_starting_anything(tmp_path):
    """A stack without the tracker: one line naming the process and the key, exit 2, no process
    started (no log), and `flexform graph` says the same."""
    import re
    import subprocess
    import sys

    text = (STACK_DIR / "default.toml").read_text()
    cut = re.sub(r'\[\[process\]\]\nname = "tracker".*?(?=\[\[process\]\])', "", text, flags=re.S)
    assert "tracker" not in re.findall(r'(?m)^name = "(\w+)"', cut)
    stack = tmp_path / "no-tracker.toml"
    stack.write_text(cut)
    for cmd in (["up", str(stack), "--out", str(tmp_path / "run")], ["graph", str(stack)]):
        r = subprocess.run([sys.executable, "-m", "tools.cli", *cmd], capture_output=True, text=True, timeout=60)
        err = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(err) == 1, (r.returncode, r.stderr)
        assert "process 'controller'" in err[0] and "obstacles/tracks" in err[0] and str(stack) in err[0], err
    assert not (tmp_path / "run" / "logs").exists()


def test_who_must_hear_whom_before_a_process_says_it_is_ready(default):
    from deploy.graph import consumers

    drivers = [f"driver-{i}" for i in range(3)]
    got = consumers(default, 3)
    assert got["world"] == ["recorder", *drivers, "tracker"]
    assert got["driver-1"] == ["recorder", "world", "controller"]  # its own keys only
    assert got["tracker"] == ["recorder", "controller"]
    assert got["controller"] == ["recorder", "world", *drivers]
    assert got["recorder"] == []  # publishes nothing
    from deploy.stack import ProcessSpec

    with_monitor = replace(default, processes=(*default.processes, ProcessSpec(
        name="monitor", module="tools.monitor", restart="never", wait=True)))
    got = consumers(with_monitor, 3)
    assert got["monitor"] == [] and got["tracker"] == ["recorder", "controller", "monitor"]
