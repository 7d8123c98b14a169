"""`flexform chaos --quick`: the subset of the fault matrix that runs in `make test`.

paper-s1 with 10 % drop and 3 ticks delay on states, commands and tracks (must be
safe, violation-free and reach the target) and a shortened paper-s2 with 30 % and
10 ticks (must be contact-free); both through the real stack, JSON and markdown out.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(400)
def test_chaos_quick_runs_the_stack_and_writes_the_table(tmp_path):
    out, js, md = tmp_path / "runs", tmp_path / "chaos.json", tmp_path / "chaos.md"
    proc = subprocess.run([sys.executable, "-m", "tools.chaos", "--quick", "--out", str(out), "--json", str(js),
                           "--md", str(md)], cwd=REPO, capture_output=True, text=True, timeout=380)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    records = json.loads(js.read_text())
    assert [(r["scenario"], r["drop"], r["delay_ticks"]) for r in records] == [("paper-s1", 0.1, 3),
                                                                            ("paper-s2", 0.3, 10)]
    for r in records:
        assert {"scenario", "drop", "delay_ticks", "seed", "reached", "contacts", "violations", "dropped",
                "delayed"} <= set(r)
        assert r["contacts"] == 0 and r["dropped"] > 0 and r["delayed"] > 0 and r["as_expected"], r
    mild = records[0]
    assert mild["reached"] and mild["violations"] == 0
    assert md.read_text().startswith("| scenario | drop | delay [ticks] |")
    assert (out / "faults" / "drop0.1-delay3.toml").is_file()
