"""A stack's dataflow from its processes' declared ports (common.dataflow), and its check.

Each process's module declares ``PORTS`` at the top of its node (``<module>.node``, or the
module itself, e.g. tools.monitor). The supervisor refuses a stack in which a process needs an
input every tick that no process of the stack publishes, before it starts anything;
`flexform graph` prints the graph as text or Mermaid.
"""

from __future__ import annotations

import importlib

from common.config import ConfigError, Stack
from common.dataflow import Graph, Ports, Process


def ports_of(module: str) -> Ports | None:
    """The PORTS a service module declares (in <module>.node or <module>); None if it has none."""
    for name in (f"{module}.node", module):
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name is not None and name.startswith(e.name):  # that module itself is missing
                continue
            raise
        ports = getattr(mod, "PORTS", None)
        if isinstance(ports, Ports):
            return ports
    return None


def stack_graph(stack: Stack) -> Graph:
    return Graph([Process(sp.name, ports_of(sp.module)) for sp in stack.processes])


def check_stack(stack: Stack) -> None:
    """ConfigError (the stack file, the process, the key) for the first required input that no
    process of the stack publishes."""
    problems = stack_graph(stack).problems()
    if problems:
        process, _, what = problems[0]
        raise ConfigError(stack.source, f"process {process!r}", what)
