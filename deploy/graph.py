"""A stack's dataflow from its processes' declared ports (common.dataflow), and its check.

Each process's module declares ``PORTS`` at the top of its node (``<module>.node``, or the
module itself, e.g. tools.monitor). The supervisor refuses a stack in which a process needs an
input every tick that no process of the stack publishes, before it starts anything;
`flexform graph` prints the graph as text or Mermaid.
"""

from __future__ import annotations

import importlib

from common.dataflow import Graph, Ports, Process, Role
from common.toml_fields import ConfigError
from deploy.stack import Stack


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


def consumers(stack: Stack, n: int) -> dict[str, list[str]]:
    """Per process (driver-<i> for a per-robot one): the processes that must hear it before it
    says it is ready. Who takes one of its keys every tick, and the observers of every key that
    the world waits for (the recorder: tick 0 must be in the recording)."""
    procs = [(sp, ports_of(sp.module)) for sp in stack.processes]

    def names(sp, ports) -> list[tuple[str, int | None]]:
        return [(ports.name(i), i) for i in range(n)] if ports and ports.per_robot else [(sp.name, None)]

    out: dict[str, list[str]] = {}
    for sp, ports in procs:
        for name, robot in names(sp, ports):
            need: list[str] = []
            for csp, cports in procs:
                if cports is None or csp is sp:
                    continue
                for port in cports.inputs.values():
                    if port.topic == "all" and csp.wait and ports and ports.outputs:
                        need += [c for c, _ in names(csp, cports)]
                    elif port.role is Role.TICK and port.owner == sp.name and ports and any(
                            o.topic == port.topic for o in ports.outputs.values()):
                        # a consumer of one robot's key hears only that robot's publisher
                        need += [c for c, i in names(csp, cports)
                                 if not (port.own and robot is not None and i != robot)]
            out[name] = list(dict.fromkeys(need))
    return out


def check_stack(stack: Stack) -> None:
    """ConfigError (the stack file, the process, the key) for the first required input that no
    process of the stack publishes."""
    problems = stack_graph(stack).problems()
    if problems:
        process, _, what = problems[0]
        raise ConfigError(stack.source, f"process {process!r}", what)


def stack_grants(stack: Stack, ns: str, n: int, observers: tuple[str, ...] = ()) -> list:
    """The access-control table of a stack (common.acl.grants): its processes' ports, and the
    identities outside them (the supervisor, admin, the monitor, ``observers``)."""
    from common.acl import ADMIN, MONITOR, grants
    from common.topics import SUPERVISOR

    specs = [(sp, p) for sp in stack.processes if (p := ports_of(sp.module)) is not None]
    hosts = {p.service: sp.groups(n) for sp, p in specs if p.per_robot and sp.robots_per_process > 1}
    return grants(ns, [p for _, p in specs], n, extra=(SUPERVISOR, ADMIN, MONITOR, *observers), hosts=hosts)
