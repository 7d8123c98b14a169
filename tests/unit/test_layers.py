"""The house's layers: common/ imports no service, tool or deploy module; services/ no tool or
deploy module; deploy/ no tool; no import cycle among the project's modules (lazy imports inside
functions and TYPE_CHECKING imports count too); no Zenoh key spelled outside common/topics.py."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("common", "services", "deploy", "tools")
MAY_NOT = {"common": {"services", "tools", "deploy"}, "services": {"tools", "deploy"}, "deploy": {"tools"}}


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            name = ".".join(p.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = p
    return out


def imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out |= {n for n in names if n.split(".")[0] in PACKAGES}
    return out


def test_no_import_runs_back_up_a_layer():
    bad = [f"{m} -> {t}" for m, p in modules().items() for t in imports(p)
           if t.split(".")[0] in MAY_NOT.get(m.split(".")[0], ())]
    assert bad == []


def test_no_import_cycle():
    mods = modules()
    graph = {m: {t for t in imports(p) if t in mods} for m, p in mods.items()}
    cycles, done = [], set()

    def visit(m, path):
        for t in graph[m]:
            if t in path:
                cycles.append(" -> ".join(path[path.index(t):] + [t]))
            elif t not in done:
                visit(t, path + [t])
        done.add(m)

    for m in sorted(graph):
        if m not in done:
            visit(m, [m])
    assert cycles == []


KEY = re.compile(r"""["'](?:world/(?:clock|truth|sheet|events|robot|obstacles)|robot/[*\d]|obstacles/tracks|"""
                 r"""controller/status|supervisor/events|admin/faults|alive/)""")


def test_keys_are_spelled_only_in_topics():
    """A key in a string literal anywhere but common/topics.py (docstrings and comments aside)."""
    found = []
    for m, p in modules().items():
        if m == "common.topics" or m.startswith("tools.monitor"):  # the monitor's are Rerun entity paths
            continue
        tree = ast.parse(p.read_text())
        docs = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and id(node) not in docs and isinstance(node.value, str) \
                    and KEY.match(repr(node.value)):
                found.append(f"{p.relative_to(ROOT)}:{node.lineno}: {node.value!r}")
    assert found == []


def test_liveliness_names_are_spelled_only_in_topics():
    found = []
    for m, p in modules().items():
        if m == "common.topics":
            continue
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and re.fullmatch(
                    r"driver-(\d+|\*|\{i\})", node.value):
                found.append(f"{p.relative_to(ROOT)}:{node.lineno}: {node.value!r}")
            if isinstance(node, ast.JoinedStr) and any(
                    isinstance(v, ast.Constant) and v.value.endswith("driver-") for v in node.values):
                found.append(f"{p.relative_to(ROOT)}:{node.lineno}: f-string driver-")
    assert found == []
