"""The PNG figures of `flexform report` (matplotlib, Agg), after the paper's Figs. 2-4.

trajectories.png  robot paths, formation polygon + virtual agents at even intervals,
                  obstacles (moving ones at the same instants), target P_T   (Figs. 2-3)
snapshots.png     eight instants: sheet mesh, robots, virtual agents, obstacles (Fig. 3)
errors.png        gamma, e_s, e_theta, 0.1 |e_g| against time, linear and log   (Fig. 4)
distances.png     min distances with D_min, max pair distance with D_max
qp_time.png       QP solve time and controller tick time histograms
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from common.formation import target_configuration  # noqa: E402
from common.metrics import RunMetrics  # noqa: E402

ROBOT, SHEET, OBST, TARGET = "tab:orange", "tab:blue", "tab:brown", "black"
DPI = 130


def arrays(run) -> dict[str, np.ndarray]:
    tr, st = run.truth, run.status
    K = len(tr)
    return {
        "t": np.array([m.t for m in tr]),
        "P": np.array([m.robots for m in tr], float).transpose(0, 2, 1),  # K x 2 x N
        "Q": np.array([m.obstacles for m in tr], float).reshape(K, -1, 2).transpose(0, 2, 1),  # K x 2 x M
        "ts": np.array([m.t for m in st]),
        "gamma": np.array([m.gamma for m in st]), "e_s": np.array([m.e_s for m in st]),
        "e_theta": np.array([m.e_theta for m in st]), "e_g": np.array([m.e_g_norm for m in st]),
        "qp_ms": np.array([m.qp_ms for m in st]), "tick_ms": np.array([m.tick_ms for m in st]),
    }


def target_polygon(run) -> np.ndarray:
    """P_T (eq 2) of the newest target message, else the scenario's."""
    if run.targets:
        m = run.targets[-1]
        return target_configuration(np.array(m.P_d, float).T, m.s_d, m.theta_d)
    sc = run.scenario
    return target_configuration(sc.P_d, sc.s_d, sc.theta_d)


def _closed(V: np.ndarray) -> np.ndarray:
    return np.concatenate([V, V[:, :1]], axis=1)


def _virtual(rm: RunMetrics, P: np.ndarray) -> np.ndarray:
    """The virtual agents x = P w (2 x V)."""
    return P @ rm.Wv


def _view(P: np.ndarray, PT: np.ndarray, Q: np.ndarray, moving: np.ndarray, margin: float = 2.0):
    """Axis box around the robots, the target and the static obstacles; moving ones that
    drive far away are clipped instead of shrinking the formation to a dot."""
    pts = [P.transpose(1, 0, 2).reshape(2, -1), PT]
    if (~moving).any():
        pts.append(Q[0][:, ~moving])
    pts = np.concatenate(pts, axis=1)
    lo, hi = pts.min(axis=1) - margin, pts.max(axis=1) + margin
    return lo, hi


def _instant_index(t: np.ndarray, instants) -> list[int]:
    return sorted({int(np.argmin(np.abs(t - x))) for x in instants})


def _moving(Q: np.ndarray) -> np.ndarray:
    return np.ptp(Q, axis=0).max(axis=0) > 1e-6 if Q.shape[0] else np.zeros(Q.shape[2], bool)


def _sheet_at(run, t: float):
    """The sheet's springs nearest to sim time t as segments (S x 2 x 2), or None."""
    if not run.sheets:
        return None
    m = min(run.sheets, key=lambda s: abs(s.t - t))
    X = np.array(m.positions, float)
    if m.springs:
        E = np.array(m.springs, np.intp).reshape(-1, 2)
    else:  # a grid: its rows and columns
        idx = np.arange(m.nx * m.ny).reshape(m.ny, m.nx)
        E = np.concatenate([np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], axis=1),
                            np.stack([idx[:-1, :].ravel(), idx[1:, :].ravel()], axis=1)])
    return np.stack([X[E[:, 0]], X[E[:, 1]]], axis=1)


def _draw_sheet(ax, segments, alpha=0.6) -> None:
    ax.add_collection(LineCollection(segments, colors=SHEET, linewidths=0.5, alpha=alpha))


def _draw_target(ax, PT: np.ndarray, label: bool = True) -> None:
    C = _closed(PT)
    ax.plot(C[0], C[1], color=TARGET, lw=1.5, label=r"target $P_T$" if label else None)
    ax.plot(PT[0], PT[1], "o", color=TARGET, ms=3)


def _frame(ax, title: str) -> None:
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)


def _save(fig, path: Path, rect=None) -> Path:
    """Lay out, write as PNG, free the figure; the path written."""
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def fig_trajectories(run, a: dict, out: Path) -> Path:
    sc, t, P, Q = run.scenario, a["t"], a["P"], a["Q"]
    rm = RunMetrics(sc)
    radii = np.array([o.radius for o in sc.obstacles])[: Q.shape[2]]
    moving = _moving(Q)
    n_poly = 9
    idx = _instant_index(t, np.linspace(t[0], t[-1], n_poly))
    fig, ax = plt.subplots(figsize=(8, 7.5))
    for i in range(P.shape[2]):
        ax.plot(P[:, 0, i], P[:, 1, i], lw=1.0, color=f"C{i % 10}", label=f"robot {i}")
    for n, k in enumerate(idx):
        shade = 0.25 + 0.75 * n / max(len(idx) - 1, 1)
        C = _closed(P[k])
        ax.plot(C[0], C[1], color=ROBOT, lw=1.2, alpha=shade, label="formation (even intervals)" if n == 0 else None)
        V = _virtual(rm, P[k])
        ax.plot(V[0], V[1], "x", color=ROBOT, ms=3, alpha=shade, label="virtual agents" if n == 0 else None)
        for i in range(P.shape[2]):
            ax.add_patch(Circle(P[k][:, i], sc.d_r / 2, color=ROBOT, alpha=shade, lw=0))
        for j in np.flatnonzero(moving):
            ax.add_patch(Circle(Q[k][:, j], radii[j], fill=False, ec=OBST, alpha=shade, lw=1.0))
            ax.annotate(f"{t[k]:.0f}", Q[k][:, j], fontsize=6, color=OBST, ha="center", va="center")
    for j in range(Q.shape[2]):
        if moving[j]:
            ax.plot(Q[:, 0, j], Q[:, 1, j], "--", color=OBST, lw=0.8,
                    label="moving obstacle (at the same instants)" if j == np.flatnonzero(moving)[0] else None)
        else:
            ax.add_patch(Circle(Q[0][:, j], radii[j], color=OBST, alpha=0.8,
                                label="static obstacle" if j == np.flatnonzero(~moving)[0] else None))
    X = _sheet_at(run, t[-1])
    if X is not None:
        _draw_sheet(ax, X, alpha=0.4)
        ax.plot([], [], color=SHEET, lw=0.5, label=f"sheet at t = {t[-1]:.1f} s")
    PT = target_polygon(run)
    _draw_target(ax, PT)
    lo, hi = _view(P, PT, Q, moving)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    step = (t[-1] - t[0]) / max(n_poly - 1, 1)
    _frame(ax, f"{sc.name}: trajectories, formation every {step:.1f} s (t = 0 ... {t[-1]:.1f} s)")
    ax.legend(fontsize=7, loc="upper left")
    return _save(fig, out / "trajectories.png")


def snapshot_times(t_end: float) -> list[float]:
    """The paper's Fig. 3 instants (0, 1, 2, 4, 6, 8, 10, end) when the run is long enough."""
    paper = [0, 1, 2, 4, 6, 8, 10]
    if t_end > 12:
        return [*paper, t_end]
    return list(np.linspace(0, t_end, 8))


def fig_snapshots(run, a: dict, out: Path) -> Path:
    sc, t, P, Q = run.scenario, a["t"], a["P"], a["Q"]
    rm = RunMetrics(sc)
    radii = np.array([o.radius for o in sc.obstacles])[: Q.shape[2]]
    PT = target_polygon(run)
    idx = _instant_index(t, snapshot_times(t[-1]))
    lo, hi = _view(P, PT, Q, _moving(Q), margin=1.5)
    cols = 4
    rows = (len(idx) + cols - 1) // cols
    aspect = (hi[1] - lo[1]) / (hi[0] - lo[0])  # panels shaped like the data: equal axes, no wasted room
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, (3.4 * aspect + 0.7) * rows + 0.5), squeeze=False)
    for ax, k in zip(axes.ravel(), idx, strict=False):
        for i in range(P.shape[2]):
            ax.plot(P[: k + 1, 0, i], P[: k + 1, 1, i], color="0.6", lw=0.7)
        X = _sheet_at(run, t[k])
        if X is not None:
            _draw_sheet(ax, X)
        C = _closed(P[k])
        ax.plot(C[0], C[1], color=ROBOT, lw=1.0)
        V = _virtual(rm, P[k])
        ax.plot(V[0], V[1], "x", color=ROBOT, ms=3)
        for i in range(P.shape[2]):
            ax.add_patch(Circle(P[k][:, i], sc.d_r / 2, color=ROBOT))
        for j in range(Q.shape[2]):
            ax.add_patch(Circle(Q[k][:, j], radii[j], color=OBST, alpha=0.8))
        _draw_target(ax, PT, label=False)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_title(f"t = {t[k]:.1f} s", fontsize=9)
        ax.set_xlabel("x [m]", fontsize=8)
        ax.set_ylabel("y [m]", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(idx):]:
        ax.axis("off")
    handles = [plt.Line2D([], [], color=ROBOT, marker="o", lw=1, label="robots + formation"),
               plt.Line2D([], [], color=ROBOT, marker="x", lw=0, label="virtual agents"),
               plt.Line2D([], [], color=SHEET, lw=0.8, label="sheet (particle grid)"),
               plt.Line2D([], [], color=OBST, marker="o", lw=0, ms=8, label="obstacles"),
               plt.Line2D([], [], color=TARGET, lw=1.5, label=r"target $P_T$"),
               plt.Line2D([], [], color="0.6", lw=0.7, label="trajectories so far")]
    fig.legend(handles=handles, loc="lower center", ncol=6, fontsize=8)
    fig.suptitle(f"{sc.name}: snapshots", fontsize=11)
    return _save(fig, out / "snapshots.png", rect=(0, 0.05, 1, 0.97))


def fig_errors(run, a: dict, out: Path) -> Path:
    ts = a["ts"]
    series = [(r"$\gamma$", a["gamma"]), (r"$e_s$", a["e_s"]), (r"$e_\theta$ [rad]", a["e_theta"]),
              (r"$0.1\,|e_g|$ [m]", 0.1 * a["e_g"])]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for n, (label, y) in enumerate(series):
        ax1.plot(ts, y, color=f"C{n}", lw=1.2, label=label)
        ax2.semilogy(ts, np.maximum(np.abs(y), 1e-12), color=f"C{n}", lw=1.0, label=f"|{label}|")
    ax1.axhline(0, color="0.5", lw=0.6)
    ax1.set_ylabel("value")
    ax1.set_title(fr"{run.scenario.name}: $\gamma$, $e_s$, $e_\theta$ and $0.1|e_g|$ (controller/status)",
                  fontsize=10)
    ax2.set_ylabel("magnitude (log)")
    ax2.set_xlabel("t [s]")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    return _save(fig, out / "errors.png")


def fig_distances(run, a: dict, out: Path) -> Path:
    sc, t, P, Q = run.scenario, a["t"], a["P"], a["Q"]
    rm = RunMetrics(sc)
    I, J = rm.I, rm.J
    dpair = np.hypot(P[:, 0, I] - P[:, 0, J], P[:, 1, I] - P[:, 1, J])  # K x pairs
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    ax1.plot(t, dpair.min(axis=1), color="C0", label="agent-agent (min over pairs)")
    ax1.axhline(sc.cbf.d_min_agent, color="C0", ls="--", lw=1, label=f"$D_{{min}}$ agent = {sc.cbf.d_min_agent:g} m")
    if Q.shape[2]:
        radii = np.array([o.radius for o in sc.obstacles])[: Q.shape[2]]
        dao = np.hypot(P[:, 0, :, None] - Q[:, 0, None, :], P[:, 1, :, None] - Q[:, 1, None, :])  # K x N x M
        ax1.plot(t, dao.min(axis=(1, 2)), color="C3", label="agent-obstacle centres (min)")
        if rm.Wv.shape[1]:
            Pv = P @ rm.Wv  # K x 2 x V
            dvo = np.hypot(Pv[:, 0, :, None] - Q[:, 0, None, :], Pv[:, 1, :, None] - Q[:, 1, None, :])
            ax1.plot(t, dvo.min(axis=(1, 2)), color="C2", lw=1, label="virtual agent-obstacle (min)")
        for D in sorted(set(np.round(rm.obstacle_D(radii), 6))):
            ax1.axhline(D, color="C3", ls=":", lw=1.2, label=f"$D_{{min}}$ obstacle = {D:g} m")
    ax1.set_ylabel("distance [m]")
    ax1.set_ylim(0, min(ax1.get_ylim()[1], 8.0))
    ax1.set_title(f"{sc.name}: minimum distances (world/truth)", fontsize=10)
    ax2.plot(t, dpair.max(axis=1), color="C4", label="max pair distance")
    ax2.axhline(sc.cbf.d_max, color="C4", ls="--", lw=1, label=f"$D_{{max}}$ = {sc.cbf.d_max:g} m")
    ax2.set_ylabel("distance [m]")
    ax2.set_xlabel("t [s]")
    ax2.set_ylim(0, sc.cbf.d_max * 1.15)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right" if ax is ax1 else "lower right")
    return _save(fig, out / "distances.png")


def fig_qp_time(run, a: dict, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(8, 4.5))
    qp, tick = a["qp_ms"], a["tick_ms"]
    pos = np.concatenate([qp[qp > 0], tick[tick > 0]])
    bins = np.logspace(np.log10(max(pos.min(), 1e-3)), np.log10(pos.max() * 1.05), 60) if pos.size else 30
    ax.hist(qp, bins=bins, color="C0", alpha=0.7, label=f"QP solve (p50 {np.median(qp):.3f} ms, "
                                                         f"p99 {np.percentile(qp, 99):.3f} ms)")
    ax.hist(tick, bins=bins, color="C1", alpha=0.5, label=f"controller tick (p50 {np.median(tick):.3f} ms, "
                                                          f"p99 {np.percentile(tick, 99):.3f} ms)")
    ax.set_xscale("log")
    ax.set_xlabel("time per control tick [ms] (log)")
    ax.set_ylabel("ticks")
    ax.set_title(f"{run.scenario.name}: QP solve time, {len(qp)} ticks (controller/status)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, out / "qp_time.png")


def write_figures(run, metrics: dict, out: Path) -> list[Path]:
    """The figures up to the run's end (metrics t_end): the stack idles on until it is stopped."""
    from dataclasses import replace

    end = metrics["t_end"] + 1e-9
    run = replace(run, truth=[m for m in run.truth if m.t <= end], status=[m for m in run.status if m.t <= end],
                  sheets=[m for m in run.sheets if m.t <= end])
    a = arrays(run)
    paths = [fig_trajectories(run, a, out), fig_snapshots(run, a, out), fig_errors(run, a, out),
             fig_distances(run, a, out)]
    if len(a["qp_ms"]):
        paths.append(fig_qp_time(run, a, out))
    return paths
