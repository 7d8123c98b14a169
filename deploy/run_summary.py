"""The run's books and summary.json: what a stack run achieved, from the world's ground truth and
the controller's status (deploy.supervisor keeps them during the run, tools.report recomputes
them from a recording), with the nodes' stats files.

``SCHEMA_VERSION`` is summary.json's (docs/summary-schema.md), shared with `flexform sim`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.metrics import RunMetrics, tick_stats
from common.scenario import Scenario
from common.scene_check import target_problems
from common.topics import CONTROLLER, DRIVER, WORLD
from common.verdict import held

SCHEMA_VERSION = 1


@dataclass(frozen=True)
class RunRecord:
    """What the supervisor knows of a run that the books do not: how it was run and by whom."""

    run_dir: Path
    realtime: bool
    seed: int
    backend: str
    interrupted: bool
    failed: str | None
    services: list[tuple[str, int, list[int]]]  # (name, restarts, every PID it had)
    cpu_latency: str


class Books:
    """The run's bookkeeping from ground truth (world/truth) and controller/status.

    The run's end is the world's: its world/events "end" names the last tick it published
    (common.verdict.HoldRule on the statuses, t_max, or the supervisor's halt), and the books
    take nothing after it. ``world_ends=False`` is for recordings made before the world ended
    runs: then the books' own hold rule and t_max decide the end, as they used to.
    """

    BATCH = 256  # truth ticks kept before they go into the metrics (one numpy pass for all)

    def __init__(self, sc: Scenario, hold_s: float, world_ends: bool = True):
        self.sc, self.hold = sc, hold_s
        self.world_ends = world_ends
        self.end_why: str | None = None
        self._metrics = RunMetrics(sc)
        self._truths: list = []  # taken, not yet in the metrics
        self.radii = np.array([o.radius for o in sc.obstacles])
        self.t = 0.0
        self.last_tick = -1
        self.last_status = None
        self.t_reached: float | None = None
        self.qp_ms: list[float] = []
        self.tick_ms: list[float] = []
        self.max_strain = 0.0
        self.done = False
        self.first_wall: float | None = None
        self.last_wall = 0.0
        self.statuses = 0
        self.infeasible = 0
        self.fallbacks = 0
        self.end_tick: int | None = None  # tick at which the run was over (from message content)
        self.final_P: list | None = None
        # Uncontrolled robots (ControllerStatus.uncontrolled) as intervals per robot, and per truth
        # tick each robot's distance to its nearest robot, for the smallest one during them.
        self._uc_open: dict[int, dict] = {}  # robot -> the interval still open
        self._uc_closed: list[dict] = []
        self._uc_last: tuple[int, float] | None = None  # (tick, t) of the last status
        self._nearest = np.full((int(round(sc.t_max / sc.dt)) + 2, sc.n), np.inf)

    @property
    def metrics(self) -> RunMetrics:
        """The safety books up to the last truth taken."""
        self._flush()
        return self._metrics

    def _flush(self) -> None:
        """The truths taken since the last flush into the metrics, in one update_many."""
        if not self._truths:
            return
        ms, self._truths = self._truths, []
        P = np.array([m.robots for m in ms], float).transpose(0, 2, 1)
        self._store_nearest(np.array([m.tick for m in ms]), P)
        Q = np.array([m.obstacles for m in ms], float).reshape(len(ms), -1, 2).transpose(0, 2, 1)
        self._metrics.update_many(
            np.array([m.t for m in ms]), P, Q, self.radii[: Q.shape[2]], np.zeros(len(ms), bool),
            physics_contacts={k: np.array([getattr(m, f"contact_{k}") for m in ms])
                              for k in ("agent_agent", "agent_obstacle", "object_obstacle")})

    def _store_nearest(self, ticks: np.ndarray, P: np.ndarray) -> None:
        """Per tick (B,) and robot: the centre distance to its nearest robot, from P (B, 2, N)."""
        if P.shape[2] != self._nearest.shape[1] or len(ticks) == 0:
            return
        if ticks.max() >= len(self._nearest):  # a run past t_max / dt: grow
            grown = np.full((max(2 * len(self._nearest), int(ticks.max()) + 1), P.shape[2]), np.inf)
            grown[: len(self._nearest)] = self._nearest
            self._nearest = grown
        D = np.hypot(P[:, 0, :, None] - P[:, 0, None, :], P[:, 1, :, None] - P[:, 1, None, :])  # (B, N, N)
        D[:, np.arange(P.shape[2]), np.arange(P.shape[2])] = np.inf
        self._nearest[ticks] = D.min(axis=2)

    def _take_uncontrolled(self, m) -> None:
        """Open an interval for a robot the status lists, close it at the first status without it."""
        now = dict(m.uncontrolled)
        for i in [i for i in self._uc_open if i not in now]:
            iv = self._uc_open.pop(i)
            iv["to_tick"], iv["to"] = m.tick, m.t
            self._uc_closed.append(iv)
        for i, why in now.items():
            if i not in self._uc_open and 0 <= i < self.sc.n:
                self._uc_open[i] = {"robot": i, "from_tick": m.tick, "from": m.t, "why": why}
        self._uc_last = (m.tick, m.t)

    def uncontrolled(self) -> list[dict]:
        """Every uncontrolled interval so far, by start: robot, from/to (sim s; to is the first tick
        controlled again, or the last status for one still open), why, and min_dist, the smallest
        centre distance of any robot pair with it during the interval (true positions)."""
        self._flush()
        last_tick, last_t = self._uc_last or (0, 0.0)
        open_ = [{**iv, "to_tick": last_tick, "to": last_t} for iv in self._uc_open.values()]
        out = []
        for iv in sorted([*self._uc_closed, *open_], key=lambda iv: (iv["from_tick"], iv["robot"])):
            near = self._nearest[iv["from_tick"]: iv["to_tick"] + 1, iv["robot"]]
            m = float(near.min()) if len(near) else float("inf")
            out.append({"robot": iv["robot"], "from": round(iv["from"], 4), "to": round(iv["to"], 4),
                        "why": iv["why"], "min_dist": round(m, 4) if np.isfinite(m) else None})
        return out

    @property
    def min_d(self) -> float:
        v = [x for x in (self.metrics.min_dist["agent_agent"], self.metrics.min_dist["agent_obstacle"])
             if np.isfinite(x)]
        return min(v) if v else float("nan")

    def take(self, m) -> None:
        from common.messages import ControllerStatus, Event, Truth

        if self.end_tick is not None and m.tick > self.end_tick:
            return
        if isinstance(m, Truth) and m.tick > self.last_tick:
            self.final_P = m.robots
            now = time.monotonic()
            self.first_wall = self.first_wall or now
            self.last_wall = now
            self.last_tick, self.t = m.tick, m.t
            if self._truths and len(m.obstacles) != len(self._truths[0].obstacles):
                self._flush()  # a batch holds one obstacle count
            self._truths.append(m)
            if len(self._truths) >= self.BATCH:
                self._flush()
            self.max_strain = max(self.max_strain, m.max_strain)
            if not self.world_ends and self.end_tick is None and m.t >= self.sc.t_max - 1e-9:
                self.end_tick, self.end_why = m.tick, "t_max reached"
        elif isinstance(m, ControllerStatus):
            self.last_status = m
            self.statuses += 1
            self.infeasible += m.infeasible
            self.fallbacks += bool(m.fallback)
            self.qp_ms.append(m.qp_ms)
            self.tick_ms.append(m.tick_ms)
            if m.uncontrolled or self._uc_open:
                self._take_uncontrolled(m)
            else:
                self._uc_last = (m.tick, m.t)
            if m.reached:
                self.t_reached = m.t if self.t_reached is None else self.t_reached
            else:
                self.t_reached = None
            # decided from message content alone, so a lockstep run ends on the same tick every time
            if not self.world_ends and self.end_tick is None and held(m.t, self.t_reached, self.hold):
                self.end_tick, self.end_why = m.tick, "target reached and held"
        elif isinstance(m, Event) and m.kind in ("end", "done"):  # "done": recordings before "end"
            self.done = True
            if self.end_tick is None:
                self.end_tick, self.end_why = m.tick, m.detail

    def end_at_last_truth(self, why: str) -> None:
        """The run ends where the books are (the world is gone or did not answer a halt)."""
        if self.end_tick is None:
            self.end_tick, self.end_why = max(self.last_tick, 0), why

    def wall_span(self) -> float:
        return (self.last_wall - self.first_wall) if self.first_wall else 0.0

    @property
    def over(self) -> bool:
        return self.end_tick is not None

    def digests(self, stats: dict[str, dict]) -> dict[str, str]:
        """sha256 over the drivers' per-tick digests of what each robot reported (state) and
        was told (cmd), up to the end tick: equal digests = identical streams."""
        import hashlib

        end = self.end_tick if self.end_tick is not None else self.last_tick
        out = {}
        for stream in ("state", "cmd"):
            h = hashlib.sha256()
            for name in sorted(k for k in stats if k.startswith(DRIVER + "-")):
                rows = stats[name].get("digest", {}).get(stream, {})
                upto = [t for t in rows if int(t) <= end]
                h.update(f"{name}:{rows[max(upto, key=int)] if upto else ''};".encode())
            out[stream] = h.hexdigest()
        return out

    def summary(self, run: RunRecord) -> dict:
        stats = read_stats(run.run_dir)
        drivers = [v for k, v in stats.items() if k.startswith(DRIVER + "-")]
        lat_p50 = [d["state_to_cmd_ms"]["p50"] for d in drivers if d.get("state_to_cmd_ms", {}).get("p50") is not None]
        lat_p99 = [d["state_to_cmd_ms"]["p99"] for d in drivers if d.get("state_to_cmd_ms", {}).get("p99") is not None]
        ctrl = stats.get(CONTROLLER, {})
        world = stats.get(WORLD, {})
        out = {
            "schema_version": SCHEMA_VERSION,
            "scenario": self.sc.name,
            "mode": "realtime" if run.realtime else "lockstep",
            "n_robots": self.sc.n,
            "form": self.sc.cbf.form,
            "cbf": self.sc.cbf.enabled,
            "backend": run.backend,
            "seed": run.seed,
            "dt": self.sc.dt,
            "t_max": self.sc.t_max,
            "interrupted": run.interrupted,
            "failed_service": run.failed,
            **self.outcome(),
            "stack": {
                "services": {name: {"restarts": restarts, "pids": pids,
                                    "rejected": int(sum(stats.get(name, {}).get("rejected", {}).values())),
                                    "cpu_s": stats.get(name, {}).get("cpu_s"),
                                    "sched": stats.get(name, {}).get("sched")}
                             for name, restarts, pids in run.services},
                "cpu_latency": run.cpu_latency,
                "supervisor_cpu_s": round(time.process_time(), 3),
                "restarts": sum(restarts for _, restarts, _ in run.services),
                "rejected": int(sum(sum(v.get("rejected", {}).values()) for v in stats.values())),
                "state_to_cmd_ms": {"p50": round(float(np.median(lat_p50)), 4) if lat_p50 else None,
                                    "p99": round(float(max(lat_p99)), 4) if lat_p99 else None},
                "deadline_misses": world.get("late_ticks", 0),
                "tick_start_late_ms": world.get("tick_start_late_ms"),
                "absent_robot_ticks": world.get("absent_robot_ticks", 0),
                "hops_ms": combine_hops(stats),
                "digests": self.digests(stats),
            },
            "faults": sum_faults(stats),
        }
        out["controller"]["brakes"] = ctrl.get("brakes")
        out["controller"]["pruning"] = ctrl.get("pruning")
        return out

    def outcome(self) -> dict:
        """What the run achieved, from the books alone (summary.json and `flexform report` share it)."""
        st = self.last_status
        target = target_problems(self.sc)
        return {
            # the same rule as the end of the run (take), so a run ended by the hold is reached
            "reached": st is not None and held(st.t, self.t_reached, self.hold),
            "t_reached": None if self.t_reached is None else round(self.t_reached, 4),
            "target_feasible": not target,
            "target_problems": target,
            "t_end": round(self.t, 4),
            "end_tick": self.end_tick if self.end_tick is not None else self.last_tick,
            "end_why": self.end_why,
            "final": {"gamma": st.gamma, "e_s": st.e_s, "e_theta": st.e_theta, "e_g": st.e_g_norm,
                      "P": self.final_P} if st else None,
            **self.metrics.safety(),
            "uncontrolled": self.uncontrolled(),
            "max_strain": round(self.max_strain, 6),
            "controller": {"ticks": self.statuses, "tick_ms": tick_stats(self.tick_ms),
                           "qp_ms": tick_stats(self.qp_ms), "infeasible": self.infeasible,
                           "fallbacks": self.fallbacks},
        }


def combine_hops(stats: dict[str, dict]) -> dict:
    """One-way latency per hop over all receivers: the median of their p50s, the worst p99."""
    by_hop: dict[str, list[dict]] = {}
    for node in stats.values():
        for hop, v in (node.get("hops_ms") or {}).items():
            by_hop.setdefault(hop, []).append(v)
    return {hop: {"p50": round(float(np.median([v["p50"] for v in vs])), 4),
                  "p99": round(max(v["p99"] for v in vs), 4), "n": sum(v["n"] for v in vs),
                  "gap_max_ms": max(v.get("gap_max_ms", 0.0) for v in vs)}
            for hop, vs in sorted(by_hop.items())}


def outage(stats: dict[str, dict], hops: dict[str, dict], tokens_gone: dict[str, int]) -> dict:
    """What a lost link or a partition left: the longest gap between two arrivals per hop
    (any receiver, one key), the ticks the drivers' watchdogs and the world's onboard watchdog
    braked, and how often each service's liveliness token went and came back during the run
    (its session lost and opened again; Zenoh keeps a session through a gap shorter than its
    lease, so a 2 s partition shows as a gap, not as a lost token)."""
    return {"longest_gap_ms": {hop: v["gap_max_ms"] for hop, v in hops.items()},  # combine_hops
            "driver_braking_ticks": {k: v.get("braking_ticks", 0) for k, v in sorted(stats.items())
                                     if k.startswith(DRIVER + "-")},
            "onboard_brake_ticks": stats.get(WORLD, {}).get("absent_robot_ticks", 0),
            "tokens_lost": dict(sorted(tokens_gone.items()))}


def sum_faults(stats: dict[str, dict]) -> dict:
    """Messages the fault layer dropped or delayed, per key and in total, over all nodes."""
    per_key: dict[str, dict[str, int]] = {}
    for node in stats.values():
        for key, c in (node.get("faults") or {}).items():
            slot = per_key.setdefault(key, {"dropped": 0, "delayed": 0})
            for k in slot:
                slot[k] += int(c.get(k, 0))
    return {"dropped": sum(v["dropped"] for v in per_key.values()),
            "delayed": sum(v["delayed"] for v in per_key.values()), "per_key": per_key}


def read_stats(run_dir: Path) -> dict[str, dict]:
    out = {}
    for f in sorted((run_dir / "stats").glob("*.json")):
        try:
            out[f.stem] = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError):
            continue
    return out
