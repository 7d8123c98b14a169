"""What the supervisor reads back from its children's command lines (summary.json's backend)."""

from __future__ import annotations

from deploy.supervisor import _last_value


def test_a_later_flag_overrides_an_earlier_one():
    # the stack file's args come first, `flexform up --backend` is appended: argparse takes the last
    argv = ["-m", "services.controller", "--backend", "daqp", "--ns", "x", "--backend", "cvxpy-param"]
    assert _last_value(argv, "--backend") == "cvxpy-param"
    assert _last_value(["--backend", "daqp"], "--backend") == "daqp"
    assert _last_value(["--ns", "x"], "--backend") is None
    assert _last_value(["--backend"], "--backend") is None  # a flag with no value is argparse's error
