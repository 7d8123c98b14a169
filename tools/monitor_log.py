"""What the monitor draws: flexform messages -> Rerun log calls (no Zenoh, no MCAP, no clock).

`MonitorLog.draw(msg)` logs one message at its own sim time (timeline `sim_time`, seconds;
`tick` beside it). `note(msg)` only remembers what a message tells the others: the newest
truth and tracks (what the active CBF rows bind), the robots' states, and status changes,
which become events. `take(msg)` notes msg and keeps the newest of its stream for `frame()`
to draw: pacing for streams that come faster than a person reads (a `rr.log` costs
~125 µs; the caller picks which). Colours: tools/palette.py.
Entity paths (the 2D view shows `world/**`, y up):

    world/robots                    Points2D, radii d_r/2, robot i in palette.robot(i), labelled i
    world/formation                 the robots' polygon (closed line strip)
    world/virtual_agents            Points2D on the object's outline (object_model.virtual_weights)
    world/sheet                     LineStrips2D, one per spring, coloured by strain
    world/target                    the target polygon P_T (eq 2), scenario or `target` message
    world/obstacles/true            Points2D, true centres (world/truth), scenario radii
    world/obstacles/d_min           Ellipses2D, the obstacle rows' bound D_min around each centre
    world/obstacles/tracked         Ellipses2D, track centre and radius
    world/obstacles/uncertainty     LineStrips2D, radius + 3 sigma ellipse from the track covariance
    world/cbf/active                LineStrips2D between the pair each active CBF row binds
    plots/errors                    Scalars [gamma, e_s, e_theta] (controller/status)
    plots/e_g                       Scalars |e_g|, the centroid error [m]
    plots/min_h/<kind>              Scalars, smallest barrier value h per row family
    plots/active                    Scalars, active CBF rows per family (the legend of world/cbf/active)
    plots/timing                    Scalars [qp_ms, tick_ms]
    events                          TextLog: world and supervisor events; the controller's
                                    fallbacks, uncontrolled robots and reaching the target
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun.blueprint.encodings as rrbe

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
from tools import palette

TIMELINE = "sim_time"
D_R_DEFAULT = 0.35  # robot diameter when no scenario is known [m]
VIRTUAL_DEFAULT = 16  # the CBF config's default virtual agent count
OBSTACLE_R_DEFAULT = 0.5  # radius of a true obstacle nobody told us about [m]
STRAIN_RED = 0.05  # tension strain drawn fully red
H_UNDEFINED = LIMIT  # min_h at or above the message limit stands for "no such rows" (+inf)
ELLIPSE_SIDES = 32
# Tension yellow -> red (palette.SHEET says so, without the two ends)
TAUT_LOW, TAUT_HIGH = (255, 210, 0), (220, 0, 0)
TRACK_ALPHA = 150  # tracks are the obstacle's colour, see-through: an estimate over the truth
ACTIVE_ORDER = 25.0  # active rows over the formation's edges (lines: 20), under the robots (points: 30)

ERROR_SERIES = ("gamma", "e_s", "e_theta")
TIMING_SERIES = ("qp_ms", "tick_ms")
# h of each cbf.form (services/controller/cbf_rows.py): its unit and what it measures
H_UNITS = {"sound": "m/s", "paper": "m²/s²"}
H_MEANING = {"sound": "h = √(2a·gap) + v_r", "paper": "h = 2a(d − D) − v_r²"}
EVENT_LEVELS = {"contact": "ERROR", "brake": "WARN", "slack": "WARN", "uncontrolled": "WARN",
                "restart": "WARN", "halt": "WARN", "exit": "WARN"}  # other kinds INFO (end, reached, ...)


@dataclass(frozen=True)
class Scene:
    """What the messages do not carry: sizes, bounds and the scenario target."""

    d_r: float = D_R_DEFAULT
    n_virtual: int = VIRTUAL_DEFAULT
    obstacle_r: tuple[float, ...] = ()  # true radii, scenario order
    P_T: np.ndarray | None = None  # 2xN target configuration
    virtual: np.ndarray | None = None  # V x N virtual-agent weights (default: n_virtual on the edges)
    d_min: tuple[float, ...] = ()  # per obstacle: the centre distance its rows keep [m]
    cbf_form: str = "sound"  # the config default
    bounds: tuple[float, float, float, float] | None = None  # x0, x1, y0, y1 of the whole run [m]

    @staticmethod
    def from_scenario(sc) -> Scene:
        W = virtual_weights(sc.start, sc.sheet.outline_array, sc.cbf.virtual_agents)
        P_T = target_configuration(sc.P_d, sc.s_d, sc.theta_d)
        r = tuple(o.radius for o in sc.obstacles)
        # the rows' bound (cbf_rows.RowBuilder.obstacle_bounds): D_min, never less than touching
        d_min = tuple(max(sc.cbf.d_min_obstacle, rj + sc.d_r / 2) for rj in r)
        pts = [sc.start.T, P_T.T]
        for o, D in zip(sc.obstacles, d_min, strict=True):
            centres = np.array([[w[1], w[2]] for w in o.path] or [o.center], float)
            pts += [centres - D, centres + D]
        lo, hi = np.min(np.concatenate(pts), axis=0) - 1.0, np.max(np.concatenate(pts), axis=0) + 1.0
        return Scene(d_r=sc.d_r, n_virtual=len(W), obstacle_r=r, P_T=P_T, virtual=W, d_min=d_min,
                     cbf_form=sc.cbf.form, bounds=(lo[0], hi[0], lo[1], hi[1]))

    @property
    def n_robots(self) -> int | None:
        return None if self.virtual is None else self.virtual.shape[1]

    @property
    def h_unit(self) -> str:
        return H_UNITS.get(self.cbf_form, "?")

    def virtual_positions(self, P: np.ndarray) -> np.ndarray:
        """The virtual agents x_k = P w_k (common/object_model.py); V x 2."""
        W = self.virtual if self.virtual is not None else edge_weights(P.shape[1], self.n_virtual)
        return (P @ W.T).T


def strain_colors(strains: np.ndarray) -> np.ndarray:
    """Slack springs (strain <= 0) palette.SHEET; in tension yellow -> red at STRAIN_RED."""
    s = np.clip(np.asarray(strains, float) / STRAIN_RED, 0.0, 1.0)[:, None]
    taut = (1 - s) * np.array(TAUT_LOW) + s * np.array(TAUT_HIGH)
    return np.where(np.asarray(strains)[:, None] > 0, taut, np.array(palette.SHEET)).astype(np.uint8)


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


def status_events(old: ControllerStatus | None, new: ControllerStatus) -> list[tuple[str, str]]:
    """(kind, detail) of what changed from one status to the next: a fallback starting or
    ending, robots becoming uncontrolled or controlled again, the target reached or left."""
    out = []
    was_fallback = old.fallback if old else ""
    if new.fallback and new.fallback != was_fallback:
        why = " (QP infeasible)" if new.infeasible else ""
        out.append((new.fallback, f"controller fallback {new.fallback}{why}"))
    elif was_fallback and not new.fallback:
        out.append(("fallback_end", f"controller fallback {was_fallback} ended"))
    was_unc, unc = dict(old.uncontrolled) if old else {}, dict(new.uncontrolled)
    out += [("uncontrolled", f"robot {i} planned around as uncontrolled ({unc[i]})")
            for i in sorted(unc.keys() - was_unc.keys())]
    out += [("controlled", f"robot {i} controlled again") for i in sorted(was_unc.keys() - unc.keys())]
    if new.reached and not (old and old.reached):
        out.append(("reached", f"target reached: gamma {new.gamma:.3g}, |e_g| {new.e_g_norm:.3g} m"))
    elif old and old.reached and not new.reached:
        out.append(("left_target", "target no longer reached"))
    return out


class MonitorLog:
    """Messages in, Rerun entities out, each at its message's sim time."""

    def __init__(self, rec: rr.RecordingStream, scene: Scene | None = None):
        self.rec, self.scene = rec, scene or Scene()
        self.pending: dict[type, Message] = {}  # take(): the newest undrawn message per stream
        self.truth: Truth | None = None  # the newest truth and tracks seen: what active rows bind
        self.tracks: Tracks | None = None
        self.status: ControllerStatus | None = None  # the previous status, for status_events
        self.states: dict[int, State] = {}
        self._obstacles_drawn: list | None = None
        self._edges: dict[tuple[int, int], np.ndarray] = {}
        self.drawn = 0  # messages drawn
        self.frames = 0  # frames that drew something
        self.t = 0.0  # newest sim time seen
        self._draw: dict[type, Callable] = {
            Truth: self._truth, Sheet: self._sheet, Tracks: self._tracks, ControllerStatus: self._status,
            Target: self._target, Event: self._event, State: self._state}

    # -- input ---------------------------------------------------------------------------
    def draw(self, msg: Message) -> bool:
        """Log msg at its own sim time; False for a message type the monitor does not draw."""
        if type(msg) not in self._draw:
            return False
        self.note(msg)
        self._at(msg.t, msg.tick)
        self._draw[type(msg)](msg)
        self.drawn += 1
        return True

    def take(self, msg: Message) -> None:
        """Keep msg for the next frame() if it is the newest of its stream (States: per robot)."""
        kind = type(msg)
        if kind not in self._draw:
            return
        self.note(msg)
        if kind is State:
            return  # kept in self.states; frame() draws them when there is no truth
        old = self.pending.get(kind)
        if old is None or msg.tick >= old.tick:
            self.pending[kind] = msg

    def note(self, msg: Message) -> None:
        """Remember what msg tells beyond its own entity (joins, events, sim time); draw nothing
        of msg itself. Status changes are logged as events here, at the status's time."""
        kind = type(msg)
        if kind is Truth and (self.truth is None or msg.tick >= self.truth.tick):
            self.truth = msg
        elif kind is Tracks and (self.tracks is None or msg.tick >= self.tracks.tick):
            self.tracks = msg
        elif kind is State:
            self.states[msg.robot] = msg
        elif kind is ControllerStatus:
            if self.status is None or msg.tick > self.status.tick:
                for ev_kind, detail in status_events(self.status, msg):
                    self._at(msg.t, msg.tick)
                    self._log_event(ev_kind, detail)
                self.status = msg
        self.t = max(self.t, msg.t)

    # -- output --------------------------------------------------------------------------
    def setup(self) -> None:
        """Static styling, the y-up flip and the scenario's target (at t = 0)."""
        rec = self.rec
        # 2D views are y-down (rerun issue 1387): flip the world so the plane reads as a map.
        rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        series = [("plots/errors", ERROR_SERIES, [palette.ERRORS[k] for k in ERROR_SERIES]),
                  ("plots/e_g", ("|e_g| [m]",), [palette.ERRORS["|e_g|"]]),
                  ("plots/timing", TIMING_SERIES, [palette.TIMING[k] for k in TIMING_SERIES]),
                  ("plots/active", KINDS, [palette.ROWS[k] for k in KINDS])]
        series += [(f"plots/min_h/{k}", (k,), [palette.ROWS[k]]) for k in KINDS]
        for path, names, colors in series:
            rec.log(path, rr.SeriesLines(names=list(names), colors=colors, widths=1.5), static=True)
        if self.scene.P_T is not None:  # the scenario's target holds from t = 0
            self._at(0.0, 0)
            self._log_target(self.scene.P_T)

    def frame(self) -> int:
        """Draw what take() kept (the newest per stream); returns how many messages were drawn."""
        pending, self.pending = self.pending, {}
        for msg in sorted(pending.values(), key=lambda m: m.t):
            self._at(msg.t, msg.tick)
            self._draw[type(msg)](msg)
        drawn = len(pending)
        if self.truth is None and self._robots_from_states():
            drawn += 1
        self.drawn += drawn
        self.frames += drawn > 0
        return drawn

    def _at(self, t: float, tick: int) -> None:
        self.rec.set_time(TIMELINE, duration=t)
        self.rec.set_time("tick", sequence=tick)

    def _robots(self, P: np.ndarray) -> None:
        rec, n = self.rec, P.shape[1]
        rec.log("world/robots", rr.Points2D(P.T, radii=self.scene.d_r / 2, colors=[palette.robot(i) for i in range(n)],
                                            labels=[str(i) for i in range(n)]))
        rec.log("world/formation", rr.LineStrips2D([closed(P)], colors=[palette.FORMATION], radii=0.015))
        if self.scene.n_virtual > 0 and self.scene.n_robots in (None, n):
            rec.log("world/virtual_agents", rr.Points2D(self.scene.virtual_positions(P), radii=0.05,
                                                        colors=[palette.FORMATION]))

    def _truth(self, m: Truth) -> None:
        self._robots(np.array(m.robots, float).T)
        if m.obstacles != self._obstacles_drawn:  # most obstacles stand still: log them when they move
            self._obstacles_drawn = m.obstacles
            self._log_obstacles(m.obstacles)

    def _state(self, m: State) -> None:
        if self.truth is None:  # the world's truth, when there is one, is what the view shows
            self._robots_from_states()

    def _robots_from_states(self) -> bool:
        """Robots at their reported states, once every robot has reported."""
        n = self.scene.n_robots or max(self.states, default=-1) + 1
        if n == 0 or len(self.states) < n:
            return False
        self._robots(np.array([self.states[i].p for i in range(n)], float).T)
        return True

    def _log_obstacles(self, centres: list) -> None:
        rec, m = self.rec, len(centres)
        if not m:
            rec.log("world/obstacles/true", rr.Clear(recursive=False))
            rec.log("world/obstacles/d_min", rr.Clear(recursive=False))
            return
        rec.log("world/obstacles/true", rr.Points2D(
            centres, radii=[self._obstacle_r(j) for j in range(m)], colors=[palette.OBSTACLE],
            labels=[f"o{j}" for j in range(m)]))
        d_min = self.scene.d_min[:m]
        if d_min:
            rec.log("world/obstacles/d_min", rr.Ellipses2D(
                centers=centres[:len(d_min)], half_sizes=[(D, D) for D in d_min], line_radii=0.01,
                colors=[palette.OBSTACLE_MARGIN], labels=["D_min"] * len(d_min), show_labels=False))

    def _obstacle_r(self, j: int) -> float:
        if j < len(self.scene.obstacle_r):
            return self.scene.obstacle_r[j]
        found = [tr.r for tr in self.tracks.tracks if tr.id == j] if self.tracks else []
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
        colors = strain_colors(strains) if len(strains) == len(edges) else [palette.SHEET]
        self.rec.log("world/sheet", rr.LineStrips2D(segs, colors=colors, radii=0.008, draw_order=-1.0))

    def _tracks(self, m: Tracks) -> None:
        rec = self.rec
        if not m.tracks:
            rec.log("world/obstacles/tracked", rr.Clear(recursive=False))
            rec.log("world/obstacles/uncertainty", rr.Clear(recursive=False))
            return
        seen = (*palette.OBSTACLE, TRACK_ALPHA)
        rec.log("world/obstacles/tracked", rr.Ellipses2D(
            centers=[tr.p for tr in m.tracks], half_sizes=[(tr.r, tr.r) for tr in m.tracks], colors=[seen],
            line_radii=0.02, labels=[f"track {tr.id}" for tr in m.tracks], show_labels=False))
        polys = [ellipse(tr.p, np.array(tr.cov, float).reshape(4, 4)[:2, :2], tr.r) for tr in m.tracks]
        rec.log("world/obstacles/uncertainty", rr.LineStrips2D(polys, colors=[seen], radii=0.01))

    def _status(self, m: ControllerStatus) -> None:
        rec = self.rec
        rec.log("plots/errors", rr.Scalars([m.gamma, m.e_s, m.e_theta]))
        rec.log("plots/e_g", rr.Scalars(m.e_g_norm))
        rec.log("plots/timing", rr.Scalars([m.qp_ms, m.tick_ms]))
        for k, v in m.min_h.items():
            if v < H_UNDEFINED and k in palette.ROWS:
                rec.log(f"plots/min_h/{k}", rr.Scalars(v))
        kinds = [kind for kind, _, _ in m.active]
        rec.log("plots/active", rr.Scalars([kinds.count(k) for k in KINDS]))
        self._active(m.active)

    def _active(self, active) -> None:
        """One segment per active row: robot-robot, robot-track, or virtual agent-track."""
        truth, tracks = self.truth, self.tracks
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
                colors.append(palette.ROWS.get(kind, palette.FORMATION))
                labels.append(f"{kind} {i}-{j}")
        if segs:
            self.rec.log("world/cbf/active", rr.LineStrips2D(segs, colors=colors, labels=labels, radii=0.035,
                                                             show_labels=False, draw_order=ACTIVE_ORDER))
        else:
            self.rec.log("world/cbf/active", rr.Clear(recursive=False))

    def _target(self, m: Target) -> None:
        self._log_target(target_configuration(np.array(m.P_d, float).T, m.s_d, m.theta_d))

    def _log_target(self, P_T: np.ndarray) -> None:
        self.rec.log("world/target", rr.LineStrips2D([closed(P_T)], colors=[palette.TARGET], radii=0.02,
                                                     labels=["target P_T"]))

    def _event(self, m: Event) -> None:
        self._log_event(m.kind, m.detail)

    def _log_event(self, kind: str, detail: str) -> None:
        self.rec.log("events", rr.TextLog(f"{kind}: {detail}", level=EVENT_LEVELS.get(kind, "INFO")))


WHOLE_RUN = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                 end=rrb.TimeRangeBoundary.infinite())
# legends where a run's curves leave room: errors settle at 0, |e_g| decays, h rises from 0
LEGEND = {"plots/errors": "RightBottom", "plots/e_g": "RightTop", "plots/min_h": "RightBottom",
          "plots/active": "RightTop", "plots/timing": "RightTop"}


def _plot(name: str, origin: str) -> rrb.TimeSeriesView:
    """A plot of the whole run whatever the time cursor."""
    return rrb.TimeSeriesView(name=name, origin=origin, time_ranges=WHOLE_RUN,
                              plot_legend=rrb.PlotLegend(corner=LEGEND[origin], visible=True))


def _events() -> rrb.TextLogView:
    """sim time, level and text; not the entity path (always /events), tick or log time."""
    columns = rrb.archetypes.TextLogColumns(
        timeline_columns=[rrbe.TimelineColumn(timeline=TIMELINE, visible=True),
                          rrbe.TimelineColumn(timeline="tick", visible=False),
                          rrbe.TimelineColumn(timeline="log_time", visible=False)],
        text_log_columns=[rrbe.TextLogColumn("LogLevel"), rrbe.TextLogColumn("Body"),
                          rrbe.TextLogColumn("EntityPath", visible=False)])
    return rrb.TextLogView(name="events", origin="events", columns=columns)


def blueprint(scene: Scene | None = None, live: bool = False) -> rrb.Blueprint:
    """The 2D view over the events and controller time, beside the plots, on sim_time.

    A recording opens at its start (t = 0) and plays: the viewer starts a timeline it plays
    at the timeline's first time, and one it follows at the last (re_viewer_context
    time_control.rs). Live, it follows the newest data."""
    scene = scene or Scene()
    bounds = None
    if scene.bounds is not None:  # in the view's y-down frame: the world's y flipped
        x0, x1, y0, y1 = scene.bounds
        bounds = rrb.VisualBounds2D(x_range=[x0, x1], y_range=[-y1, -y0])
    unit = scene.h_unit
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="world (top view): robots i, sheet strain, obstacles and their D_min, "
                                       "tracks, target P_T, active CBF rows", origin="/", contents="world/**",
                                  visual_bounds=bounds),
                rrb.Horizontal(_events(), _plot("controller time [ms]", "plots/timing"), column_shares=[3, 2]),
                row_shares=[3, 1]),
            rrb.Vertical(
                _plot("formation errors: gamma, e_s, e_theta [rad]", "plots/errors"),
                _plot("|e_g| [m]: centroid error", "plots/e_g"),
                _plot(f"min h [{unit}] per CBF row family: {H_MEANING.get(scene.cbf_form, 'h')}, "
                      "< 0 unsafe", "plots/min_h"),
                _plot("active CBF rows per family (the lines in the top view)", "plots/active")),
            column_shares=[3, 2]),
        rrb.TimePanel(timeline=TIMELINE, play_state="following" if live else "playing", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"))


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
