"""Stack files (deploy/stacks/*.toml): the processes of a run, their restart policies and
scheduling, the Zenoh profile, the run's timeouts."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from common.toml_fields import ConfigError, _Reader, read_toml
from common.topics import robot_host, robot_service

STACK_DIR = Path(__file__).resolve().parent / "stacks"


RESTART_POLICIES = ("never", "on-failure", "always")
# "none": a peer mesh on loopback, no access control; "usrpwd": a router with access control,
# every process its client with its own login; "mtls": the same with a certificate per
# identity from the key folder `keys` (flexform keys init; docs/security.md)
SECURITY = ("none", "usrpwd", "mtls")


@dataclass(frozen=True)
class ProcessSpec:
    """One service of a stack; count = "robots" starts one per robot (name-<i>, --robot i), or
    with robots_per_process = K one per K robots (a host: <name>s-<a>-<b>, --robots a,..,b)."""

    name: str
    module: str
    args: tuple[str, ...] = ()
    per_robot: bool = False
    restart: str = "on-failure"
    max_restarts: int = 3
    backoff_s: float = 0.5  # first restart delay, doubling per restart
    backoff_cap_s: float = 8.0
    required: bool = False  # the run cannot go on without it (the world: it is the clock)
    wait: bool = True  # the world waits for its token before tick 0 (false: an observer, e.g. a monitor)
    rt_priority: int = 0  # 1..99: run under SCHED_RR at this priority (where the OS allows); 0: normal
    robots_per_process: int = 1  # count = "robots": robots one process serves

    def groups(self, n: int) -> list[tuple[str, tuple[int, ...]]]:
        """(process name, its robots) of each process this spec starts for n robots: one per
        robot named <name>-<i> (robots_per_process 1), else hosts of K consecutive robots named
        <name>s-<first>-<last> (each robot keeps its own name, <name>-<i>, on the bus)."""
        if not self.per_robot:
            return [(self.name, ())]
        k = self.robots_per_process
        if k == 1:
            return [(robot_service(self.name, i), (i,)) for i in range(n)]
        hosts = [tuple(range(a, min(a + k, n))) for a in range(0, n, k)]
        return [(robot_host(self.name, robots), robots) for robots in hosts]

    def bus_names(self, n: int) -> list[str]:
        """The names this spec's processes speak as on the bus (tokens): <name>-<i> per robot."""
        return [robot_service(self.name, i) for i in range(n)] if self.per_robot else [self.name]


@dataclass(frozen=True)
class Stack:
    name: str
    source: str
    scenario: str  # name or path, resolved by load_scenario
    processes: tuple[ProcessSpec, ...]
    zenoh_profile: str = "local"
    readiness_timeout: float = 60.0
    hold_reached_s: float = 1.0  # a run ends once the target is reached and held this long (sim time)
    stall_timeout_s: float = 60.0  # wall s without a new tick before a started run counts as failed
    cpu_latency_us: int | None = None  # a PM QoS request held during the run (common.sched.CpuLatency)
    security: str = "none"  # one of SECURITY
    keys: str | None = None  # mtls: the key folder (relative paths: to the stack file's folder)


def resolve_stack_path(name_or_path: str | Path) -> Path | None:
    """A stack file for this argument, or None if it names a scenario instead."""
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.is_file():
        try:
            return p if "process" in tomllib.loads(p.read_text()) else None
        except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
            return None
    cand = STACK_DIR / f"{name_or_path}.toml"
    return cand if cand.is_file() else None


def load_stack(path: str | Path, scenario: str | None = None) -> Stack:
    return parse_stack(read_toml(path, "stack"), str(path), scenario)


def parse_stack(data: dict, source: str, scenario: str | None = None) -> Stack:
    r = _Reader(source, data)
    name = r.get("name", Path(source).stem)
    sc = scenario if scenario is not None else r.get("scenario")
    if scenario is not None:
        r.get("scenario", None)
    if not isinstance(sc, str) or not sc:
        raise r.fail("scenario", f"expected a scenario name or path, got {sc!r}")
    profile = r.get("zenoh_profile", "local")
    if not isinstance(profile, str) or not profile:
        raise r.fail("zenoh_profile", f"expected a profile name in deploy/zenoh/, got {profile!r}")
    ready = r.num("readiness_timeout", 60.0, lo=0.0, lo_open=True)
    hold = r.num("hold_reached_s", 1.0, lo=0.0)
    stall = r.num("stall_timeout_s", 60.0, lo=0.0, lo_open=True)
    cpu_latency = r.get("cpu_latency_us", None)
    if cpu_latency is not None and (isinstance(cpu_latency, bool) or not isinstance(cpu_latency, int)
                                    or not 0 <= cpu_latency <= 2_000_000_000):
        raise r.fail("cpu_latency_us", f"expected an integer number of microseconds >= 0, got {cpu_latency!r}")
    security = r.choice("security", SECURITY, "none")
    keys = r.get("keys", None)
    if keys is not None and (not isinstance(keys, str) or not keys):
        raise r.fail("keys", f"expected the path of a key folder (flexform keys init DIR), got {keys!r}")
    if security == "mtls" and keys is None:
        raise r.fail("keys", 'security = "mtls" needs keys = "DIR" (make them with `flexform keys init DIR`)')
    if keys is not None:
        keys = str((Path(source).parent / keys).resolve())
    procs = r.get("process")
    if not isinstance(procs, list) or not procs:
        raise r.fail("process", "expected at least one [[process]] table")
    specs = []
    seen = set()
    for k, pt in enumerate(procs):
        if not isinstance(pt, dict):
            raise ConfigError(source, f"process[{k}]", "expected a table")
        pr = _Reader(source, pt, f"process[{k}].")
        pname = pr.get("name")
        if not isinstance(pname, str) or not pname or any(c in pname for c in "/*$#? "):
            raise pr.fail("name", f"expected a service name without / * $ # ? or spaces, got {pname!r}")
        if pname in seen:
            raise pr.fail("name", f"duplicate service name {pname!r}")
        seen.add(pname)
        module = pr.get("module")
        if not isinstance(module, str) or not module.replace(".", "").replace("_", "").isalnum():
            raise pr.fail("module", f"expected a Python module path like services.world, got {module!r}")
        args = pr.get("args", [])
        if not isinstance(args, list) or not all(isinstance(a, str) for a in args):
            raise pr.fail("args", f"expected a list of strings, got {args!r}")
        count = pr.get("count", 1)
        if count not in (1, "robots"):
            raise pr.fail("count", f"expected 1 or \"robots\", got {count!r}")
        per_process = pr.num("robots_per_process", 1, lo=1, integer=True)
        if per_process != 1 and count != "robots":
            raise pr.fail("robots_per_process", 'only a process with count = "robots" serves several robots')
        specs.append(ProcessSpec(
            name=pname, module=module, args=tuple(args), per_robot=count == "robots",
            robots_per_process=int(per_process),
            restart=pr.choice("restart", RESTART_POLICIES, "on-failure"),
            max_restarts=pr.num("max_restarts", 3, lo=0, integer=True),
            backoff_s=pr.num("backoff_s", 0.5, lo=0.0),
            backoff_cap_s=pr.num("backoff_cap_s", 8.0, lo=0.0),
            required=pr.boolean("required", False), wait=pr.boolean("wait", True),
            rt_priority=int(pr.num("rt_priority", 0, lo=0, hi=99, integer=True))))
        pr.check_unknown()
    r.check_unknown()
    if not any(sp.name == "world" for sp in specs):
        raise r.fail("process", "expected a [[process]] named \"world\" (the plant and the clock)")
    return Stack(name=name, source=source, scenario=sc, processes=tuple(specs), zenoh_profile=profile,
                 readiness_timeout=ready, hold_reached_s=hold, stall_timeout_s=stall,
                 cpu_latency_us=cpu_latency, security=security, keys=keys)

