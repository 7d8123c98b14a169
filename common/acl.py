"""Who may put and subscribe to what on a secure stack: Zenoh access control from one table.

The table is what the services declare (common.dataflow.Ports: a process's outputs are what it
may put, its inputs what it may subscribe to), plus what every process does beside its ports
and the identities outside the dataflow graph (``SIDE``). ``grants`` expands it for one stack
(driver-<i> gets robot i's keys only); ``access_control`` writes it as the router's
``access_control`` section: default deny, one policy per identity, the identity matched by its
username (usrpwd) or its certificate's common name (mTLS). The ACL acts on the router's own
links, so the secure topology is a router with every process its client, scouting off.

Measured on zenoh 1.10 (one router, clients with usrpwd; tests/unit/test_acl.py):
- A publisher must be told of the subscribers (egress ``declare_subscriber``), else it never
  learns that anyone listens and puts nothing: with that rule on driver-0's own key only, a
  subscriber on ``robot/*/state`` was not announced to it and 0 of 100 allowed puts arrived.
  So every identity may hear every subscriber declaration of the run (who listens where is
  not what the ACL protects); the start-up handshake needs the same for its hello keys.
- Under default deny a liveliness token passes only with a rule (token: ingress
  ``liveliness_token``; watcher: ingress ``declare_liveliness_subscriber``, egress
  ``liveliness_token``), so a token of ``alive/<name>`` is trusted as that identity's.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Literal

from common.dataflow import Ports
from common.topics import RECORDER, ROBOT_TOPICS, SUPERVISOR, Topics

# answer: declare a queryable there (and hear its queries, reply); ask: query there (and hear
# the replies); speak: hold the liveliness token (and handshake subscriber) of that name (a host
# of several robots speaks as each robot's driver-<i>; default: its own)
Verb = Literal["put", "sub", "answer", "ask", "speak"]
ADMIN = "admin"  # flexform faults: the fault policy; a new target
MONITOR = "monitor"


@dataclass(frozen=True, order=True)
class Grant:
    identity: str
    verb: Verb
    key: str  # a key expression


# What identities outside a stack's ports do, by Topics method (None: every identity).
SIDE: dict[str | None, dict[Verb, tuple[str, ...]]] = {
    None: {"sub": ("faults", "supervisor_events")},  # the fault layer; the supervisor's halt
    # a joined host's supervisor answers with its share of the run folder, the run's asks for it
    # (deploy/run_files.py; both log in as the supervisor)
    SUPERVISOR: {"put": ("supervisor_events",), "sub": ("truth", "status", "events"),
                 "answer": ("supervisor_files",), "ask": ("supervisor_files",)},
    ADMIN: {"put": ("faults", "target")},
    MONITOR: {"sub": ("status", "truth", "sheet", "tracks", "target", "state", "events", "supervisor_events")},
    # how much it has recorded (flexform replay --wait-for asks; replay has no identity on a
    # secure run, so no one may ask there: the grant only keeps the declaration from a refusal)
    RECORDER: {"answer": ("recorder_received",)},
}


def _expr(T: Topics, topic: str, robot: int | None) -> str:
    if topic == "all":
        return T.all()
    make = getattr(T, topic)
    return make(robot) if topic in ROBOT_TOPICS else make()


def grants(ns: str, ports: Iterable[Ports], n: int, extra: Iterable[str] = (SUPERVISOR, ADMIN, MONITOR),
           hosts: Mapping[str, Iterable[tuple[str, tuple[int, ...]]]] | None = None) -> list[Grant]:
    """Every (identity, put | sub | answer | speak, key expression or name) of a stack: its
    processes' ports (a per-robot process one identity per robot, its ``own`` ports on that
    robot's keys only), the side table, and the ``extra`` identities outside the stack's
    processes. ``hosts``: per per-robot service, its processes as (name, robots) when one
    serves several (deploy.stack.ProcessSpec.groups): that name is the identity, with the keys
    of its robots only, speaking as each of them."""
    T = Topics(ns)
    out: set[Grant] = set()
    names: list[str] = []
    for p in ports:
        groups = (hosts or {}).get(p.service)
        if groups is None:
            groups = [(p.name(i), (i,)) for i in range(n)] if p.per_robot else [(p.name(None), (None,))]
        for who, robots in groups:
            names.append(who)
            for robot in robots:
                for port in p.inputs.values():
                    out.add(Grant(who, "sub", _expr(T, port.topic, robot if port.own else None)))
                for port in p.outputs.values():
                    out.add(Grant(who, "put", _expr(T, port.topic, robot if port.own else None)))
                out.add(Grant(who, "speak", p.name(robot)))
    names += [x for x in extra if x not in names]
    for who in names:
        for verb, topics in (*SIDE[None].items(), *SIDE.get(who, {}).items()):
            out |= {Grant(who, verb, _expr(T, t, None)) for t in topics}
    speaking = {g.identity for g in out if g.verb == "speak"}
    out |= {Grant(who, "speak", who) for who in names if who not in speaking}  # its own name
    return sorted(out)


def may(grants_: Iterable[Grant], identity: str, verb: Verb, key: str) -> bool:
    """Whether ``identity`` may ``verb`` the concrete ``key`` (a key expression with * and **)."""
    return any(g.identity == identity and g.verb == verb and _includes(g.key, key) for g in grants_)


def _includes(expr: str, key: str) -> bool:
    """Whether the key expression ``expr`` (chunks, *, **) includes the concrete ``key``."""
    def match(e: list[str], k: list[str]) -> bool:
        if not e:
            return not k
        if e[0] == "**":
            return any(match(e[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (e[0] == "*" or e[0] == k[0]) and match(e[1:], k[1:])
    return match(expr.split("/"), key.split("/"))


def access_control(ns: str, grants_: Iterable[Grant], by: Literal["usernames", "cert_common_names"]) -> dict:
    """The router's ``access_control`` section for these grants (default deny)."""
    T = Topics(ns)
    by_identity: dict[str, dict[Verb, list[str]]] = {}
    for g in grants_:
        by_identity.setdefault(g.identity, {"put": [], "sub": [], "answer": [], "ask": [], "speak": []}
                               )[g.verb].append(g.key)
    # every identity: hear subscriber declarations (see the module docstring), watch presence
    rules = [_rule("hear-subscribers", "egress", ["declare_subscriber"], [T.all(), T.hello()]),
             _rule("watch-presence", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [T.alive()]),
             _rule("see-presence", "egress", ["liveliness_token", "reply"], [T.alive()])]
    subjects, policies = [], []
    for who, verbs in sorted(by_identity.items()):
        own = [f"{who}:token", f"{who}:hello"]
        speaks = sorted(verbs["speak"]) or [who]
        rules += [_rule(f"{who}:token", "ingress", ["liveliness_token"], [T.alive(x) for x in speaks]),
                  _rule(f"{who}:hello", "ingress", ["declare_subscriber"], [T.hello(x) for x in speaks])]
        if verbs["put"]:
            rules.append(_rule(f"{who}:put", "ingress", ["put", "delete"], sorted(verbs["put"])))
            own.append(f"{who}:put")
        if verbs["sub"]:
            rules += [_rule(f"{who}:subscribe", "ingress", ["declare_subscriber"], sorted(verbs["sub"])),
                      _rule(f"{who}:receive", "egress", ["put", "delete"], sorted(verbs["sub"]))]
            own += [f"{who}:subscribe", f"{who}:receive"]
        if verbs["answer"]:
            rules += [_rule(f"{who}:answer", "ingress", ["declare_queryable", "reply"], sorted(verbs["answer"])),
                      _rule(f"{who}:queried", "egress", ["query"], sorted(verbs["answer"]))]
            own += [f"{who}:answer", f"{who}:queried"]
        if verbs["ask"]:
            rules += [_rule(f"{who}:ask", "ingress", ["query"], sorted(verbs["ask"])),
                      _rule(f"{who}:answered", "egress", ["reply"], sorted(verbs["ask"]))]
            own += [f"{who}:ask", f"{who}:answered"]
        subjects.append({"id": who, by: [who]})
        policies.append({"id": who, "subjects": [who],
                         "rules": ["hear-subscribers", "watch-presence", "see-presence", *own]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys}
