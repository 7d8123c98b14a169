"""What the monitor draws: flexform messages -> Rerun log calls (no Zenoh, no MCAP, no clock).

`MonitorLog.take(key, msg)` keeps the newest message of each stream; `frame()` logs
what changed since the last frame, each entity at its own message's sim time. The
caller decides how often to call `frame()` (display rate, not physics rate: a
`rr.log` costs ~125 µs). Entity paths (the 2D view shows `world/**`, y up):

    world/robots                    Points2D, radii d_r/2, labels = robot index
    world/formation                 the robots' polygon (closed line strip)
    world/virtual_agents            Points2D on the object's outline (object_model.virtual_weights)
    world/sheet                     LineStrips2D, one per spring, coloured by strain
    world/target                    the target polygon P_T (eq 2), scenario or `target` message
    world/obstacles/true            Points2D, true centres (world/truth), scenario radii
    world/obstacles/tracked         Ellipses2D, track centre and radius
    world/obstacles/uncertainty     LineStrips2D, radius + 3 sigma ellipse from the track covariance
    world/cbf/active                LineStrips2D between the pair each active CBF row binds
    plots/errors                    Scalars [gamma, e_s, e_theta, |e_g|] (controller/status)
    plots/min_h/<kind>              Scalars, smallest barrier value per constraint family
    plots/timing                    Scalars [qp_ms, tick_ms]
    events                          TextLog of world/events
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from common.formation import target_configuration
from common.messages import (
    LIMIT,
    ControllerStatus,
    Event,
    Message,
    Sheet,
    State,
    Target,
    Tracks,
    Truth,
)
from common.object_model import edge_weights, virtual_weights
from services.controller.cbf_rows import KINDS
from services.world.sheet import grid_edges

TIMELINE = "sim_time"
D_R_DEFAULT = 0.35  # robot diameter when no scenario is known [m]
VIRTUAL_DEFAULT = 16  # the CBF config's default virtual agent count
OBSTACLE_R_DEFAULT = 0.5  # radius of a true obstacle nobody told us about [m]
STRAIN_RED = 0.05  # tension strain drawn fully red
H_UNDEFINED = LIMIT  # min_h at or above the message limit stands for "no such rows" (+inf)
ELLIPSE_SIDES = 32

ROW_COLORS = {"agent_agent": (255, 150, 0), "agent_obstacle": (230, 30, 30),
              "virtual_obstacle": (200, 0, 200), "overstretch": (30, 110, 255)}
ERROR_SERIES = ("gamma", "e_s", "e_theta", "|e_g|")
TIMING_SERIES = ("qp_ms", "tick_ms")


@dataclass(frozen=True)
class Scene:
    """What the messages do not carry: sizes and the scenario target."""

    d_r: float = D_R_DEFAULT
    n_virtual: int = VIRTUAL_DEFAULT
    obstacle_r: tuple[float, ...] = ()  # true radii, scenario order
    P_T: np.ndarray | None = None  # 2xN target configuration
    virtual: np.ndarray | None = None  # V x N virtual-agent weights (default: n_virtual on the edges)

    @staticmethod
    def from_scenario(sc) -> Scene:
        W = virtual_weights(sc.start, sc.sheet.outline_array, sc.cbf.virtual_agents)
        return Scene(d_r=sc.d_r, n_virtual=len(W), obstacle_r=tuple(o.radius for o in sc.obstacles),
                     P_T=target_configuration(sc.P_d, sc.s_d, sc.theta_d), virtual=W)

    def virtual_positions(self, P: np.ndarray) -> np.ndarray:
        """The virtual agents x_k = P w_k (common/object_model.py); V x 2."""
        W = self.virtual if self.virtual is not None else edge_weights(P.shape[1], self.n_virtual)
        return (P @ W.T).T


def strain_colors(strains: np.ndarray) -> np.ndarray:
    """Slack springs (strain <= 0) grey-blue; in tension yellow -> red at STRAIN_RED."""
    s = np.clip(np.asarray(strains, float) / STRAIN_RED, 0.0, 1.0)[:, None]
    taut = (1 - s) * np.array([255, 210, 0]) + s * np.array([220, 0, 0])
    slack = np.array([120, 150, 190])
    return np.where(np.asarray(strains)[:, None] > 0, taut, slack).astype(np.uint8)


def ellipse(center, cov2: np.ndarray, r: float, n_sigma: float = 3.0, sides: int = ELLIPSE_SIDES) -> np.ndarray:
    """Closed polygon: half-axes r + n_sigma * sqrt(eig(cov2)) along the covariance's eigenvectors."""
    w, V = np.linalg.eigh(0.5 * (cov2 + cov2.T))
    axes = r + n_sigma * np.sqrt(np.maximum(w, 0.0))
    a = np.linspace(0.0, 2 * np.pi, sides + 1)
    local = np.stack([axes[0] * np.cos(a), axes[1] * np.sin(a)])
    return (V @ local).T + np.asarray(center, float)


def closed(P: np.ndarray) -> np.ndarray:
    """2xN polygon -> (N+1) x 2 closed strip."""
    return np.concatenate([P.T, P.T[:1]])


class MonitorLog:
    """Newest message per stream in, Rerun entities out."""

    def __init__(self, rec: rr.RecordingStream, scene: Scene | None = None):
        self.rec, self.scene = rec, scene or Scene()
        self.latest: dict[type, Message] = {}
        self.dirty: set[type] = set()
        self.states: dict[int, State] = {}
        self.events: list[Event] = []
        self._edges: dict[tuple[int, int], np.ndarray] = {}
        self.frames = 0  # frames that drew something
        self.t = 0.0  # newest sim time seen
        self._draw: dict[type, Callable[[Message], None]] = {
            Truth: self._truth, Sheet: self._sheet, Tracks: self._tracks,
            ControllerStatus: self._status, Target: self._target}

    # -- input ---------------------------------------------------------------------------
    def take(self, key: str, msg: Message) -> None:
        """Remember msg (the newest of its stream wins); other message types are ignored."""
        kind = type(msg)
        if kind is State:
            self.states[msg.robot] = msg
            self.dirty.add(State)
        elif kind is Event:
            self.events.append(msg)
        elif kind in self._draw:
            old = self.latest.get(kind)
            if old is not None and msg.tick < old.tick:
                return  # a late one: the view already shows newer
            self.latest[kind] = msg
            self.dirty.add(kind)
        else:
            return
        self.t = max(self.t, msg.t)

    # -- output --------------------------------------------------------------------------
    def setup(self) -> None:
        """Static styling, the y-up flip and the scenario's target (at t = 0)."""
        rec = self.rec
        # 2D views are y-down (rerun issue 1387): flip the world so the plane reads as a map.
        rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        rec.log("plots/errors", rr.SeriesLines(names=list(ERROR_SERIES)), static=True)
        rec.log("plots/timing", rr.SeriesLines(names=list(TIMING_SERIES)), static=True)
        for k in KINDS:
            rec.log(f"plots/min_h/{k}", rr.SeriesLines(names=[k], colors=[ROW_COLORS[k]]), static=True)
        if self.scene.P_T is not None:
            self._at(0.0, 0)
            self._log_target(self.scene.P_T)

    def frame(self) -> int:
        """Log everything that changed since the last frame; returns how many streams were drawn."""
        drawn = 0
        for kind in (Truth, Sheet, Tracks, ControllerStatus, Target):
            if kind in self.dirty:
                msg = self.latest[kind]
                self._at(msg.t, msg.tick)
                self._draw[kind](msg)
                drawn += 1
        if State in self.dirty and Truth not in self.latest and self.states:
            newest = max(self.states.values(), key=lambda s: s.tick)
            self._at(newest.t, newest.tick)
            self._robots(np.array([self.states[i].p for i in sorted(self.states)], float).T)
            drawn += 1
        for ev in self.events:
            self._at(ev.t, ev.tick)
            self.rec.log("events", rr.TextLog(f"{ev.kind}: {ev.detail}", level="WARN" if ev.kind != "done" else "INFO"))
        drawn += len(self.events)
        self.events.clear()
        self.dirty.clear()
        self.frames += drawn > 0
        return drawn

    def _at(self, t: float, tick: int) -> None:
        self.rec.set_time(TIMELINE, duration=t)
        self.rec.set_time("tick", sequence=tick)

    def _robots(self, P: np.ndarray) -> None:
        rec, n = self.rec, P.shape[1]
        rec.log("world/robots", rr.Points2D(P.T, radii=self.scene.d_r / 2, colors=[(40, 160, 60)],
                                            labels=[str(i) for i in range(n)]))
        rec.log("world/formation", rr.LineStrips2D([closed(P)], colors=[(40, 160, 60)], radii=0.01))
        if self.scene.n_virtual > 0:
            rec.log("world/virtual_agents", rr.Points2D(self.scene.virtual_positions(P),
                                                        radii=0.05, colors=[(120, 200, 120)]))

    def _truth(self, m: Truth) -> None:
        self._robots(np.array(m.robots, float).T)
        if m.obstacles:
            self.rec.log("world/obstacles/true", rr.Points2D(
                m.obstacles, radii=[self._obstacle_r(j) for j in range(len(m.obstacles))],
                colors=[(110, 110, 110)], labels=[f"obstacle {j}" for j in range(len(m.obstacles))]))

    def _obstacle_r(self, j: int) -> float:
        if j < len(self.scene.obstacle_r):
            return self.scene.obstacle_r[j]
        tracks = self.latest.get(Tracks)
        found = [tr.r for tr in tracks.tracks if tr.id == j] if tracks else []
        return found[0] if found else OBSTACLE_R_DEFAULT

    def _sheet(self, m: Sheet) -> None:
        if m.springs:
            edges = np.array(m.springs, np.intp).reshape(-1, 2)
        else:
            edges = self._edges.get((m.nx, m.ny))
            if edges is None:
                edges = self._edges[(m.nx, m.ny)] = grid_edges(m.nx, m.ny)
        X = np.array(m.positions, float)
        segs = np.stack([X[edges[:, 0]], X[edges[:, 1]]], axis=1)
        strains = np.asarray(m.strains, float)
        colors = strain_colors(strains) if len(strains) == len(edges) else [(120, 150, 190)]
        self.rec.log("world/sheet", rr.LineStrips2D(segs, colors=colors, radii=0.008, draw_order=-1.0))

    def _tracks(self, m: Tracks) -> None:
        rec = self.rec
        if not m.tracks:
            rec.log("world/obstacles/tracked", rr.Clear(recursive=False))
            rec.log("world/obstacles/uncertainty", rr.Clear(recursive=False))
            return
        centres = [tr.p for tr in m.tracks]
        rec.log("world/obstacles/tracked", rr.Ellipses2D(
            centers=centres, half_sizes=[(tr.r, tr.r) for tr in m.tracks], colors=[(255, 140, 0)],
            labels=[f"track {tr.id}" for tr in m.tracks]))
        polys = [ellipse(tr.p, np.array(tr.cov, float).reshape(4, 4)[:2, :2], tr.r) for tr in m.tracks]
        rec.log("world/obstacles/uncertainty", rr.LineStrips2D(polys, colors=[(255, 140, 0, 140)], radii=0.01))

    def _status(self, m: ControllerStatus) -> None:
        rec = self.rec
        rec.log("plots/errors", rr.Scalars([m.gamma, m.e_s, m.e_theta, m.e_g_norm]))
        rec.log("plots/timing", rr.Scalars([m.qp_ms, m.tick_ms]))
        for k, v in m.min_h.items():
            if v < H_UNDEFINED:
                rec.log(f"plots/min_h/{k}", rr.Scalars(v))
        self._active(m.active)

    def _active(self, active) -> None:
        """One segment per active row: robot-robot, robot-track, or virtual agent-track."""
        truth, tracks = self.latest.get(Truth), self.latest.get(Tracks)
        P = np.array(truth.robots, float).T if truth else None
        if P is None and self.states:
            P = np.array([self.states[i].p for i in sorted(self.states)], float).T
        Q = [tr.p for tr in tracks.tracks] if tracks else (truth.obstacles if truth else [])
        V = self.scene.virtual_positions(P) if P is not None and self.scene.n_virtual else None
        segs, colors, labels = [], [], []
        for kind, i, j in active:
            a = b = None
            if P is not None and kind in ("agent_agent", "overstretch") and max(i, j) < P.shape[1]:
                a, b = P[:, i], P[:, j]
            elif kind == "agent_obstacle" and P is not None and i < P.shape[1] and j < len(Q):
                a, b = P[:, i], Q[j]
            elif kind == "virtual_obstacle" and V is not None and i < len(V) and j < len(Q):
                a, b = V[i], Q[j]
            if a is not None and min(i, j) >= 0:
                segs.append([a, b])
                colors.append(ROW_COLORS.get(kind, (255, 255, 255)))
                labels.append(f"{kind} {i}-{j}")
        if segs:
            self.rec.log("world/cbf/active", rr.LineStrips2D(segs, colors=colors, labels=labels, radii=0.025,
                                                             show_labels=False))
        else:
            self.rec.log("world/cbf/active", rr.Clear(recursive=False))

    def _target(self, m: Target) -> None:
        self._log_target(target_configuration(np.array(m.P_d, float).T, m.s_d, m.theta_d))

    def _log_target(self, P_T: np.ndarray) -> None:
        self.rec.log("world/target", rr.LineStrips2D([closed(P_T)], colors=[(30, 110, 255)], radii=0.02,
                                                     labels=["target"]))


def blueprint() -> rrb.Blueprint:
    """The 2D view beside the plots."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="world (top view)", origin="/", contents="world/**"),
            rrb.Vertical(
                rrb.TimeSeriesView(name="formation errors", origin="plots/errors"),
                rrb.TimeSeriesView(name="min h per CBF family", origin="plots/min_h"),
                rrb.TimeSeriesView(name="controller time [ms]", origin="plots/timing"),
                rrb.TextLogView(name="events", origin="events"),
                row_shares=[3, 3, 2, 1]),
            column_shares=[3, 2]),
        collapse_panels=True)


def rrd_contents(path: str | Path) -> dict[str, dict[str, list]]:
    """Read an .rrd back: {entity path: {column: rows over all chunks}} (temporal and static)."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        rb = chunk.to_record_batch()
        cols = out.setdefault(chunk.entity_path, {})
        for name in rb.schema.names:
            if name == "rerun.controls.RowId" or name == "log_time":
                continue
            col = rb.column(name)
            values = col.cast("int64").to_pylist() if name == TIMELINE else col.to_pylist()
            cols.setdefault(name, []).extend(values)
    return out
