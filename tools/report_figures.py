"""The PNG figures of `flexform report` (matplotlib, Agg), after the paper's Figs. 2-4.

trajectories.png  robot paths from their starts, the formation polygon + virtual agents at
                  even intervals, obstacles with their D_min circle, target P_T  (Figs. 2-3)
snapshots.png     eight instants over the whole run: the start, each obstacle's closest
                  approach to the formation, the arrival, and the widest gaps between (Fig. 3)
errors.png        gamma, e_s, e_theta and |e_g|, each on its own axis          (Fig. 4)
distances.png     distance - bound for agent-agent, agent/virtual agent/polygon-obstacle
                  and overstretch, on a symlog axis so the CBF margin shows
qp_time.png       QP solve time and controller tick time histograms

Every time plot spans 0 .. t_end (metrics "t_end") with t_reached marked; nothing
recorded after t_end is drawn, as the stack may idle on after the run has ended.
Colours come from tools.palette, so a robot looks the same here and in the viewer.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402

from common.formation import target_configuration  # noqa: E402
from common.metrics import RunMetrics, polygon_distances  # noqa: E402
from tools import palette  # noqa: E402
from tools.palette import mpl  # noqa: E402

DPI = 130
SNAPSHOTS = 8
TOL = 1e-9  # a message stamped t_end counts as inside the run
GAP_LINEAR = 0.01  # distances.png: linear within +-1 cm of the bound, logarithmic beyond [m]


@dataclass(frozen=True)
class Span:
    """The one time axis of every time plot [s]."""

    t_end: float
    t_reached: float | None


def clip(run, t_end: float):
    """The run without the messages stamped after t_end."""
    def keep(ms):
        return [m for m in ms if m.t <= t_end + TOL]

    return replace(run, truth=keep(run.truth), status=keep(run.status), sheets=keep(run.sheets),
                   targets=keep(run.targets), events=keep(run.events))


def arrays(run) -> dict[str, np.ndarray]:
    """The run as arrays: world/truth (t, P, Q), the object's points and controller/status."""
    tr, st, rm = run.truth, run.status, RunMetrics(run.scenario)
    K = len(tr)
    P = np.array([m.robots for m in tr], float).transpose(0, 2, 1)  # K x 2 x N
    Q = np.array([m.obstacles for m in tr], float).reshape(K, -1, 2).transpose(0, 2, 1)  # K x 2 x M
    r = np.array([o.radius for o in run.scenario.obstacles])[: Q.shape[2]]
    return {
        "t": np.array([m.t for m in tr]), "P": P, "Q": Q, "r": r, "D": rm.obstacle_D(r),
        "Wv": rm.Wv,  # N x V: virtual agents x = P w (common/object_model.py)
        "outline": P if rm.Wo is None else P @ rm.Wo,  # K x 2 x corners: the object's polygon
        "ts": np.array([m.t for m in st]),
        "gamma": np.array([m.gamma for m in st]), "e_s": np.array([m.e_s for m in st]),
        "e_theta": np.array([m.e_theta for m in st]), "e_g": np.array([m.e_g_norm for m in st]),
        "qp_ms": np.array([m.qp_ms for m in st]), "tick_ms": np.array([m.tick_ms for m in st]),
    }


# ---------------------------------------------------------------- distances to the bounds

def _centre_dist(X: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """|x_i - q_j| for K x 2 x N points and K x 2 x M centres: K x N x M."""
    return np.hypot(X[:, 0, :, None] - Q[:, 0, None, :], X[:, 1, :, None] - Q[:, 1, None, :])


def polygon_gaps(a: dict) -> np.ndarray:
    """Distance from each obstacle centre to the object's polygon - D_min obstacle: K x M [m]."""
    return polygon_distances(a["outline"], a["Q"]) - a["D"]


def gaps(sc, a: dict) -> dict[str, np.ndarray]:
    """Per tick, the smallest (distance - bound) of each kind [m]; below 0 breaks the bound."""
    cbf, P, Q = sc.cbf, a["P"], a["Q"]
    I, J = np.triu_indices(P.shape[2], 1)
    out = {}
    if I.size:
        dP = P[:, :, I] - P[:, :, J]
        dpair = np.hypot(dP[:, 0], dP[:, 1])  # K x pairs
        out["agent_agent"] = dpair.min(axis=1) - cbf.d_min_agent
        out["overstretch"] = cbf.d_max - dpair.max(axis=1)
    if Q.shape[2]:
        out["agent_obstacle"] = (_centre_dist(P, Q) - a["D"]).min(axis=(1, 2))
        if a["Wv"].shape[1]:
            out["virtual_obstacle"] = (_centre_dist(P @ a["Wv"], Q) - a["D"]).min(axis=(1, 2))
        out["polygon_obstacle"] = polygon_gaps(a).min(axis=1)
    return out


# ---------------------------------------------------------------- the snapshot instants

def snapshot_times(t_end: float, keys: dict[float, str], n: int = SNAPSHOTS) -> list[tuple[float, str]]:
    """n instants in 0..t_end as (t, why): the start, the key instants (in their priority order,
    each unless it is next to one already chosen), then the midpoint of the widest gap (to
    t_end) over and over, so the panels spread over the whole run."""
    chosen = {0.0: "start"}
    for t, why in keys.items():
        if min(abs(t - c) for c in chosen) > t_end / (4 * n) and len(chosen) < n:
            chosen[t] = why
    while len(chosen) < n:
        edges = [*sorted(chosen), t_end]
        k = int(np.argmax(np.diff(edges)))
        if edges[k + 1] - edges[k] <= TOL:
            break
        chosen[(edges[k] + edges[k + 1]) / 2] = ""
    return sorted(chosen.items())


def key_instants(a: dict, span: Span, n: int = SNAPSHOTS) -> dict[float, str]:
    """The arrival, then each obstacle's closest approach to the object's polygon, the nearest
    obstacle first (the panels may not hold them all)."""
    arrival = span.t_reached if span.t_reached is not None else span.t_end
    keys = {arrival: "arrival" if span.t_reached is not None else "end"}
    if a["Q"].shape[2] and len(a["t"]):
        g = polygon_gaps(a)  # K x M
        for j in np.argsort(g.min(axis=0))[: n - 2]:
            keys.setdefault(float(a["t"][np.argmin(g[:, j])]), f"closest to o{j}")
    return keys


def _nearest(t: np.ndarray, x: float) -> int:
    return int(np.argmin(np.abs(t - x)))


# ---------------------------------------------------------------- drawing pieces

def target_polygon(run) -> np.ndarray:
    """P_T (eq 2) of the newest target message, else the scenario's."""
    if run.targets:
        m = run.targets[-1]
        return target_configuration(np.array(m.P_d, float).T, m.s_d, m.theta_d)
    sc = run.scenario
    return target_configuration(sc.P_d, sc.s_d, sc.theta_d)


def _closed(V: np.ndarray) -> np.ndarray:
    return np.concatenate([V, V[:, :1]], axis=1)


def _moving(Q: np.ndarray) -> np.ndarray:
    return np.ptp(Q, axis=0).max(axis=0) > 1e-6 if Q.shape[0] else np.zeros(Q.shape[2], bool)


def _view(P: np.ndarray, PT: np.ndarray, Q: np.ndarray, margin: float = 2.0):
    """Axis box around the robots, the target and the static obstacles; moving ones that
    drive far away are clipped instead of shrinking the formation to a dot."""
    pts = [P.transpose(1, 0, 2).reshape(2, -1), PT]
    static = ~_moving(Q)
    if static.any():
        pts.append(Q[0][:, static])
    pts = np.concatenate(pts, axis=1)
    return pts.min(axis=1) - margin, pts.max(axis=1) + margin


def _sheet_at(run, t: float):
    """The sheet's springs at sim time t as segments (S x 2 x 2); None when no world/sheet
    message lies within one publishing interval of t (the recorder may have lost some)."""
    sc = run.scenario
    m = min(run.sheets, key=lambda s: abs(s.t - t), default=None)
    if m is None or abs(m.t - t) > sc.sheet.publish_every * sc.dt + TOL:
        return None
    X = np.array(m.positions, float)
    if m.springs:
        E = np.array(m.springs, np.intp).reshape(-1, 2)
    else:  # a grid: its rows and columns
        idx = np.arange(m.nx * m.ny).reshape(m.ny, m.nx)
        E = np.concatenate([np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], axis=1),
                            np.stack([idx[:-1, :].ravel(), idx[1:, :].ravel()], axis=1)])
    return np.stack([X[E[:, 0]], X[E[:, 1]]], axis=1)


def _draw_sheet(ax, run, t: float, alpha: float = 0.6) -> bool:
    """The sheet at t, or a note that it was not recorded; whether it was drawn."""
    X = _sheet_at(run, t)
    if X is not None:
        ax.add_collection(LineCollection(X, colors=[mpl(palette.SHEET)], linewidths=0.5, alpha=alpha))
    elif run.sheets:
        ax.text(0.98, 0.02, "no sheet message recorded near this t", transform=ax.transAxes,
                fontsize=6, color="0.4", ha="right", va="bottom")
    return X is not None


def _draw_target(ax, PT: np.ndarray, label: bool = True) -> None:
    C = _closed(PT)
    ax.plot(C[0], C[1], color=mpl(palette.TARGET), lw=1.5, label=r"target $P_T$" if label else None)
    ax.plot(PT[0], PT[1], "o", color=mpl(palette.TARGET), ms=3)


def _draw_obstacle(ax, q, r: float, D: float | None, j: int, filled: bool = True, alpha: float = 0.8) -> None:
    """Disc (or outline) of radius r, its dashed D_min circle (unless D is None) and its id oj."""
    c = mpl(palette.OBSTACLE)
    ax.add_patch(Circle(q, r, fc=c if filled else "none", ec=c, alpha=alpha, lw=1.0))
    if D is not None:
        ax.add_patch(Circle(q, D, fill=False, ec=mpl(palette.OBSTACLE_MARGIN), ls="--", lw=0.7, alpha=alpha))
    ax.annotate(f"o{j}", q, fontsize=6, color="white" if filled else c, ha="center", va="center")


def _draw_robots(ax, P: np.ndarray, d_r: float, alpha: float = 1.0, ids: bool = True) -> None:
    """Each robot a disc in its palette colour, its id beside it, away from the centroid."""
    g = P.mean(axis=1, keepdims=True)
    out = (P - g) / np.maximum(np.hypot(*(P - g)), 1e-9)
    for i in range(P.shape[1]):
        c = mpl(palette.robot(i))
        ax.add_patch(Circle(P[:, i], d_r / 2, color=c, alpha=alpha, lw=0))
        if ids:
            ax.annotate(str(i), P[:, i] + (d_r / 2 + 0.35) * out[:, i], fontsize=7, color=c,
                        ha="center", va="center", fontweight="bold")


def _draw_starts(ax, P0: np.ndarray) -> None:
    for i in range(P0.shape[1]):
        ax.plot(*P0[:, i], "s", mfc="none", mec=mpl(palette.robot(i)), ms=6, mew=1.2)


def _draw_formation(ax, P: np.ndarray, Wv: np.ndarray, alpha: float = 1.0, label: bool = False) -> None:
    c, C, V = mpl(palette.FORMATION), _closed(P), P @ Wv
    ax.plot(C[0], C[1], color=c, lw=1.0, alpha=alpha, label="formation polygon" if label else None)
    ax.plot(V[0], V[1], "x", color=c, ms=3, alpha=alpha, label="virtual agents" if label else None)


def _frame(ax, title: str, fontsize: int = 10) -> None:
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]", fontsize=fontsize - 1)
    ax.set_ylabel("y [m]", fontsize=fontsize - 1)
    ax.set_title(title, fontsize=fontsize)
    ax.grid(alpha=0.3)


def _time_axis(ax, span: Span, label: bool = True) -> None:
    """0..t_end [s] with t_reached as a vertical line."""
    ax.set_xlim(0, span.t_end)
    if span.t_reached is not None:
        ax.axvline(span.t_reached, color=mpl(palette.REACHED), ls="--", lw=1,
                   label=fr"$t_{{reached}}$ = {span.t_reached:.1f} s" if label else None)
    ax.grid(alpha=0.3)


# ---------------------------------------------------------------- the figures

def fig_trajectories(run, a: dict, span: Span):
    sc, t, P, Q = run.scenario, a["t"], a["P"], a["Q"]
    moving = _moving(Q)
    n_poly = 9
    idx = sorted({_nearest(t, x) for x in np.linspace(0, span.t_end, n_poly)})
    fig, ax = plt.subplots(figsize=(9.5, 7.5))
    for n, k in enumerate(idx):
        shade = 0.25 + 0.75 * n / max(len(idx) - 1, 1)
        _draw_formation(ax, P[k], a["Wv"], alpha=shade, label=n == 0)
        _draw_robots(ax, P[k], sc.d_r, alpha=shade, ids=False)
        for j in np.flatnonzero(moving):
            _draw_obstacle(ax, Q[k][:, j], a["r"][j], None, j, filled=False, alpha=shade)
            ax.annotate(f"{t[k]:.0f} s", Q[k][:, j] + [0, a["r"][j] + 0.15], fontsize=6,
                        color=mpl(palette.OBSTACLE), ha="center")
    for i in range(P.shape[2]):
        ax.plot(P[:, 0, i], P[:, 1, i], lw=1.2, color=mpl(palette.robot(i)), label=f"robot {i}")
    _draw_starts(ax, P[0])
    _draw_robots(ax, P[-1], sc.d_r)
    for j in range(Q.shape[2]):
        if moving[j]:
            ax.plot(Q[:, 0, j], Q[:, 1, j], ":", color=mpl(palette.OBSTACLE), lw=0.8,
                    label="moving obstacle path" if j == np.flatnonzero(moving)[0] else None)
        else:
            _draw_obstacle(ax, Q[0][:, j], a["r"][j], a["D"][j], j)
    sheet = _draw_sheet(ax, run, t[-1], alpha=0.4)
    PT = target_polygon(run)
    _draw_target(ax, PT)
    _legend_extras(ax, t[-1] if sheet else None)
    lo, hi = _view(P, PT, Q)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    step = span.t_end / max(n_poly - 1, 1)
    _frame(ax, f"{sc.name}: trajectories, formation every {step:.1f} s (t = 0 ... {span.t_end:.1f} s)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1))
    fig.tight_layout()
    return fig


def _legend_extras(ax, t_sheet: float | None) -> None:
    """Legend-only handles for what is drawn as patches or per robot."""
    ax.plot([], [], "s", mfc="none", mec="0.3", ms=6, label="start")
    ax.plot([], [], "o", color=mpl(palette.OBSTACLE), ms=8, label="obstacle oj")
    ax.plot([], [], "--", color=mpl(palette.OBSTACLE_MARGIN), lw=0.8, label=r"$D_{min}$ obstacle")
    if t_sheet is not None:
        ax.plot([], [], color=mpl(palette.SHEET), lw=0.6, label=f"sheet at t = {t_sheet:.1f} s")


def _snapshot_panel(ax, run, a: dict, k: int, why: str, PT: np.ndarray, box) -> None:
    sc, t, P, Q = run.scenario, a["t"], a["P"], a["Q"]
    for i in range(P.shape[2]):
        ax.plot(P[: k + 1, 0, i], P[: k + 1, 1, i], color=mpl(palette.robot(i)), lw=0.7, alpha=0.6)
    _draw_starts(ax, P[0])
    _draw_sheet(ax, run, t[k])
    _draw_formation(ax, P[k], a["Wv"])
    _draw_robots(ax, P[k], sc.d_r)
    for j in range(Q.shape[2]):
        _draw_obstacle(ax, Q[k][:, j], a["r"][j], a["D"][j], j)
    _draw_target(ax, PT, label=False)
    ax.set_xlim(box[0][0], box[1][0])
    ax.set_ylim(box[0][1], box[1][1])
    _frame(ax, f"t = {t[k]:.1f} s" + (f" ({why})" if why else ""), fontsize=9)
    ax.tick_params(labelsize=7)


def fig_snapshots(run, a: dict, span: Span):
    t, PT = a["t"], target_polygon(run)
    plan = snapshot_times(span.t_end, key_instants(a, span))
    box = _view(a["P"], PT, a["Q"], margin=1.5)
    cols = 4
    rows = (len(plan) + cols - 1) // cols
    aspect = (box[1][1] - box[0][1]) / (box[1][0] - box[0][0])  # panels shaped like the data
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, (3.1 * aspect + 0.7) * rows + 0.6), squeeze=False)
    for ax, (x, why) in zip(axes.ravel(), plan, strict=False):
        _snapshot_panel(ax, run, a, _nearest(t, x), why, PT, box)
    for ax in axes.ravel()[len(plan):]:
        ax.axis("off")
    fig.legend(handles=_snapshot_handles(run), loc="lower center", ncol=8, fontsize=8)
    fig.suptitle(f"{run.scenario.name}: snapshots over t = 0 ... {span.t_end:.1f} s", fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    return fig


def _snapshot_handles(run) -> list:
    line = plt.Line2D
    return [line([], [], color=mpl(palette.robot(0)), marker="o", lw=0.7, label="robot i, path so far"),
            line([], [], color="0.3", marker="s", mfc="none", lw=0, label="start"),
            line([], [], color=mpl(palette.FORMATION), lw=1, label="formation polygon"),
            line([], [], color=mpl(palette.FORMATION), marker="x", lw=0, label="virtual agents"),
            *([line([], [], color=mpl(palette.SHEET), lw=0.8, label="sheet")] if run.sheets else []),
            line([], [], color=mpl(palette.OBSTACLE), marker="o", lw=0, ms=8, label="obstacle oj"),
            line([], [], color=mpl(palette.OBSTACLE_MARGIN), ls="--", lw=0.8, label=r"$D_{min}$ obstacle"),
            line([], [], color=mpl(palette.TARGET), lw=1.5, label=r"target $P_T$")]


ERROR_AXES = (  # (array key, palette.ERRORS key, y label, log axis)
    ("gamma", "gamma", r"shape error $\gamma$ [m$^2$]", True),
    ("e_g", "|e_g|", r"centroid error $|e_g|$ [m]", True),
    ("e_s", "e_s", r"scale error $e_s$ [-]", False),
    ("e_theta", "e_theta", r"orientation error $e_\theta$ [rad]", False),
)


def fig_errors(run, a: dict, span: Span):
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5), sharex=True)
    for ax, (key, colour, label, log) in zip(axes.ravel(), ERROR_AXES, strict=True):
        y, c = a[key], mpl(palette.ERRORS[colour])
        if log:
            ax.semilogy(a["ts"], np.maximum(y, 1e-12), color=c, lw=1.2)
        else:
            ax.plot(a["ts"], y, color=c, lw=1.2)
            ax.axhline(0, color="0.5", lw=0.6)
        ax.set_ylabel(label)
        _time_axis(ax, span, label=ax is axes[0, 0])
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    if span.t_reached is not None:
        axes[0, 0].legend(fontsize=8, loc="upper right")
    fig.suptitle(f"{run.scenario.name}: formation errors (controller/status)", fontsize=11)
    fig.tight_layout()
    return fig


def _gap_axis(ax, sc, label: bool) -> None:
    """Symlog: linear within GAP_LINEAR of the bound, so the bound and the margin are apart."""
    ax.set_yscale("symlog", linthresh=GAP_LINEAR, linscale=0.6)
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.axhline(0, color="0.2", lw=1.0, label="bound" if label else None)
    if sc.cbf.form == "sound" and sc.cbf.margin > 0:
        ax.axhline(sc.cbf.margin, color="0.4", ls=":", lw=1.0,
                   label=f"CBF margin {1000 * sc.cbf.margin:g} mm" if label else None)


def _length(x: float) -> str:
    return f"{1000 * x:.0f} mm" if abs(x) < 1 else f"{x:.2f} m"


def _gap_line(ax, t: np.ndarray, y: np.ndarray, colour, name: str) -> None:
    k = int(np.argmin(y))
    ax.plot(t, y, color=mpl(colour), lw=1.2, label=f"{name}: min {_length(y[k])} at {t[k]:.1f} s")
    ax.plot(t[k], y[k], "o", color=mpl(colour), ms=4)


DISTANCE_AXES = (  # (y label, [(gap kind, colour, legend name)])
    (r"agent-agent: $|p_i - p_j| - D_{min}$ [m]", [("agent_agent", palette.ROWS["agent_agent"], "robots")]),
    (r"obstacles: distance $- D_{min}$ [m]",
     [("agent_obstacle", palette.ROWS["agent_obstacle"], "robot centres"),
      ("virtual_obstacle", palette.ROWS["virtual_obstacle"], "virtual agents"),
      ("polygon_obstacle", palette.FORMATION, "formation polygon")]),
    (r"overstretch: $D_{max} - |p_i - p_j|$ [m]", [("overstretch", palette.ROWS["overstretch"], "widest pair")]),
)


def fig_distances(run, a: dict, span: Span):
    sc, t, g = run.scenario, a["t"], gaps(run.scenario, a)
    panels = [(label, [c for c in curves if c[0] in g]) for label, curves in DISTANCE_AXES]
    panels = [p for p in panels if p[1]]
    fig, axes = plt.subplots(len(panels), 1, figsize=(10.5, 2.6 * len(panels) + 0.6), sharex=True,
                             squeeze=False)
    for ax, (label, curves) in zip(axes[:, 0], panels, strict=True):
        first = ax is axes[0, 0]  # the bound, margin and t_reached entries once, on top
        _gap_axis(ax, sc, label=first)
        for kind, colour, name in curves:
            _gap_line(ax, t, g[kind], colour, name)
        ax.set_ylabel(label, fontsize=8)
        _time_axis(ax, span, label=first)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(f"{sc.name}: distance to each CBF bound (world/truth), > 0 is safe", fontsize=11)
    fig.tight_layout()
    return fig


def fig_qp_time(run, a: dict, t_end: float):
    fig, ax = plt.subplots(figsize=(8, 4.5))
    qp, tick = a["qp_ms"], a["tick_ms"]
    pos = np.concatenate([qp[qp > 0], tick[tick > 0]])
    bins = np.logspace(np.log10(max(pos.min(), 1e-3)), np.log10(pos.max() * 1.05), 60) if pos.size else 30
    for key, y, alpha, name in (("qp_ms", qp, 0.7, "QP solve"), ("tick_ms", tick, 0.5, "controller tick")):
        ax.hist(y, bins=bins, color=mpl(palette.TIMING[key]), alpha=alpha,
                label=f"{name} (p50 {np.median(y):.3f} ms, p99 {np.percentile(y, 99):.3f} ms)")
    ax.set_xscale("log")
    ax.set_xlabel("time per control tick [ms]")
    ax.set_ylabel("count [ticks]")
    ax.set_title(f"{run.scenario.name}: QP solve and controller tick time, {len(qp)} ticks in "
                 f"t = 0 ... {t_end:.1f} s (controller/status)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def figures(run, metrics: dict) -> dict[str, plt.Figure]:
    """The figures by file stem, drawn from the messages stamped 0..t_end (metrics t_end)."""
    span = Span(float(metrics["t_end"]), metrics.get("t_reached"))
    run = clip(run, span.t_end)
    a = arrays(run)
    figs = {"trajectories": fig_trajectories(run, a, span), "snapshots": fig_snapshots(run, a, span),
            "errors": fig_errors(run, a, span), "distances": fig_distances(run, a, span)}
    if len(a["qp_ms"]):
        figs["qp_time"] = fig_qp_time(run, a, span.t_end)
    return figs


def write_figures(run, metrics: dict, out: Path) -> list[Path]:
    """Write each figure as out/<name>.png; the paths written."""
    paths = []
    for name, fig in figures(run, metrics).items():
        paths.append(out / f"{name}.png")
        fig.savefig(paths[-1], dpi=DPI)
        plt.close(fig)
    return paths
