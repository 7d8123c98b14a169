"""Scenario TOML -> validated, frozen config objects (common.toml_fields reads the fields)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.toml_fields import ConfigError, _dataclass_from, _positive, _Reader, read_toml

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"


@dataclass(frozen=True)
class Gains:
    """Nominal controller gains (eqs 8-10, 17-20), the paper's names."""

    k1H: float = 4.0
    k2H: float = 2.0
    k1G: float = 4.0
    k2G: float = 2.0
    alpha_H: float = 1.0
    alpha_G: float = 10.0
    k1s: float = 3.0
    k2s: float = 1.0
    k1g: float = 0.2
    k2g: float = 1.0
    k1theta: float = 3.0
    k2theta: float = 1.0


@dataclass(frozen=True)
class CBF:
    enabled: bool = True
    form: str = "sound"  # "paper" | "sound"
    d_min_agent: float = 1.35  # D_min agent-agent, centre to centre [m]
    d_min_obstacle: float = 1.35  # D_min agent/virtual - obstacle centre [m]
    d_max: float = 5.0  # D_max, overstretch bound [m]
    virtual_agents: int = 16
    eps: float = 3.0  # epsilon(h) = eps * h
    eps_max: float = 1.0  # epsilon'(h') = eps_max * h'
    margin: float = 0.03  # sound form: keep this far inside the bounds [m]
    brake_fraction: float = 0.6  # sound form: share of alpha_i + alpha_j the barrier may count on
    # sound form: the synchronized stop every robot could make at once (cbf_rows._stop_rows):
    # rest within stop_time [s]; so no robot is faster than brake_fraction * alpha_i * stop_time
    stop_time: float = 1.0
    # sound form, inside the margin band or past a bound: the row asks the gap to reopen at
    # restore_rate x depth [1/s], at most restore_speed [m/s], against an acceleration error of
    # up to accel_error per robot [m/s^2] (noise, a late command), so an excursion decays.
    restore_rate: float = 1.0
    restore_speed: float = 0.2
    accel_error: float = 0.0
    # sound form: a moving obstacle is kept clear of as the capsule it sweeps in this long [s]
    # (cbf_rows.RowBuilder.relative), so a robot that stops answering and brakes where it is
    # (its driver killed or frozen, the controller gone) is not in its path for that long
    outage_horizon: float = 2.5
    slack_weight: float = 1e3  # weight of the CBF slack in the relaxed QP
    max_obstacles: int = 0  # rows reserved for obstacles (0 = as many as the scenario has)


@dataclass(frozen=True)
class Obstacle:
    center: tuple[float, float]
    radius: float
    velocity: tuple[float, float] = (0.0, 0.0)
    # Waypoints (t, x, y), piecewise linear in time; holds the last one. Overrides velocity.
    path: tuple[tuple[float, float, float], ...] = ()

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """True position and velocity at sim time t."""
        if self.path:
            ts = np.array([w[0] for w in self.path])
            xy = np.array([[w[1], w[2]] for w in self.path])
            if t <= ts[0]:
                return xy[0].copy(), np.zeros(2)
            if t >= ts[-1]:
                return xy[-1].copy(), np.zeros(2)
            k = int(np.searchsorted(ts, t, side="right")) - 1
            v = (xy[k + 1] - xy[k]) / (ts[k + 1] - ts[k])
            return xy[k] + v * (t - ts[k]), v
        c = np.asarray(self.center, float)
        v = np.asarray(self.velocity, float)
        return c + v * t, v.copy()


@dataclass(frozen=True)
class Sheet:
    grid: tuple[int, int] = (9, 9)
    # Rest size factor: springs are at rest when a grasp pair is d_max apart (taut only then).
    taut_at: str = "d_max"  # "d_max" | "start"
    k_tension: float = 200.0  # spring stiffness in tension [N/m]
    k_compression: float = 0.02  # weak in compression: a real sheet folds instead
    damping: float = 0.5  # with the light particles, inside the explicit-spring stability limit
    particle_mass: float = 0.003  # 0.23 kg for 9x9: a slack sheet barely loads the robots
    particle_radius: float = 0.02
    publish_every: int = 10  # ticks between world/sheet messages
    # Gravity in the top view: each particle is pulled toward its place in the grasp polygon
    # (omega = sqrt(k/m) = 20 rad/s at the default mass, critically damped).
    sag_stiffness: float = 1.2  # [N/m]
    sag_damping: float = 0.12  # [N s/m]
    # The sheet's footprint at the start (K points, a simple polygon holding every robot's start,
    # inside or on it). Empty: the grasp polygon itself (common/object_model.py).
    outline: tuple[tuple[float, float], ...] = ()

    @property
    def outline_array(self) -> np.ndarray | None:
        """The outline as K x 2, or None for the grasp polygon."""
        return np.array(self.outline, float) if self.outline else None


@dataclass(frozen=True)
class Planner:
    """The nominal's way around obstacles (services/controller/detour.py); off: the paper's."""

    detour: bool = False  # steer the centroid around obstacles instead of straight at g_d
    clearance: float = 0.3  # [m] kept between the formation's disc and an obstacle's bound
    replan_s: float = 0.5  # [s] at most this often, while the straight line is blocked


@dataclass(frozen=True)
class Sensors:
    detection_sigma: float = 0.0  # obstacle detection noise, std dev [m]
    miss_rate: float = 0.0  # probability a detection is missed


@dataclass(frozen=True)
class Scenario:
    name: str
    source: str
    start: np.ndarray  # 2xN start positions P(0)
    alpha: np.ndarray  # N acceleration limits alpha_i [m/s^2]
    d_r: float  # robot diameter [m]
    robot_mass: float
    P_d: np.ndarray  # 2xN target shape, placed (eq 2 before s_d, theta_d)
    s_d: float
    theta_d: float  # [rad]
    gains: Gains
    cbf: CBF
    obstacles: tuple[Obstacle, ...]
    dt: float
    t_max: float
    noise: float  # uniform actuation noise, fraction of alpha_i
    seed: int
    sheet: Sheet = field(default_factory=Sheet)
    sensors: Sensors = field(default_factory=Sensors)
    planner: Planner = field(default_factory=Planner)

    @property
    def n(self) -> int:
        return self.start.shape[1]

    @property
    def g_d(self) -> np.ndarray:
        return self.P_d.mean(axis=1)

    def replace(self, **changes: Any) -> Scenario:
        from dataclasses import replace

        return replace(self, **changes)


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """A path, or a bare name looked up in deploy/scenarios/ (paper-s1 -> paper-s1.toml)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or "/" in str(name_or_path):
        return p
    return SCENARIO_DIR / f"{name_or_path}.toml"


def load_scenario(name_or_path: str | Path) -> Scenario:
    path = resolve_scenario_path(name_or_path)
    return parse_scenario(read_toml(path, "scenario"), str(path), default_name=path.stem)


def parse_scenario(data: dict, source: str = "<scenario>", default_name: str = "scenario") -> Scenario:
    r = _Reader(source, data)
    name = r.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise r.fail("name", f"expected a non-empty string, got {name!r}")
    dt = r.num("dt", lo=0.0, lo_open=True, hi=1.0)
    t_max = r.num("t_max", lo=0.0, lo_open=True)
    seed = r.num("seed", 0, lo=0, integer=True)

    rob = r.sub("robots", required=True)
    start = rob.points("start").T
    n = start.shape[1]
    if n < 3:
        raise rob.fail("start", f"expected at least 3 robots (a polygon), got {n}")
    a = rob.get("alpha")
    if isinstance(a, list):
        if len(a) != n:
            raise rob.fail("alpha", f"expected {n} values (one per robot in robots.start), got {len(a)}")
        alpha = np.array([_positive(rob, "alpha", x, k) for k, x in enumerate(a)])
    else:
        alpha = np.full(n, rob.num("alpha", lo=0.0, lo_open=True))
    d_r = rob.num("diameter", lo=0.0, lo_open=True)
    mass = rob.num("mass", 1.0, lo=0.0, lo_open=True)
    rob.check_unknown()

    tg = r.sub("target", required=True)
    if "vertices" in tg.table and "polar" in tg.table:
        raise tg.fail("polar", "give either target.vertices or target.polar, not both")
    if "polar" in tg.table:
        pol = tg.sub("polar")
        radius = pol.num("radius", lo=0.0, lo_open=True)
        angles = pol.get("angles_deg")
        if not isinstance(angles, list) or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in angles):
            raise pol.fail("angles_deg", f"expected a list of numbers, got {angles!r}")
        shape = np.array([[radius * math.cos(math.radians(x)), radius * math.sin(math.radians(x))]
                          for x in angles]).T
        pol.check_unknown()
    else:
        shape = tg.points("vertices").T
    if shape.shape[1] != n:
        raise tg.fail("vertices" if "vertices" in tg.table else "polar.angles_deg",
                      f"expected {n} vertices (one per robot in robots.start), got {shape.shape[1]}")
    rot = math.radians(tg.num("rotate_deg", 0.0))
    centroid = np.array(tg.vec2("centroid"))
    shape_b = shape - shape.mean(axis=1, keepdims=True)
    P_d = _rot(rot) @ shape_b + centroid[:, None]
    if np.linalg.matrix_rank(shape_b, tol=1e-9) < 2:
        raise tg.fail("vertices", "target shape is degenerate (all vertices on a line)")
    s_d = tg.num("scale", 1.0, lo=0.0, lo_open=True)
    theta_d = math.radians(tg.num("theta_deg", 0.0, lo=-180.0, hi=180.0))
    tg.check_unknown()

    gr = r.sub("gains")
    gains = _dataclass_from(gr, Gains, {k: {"lo": 0.0} for k in Gains.__dataclass_fields__})
    gr.check_unknown()

    cr = r.sub("cbf")
    cbf = _dataclass_from(cr, CBF, {
        "form": {"choices": ("sound", "paper")},
        "d_min_agent": {"lo": 0.0, "lo_open": True},
        "d_min_obstacle": {"lo": 0.0, "lo_open": True},
        "d_max": {"lo": 0.0, "lo_open": True},
        "virtual_agents": {"lo": 0},
        "eps": {"lo": 0.0, "lo_open": True},
        "eps_max": {"lo": 0.0, "lo_open": True},
        "margin": {"lo": 0.0},
        "brake_fraction": {"lo": 0.0, "lo_open": True, "hi": 1.0},
        "stop_time": {"lo": 0.0, "lo_open": True},
        "restore_rate": {"lo": 0.0, "lo_open": True},
        "restore_speed": {"lo": 0.0, "lo_open": True},
        "accel_error": {"lo": 0.0},
        "outage_horizon": {"lo": 0.0},
        "slack_weight": {"lo": 0.0, "lo_open": True},
        "max_obstacles": {"lo": 0},
    })
    cr.check_unknown()
    if cbf.d_min_agent >= cbf.d_max:
        raise ConfigError(source, "cbf.d_min_agent", f"expected < cbf.d_max ({cbf.d_max}), got {cbf.d_min_agent}")
    if cbf.d_min_agent <= d_r:
        raise ConfigError(source, "cbf.d_min_agent",
                          f"expected > robots.diameter ({d_r}) so robots cannot touch, got {cbf.d_min_agent}")

    obstacles = []
    obs_list = r.get("obstacles", [])
    if not isinstance(obs_list, list):
        raise r.fail("obstacles", "expected an array of tables [[obstacles]]")
    for k, o in enumerate(obs_list):
        if not isinstance(o, dict):
            raise ConfigError(source, f"obstacles[{k}]", "expected a table")
        orr = _Reader(source, o, f"obstacles[{k}].")
        radius = orr.num("radius", lo=0.0, lo_open=True)
        path_pts: tuple = ()
        if "path" in o:
            pts = orr.points("path", width=3)
            if np.any(np.diff(pts[:, 0]) <= 0):
                raise orr.fail("path", "expected waypoints [t, x, y] with strictly increasing t")
            path_pts = tuple(tuple(map(float, p)) for p in pts)
            center = (path_pts[0][1], path_pts[0][2])
            orr.get("center", None)
        else:
            center = orr.vec2("center")
        vel = orr.vec2("velocity", (0.0, 0.0))
        orr.check_unknown()
        obstacles.append(Obstacle(center=center, radius=radius, velocity=vel, path=path_pts))

    noise = r.sub("noise")
    act_noise = noise.num("actuation", 0.0, lo=0.0, hi=1.0)
    noise.check_unknown()

    sheet = _sheet(source, r.sub("sheet"))
    _check_footprint(source, start, sheet)
    se = r.sub("sensors")
    sensors = _dataclass_from(se, Sensors, {"detection_sigma": {"lo": 0.0}, "miss_rate": {"lo": 0.0, "hi": 1.0}})
    se.check_unknown()
    pl = r.sub("planner")
    planner = _dataclass_from(pl, Planner, {"clearance": {"lo": 0.0}, "replan_s": {"lo": 0.0, "lo_open": True}})
    pl.check_unknown()
    r.check_unknown()

    return Scenario(name=name, source=source, start=start, alpha=alpha, d_r=d_r, robot_mass=mass,
                    P_d=P_d, s_d=s_d, theta_d=theta_d, gains=gains, cbf=cbf,
                    obstacles=tuple(obstacles), dt=dt, t_max=t_max, noise=act_noise, seed=seed,
                    sheet=sheet, sensors=sensors, planner=planner)


def _check_footprint(source: str, start: np.ndarray, sheet: Sheet) -> None:
    """The grasp polygon (robots in order) and the outline are simple polygons; the robots
    hold the outline at points inside it or on it."""
    from common.object_model import (
        EDGE_TOL,
        boundary_distance,
        first_crossing,
        inside,
        polygon_area,
    )

    P = start.T
    cross = first_crossing(P)
    if cross is not None:
        i, j = cross
        n = len(P)
        raise ConfigError(source, "robots.start", (
            f"the robots in this order do not form a simple polygon: edge {i}-{(i + 1) % n} "
            f"meets edge {j}-{(j + 1) % n} (list them around the sheet)"))
    if abs(polygon_area(P)) < 1e-9:
        raise ConfigError(source, "robots.start", "the robots, in order, enclose no area (a polygon is needed)")
    F = sheet.outline_array
    if F is None:
        return
    cross = first_crossing(F)
    if cross is not None:
        i, j = cross
        raise ConfigError(source, "sheet.outline", (
            f"not a simple polygon: edge {i}-{(i + 1) % len(F)} meets edge {j}-{(j + 1) % len(F)}"))
    if abs(polygon_area(F)) < 1e-9:
        raise ConfigError(source, "sheet.outline", "the outline encloses no area")
    out = ~inside(F, P) & (boundary_distance(F, P) > EDGE_TOL)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise ConfigError(source, "sheet.outline", (
            f"robot {i} starts at ({P[i, 0]:g}, {P[i, 1]:g}), outside the outline: the robots "
            f"hold the sheet where they start, inside the outline or on it"))


def _sheet(source: str, sh: _Reader) -> Sheet:
    kwargs: dict[str, Any] = {}
    if "grid" in sh.table:
        g = sh.get("grid")
        if (not isinstance(g, list) or len(g) != 2
                or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 2 for x in g)):
            raise sh.fail("grid", f"expected [nx, ny] integers >= 2, got {g!r}")
        kwargs["grid"] = (g[0], g[1])
    if "outline" in sh.table:
        pts = sh.points("outline")
        if len(pts) < 3:
            raise sh.fail("outline", f"expected at least 3 [x, y] points (a polygon), got {len(pts)}")
        kwargs["outline"] = tuple((float(x), float(y)) for x, y in pts)
    bounds = {
        "taut_at": {"choices": ("d_max", "start")},
        "k_tension": {"lo": 0.0, "lo_open": True},
        "particle_mass": {"lo": 0.0, "lo_open": True},
        "particle_radius": {"lo": 0.0, "lo_open": True},
        "k_compression": {"lo": 0.0},
        "damping": {"lo": 0.0},
        "publish_every": {"lo": 1},
        "sag_stiffness": {"lo": 0.0},
        "sag_damping": {"lo": 0.0},
    }
    for name, f in Sheet.__dataclass_fields__.items():
        if name in ("grid", "outline") or name not in sh.table:
            continue
        d = f.default
        if isinstance(d, str):
            kwargs[name] = sh.choice(name, bounds[name]["choices"])
        else:
            kwargs[name] = sh.num(name, integer=isinstance(d, int), **bounds.get(name, {}))
    sh.check_unknown()
    return Sheet(**kwargs)

