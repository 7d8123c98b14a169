"""Random scenes for campaigns: a seeded generator of scenario TOML text.

Pure (numpy, no Zenoh, no clock). `scene(seed, k)` is scene k of campaign seed `seed`:
drawn from its own generator, `default_rng([seed, k])`, so scene k is the same whatever
the campaign's size, and a resumed or partial campaign sees the same scenes. The text
parses with `common.scenario.parse_scenario` and passes the start checks with margin; its
target is allowed by its bounds (`common.scene_check`). docs/campaign.md documents the
distribution; DISTRIBUTION below is that table, in code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.formation import rot, target_configuration
from common.metrics import polygon_distance
from common.scenario import Scenario, parse_scenario
from common.scene_check import start_problems, target_problems

# The distribution (docs/campaign.md has the same table, in words).
DISTRIBUTION = {
    "n_robots": (3, 8),  # uniform integer, both ends included
    "d_r": 0.35,  # robot diameter [m]
    "alpha": 5.0,  # acceleration limit [m/s^2]
    "d_min_agent": (0.85, 1.35),  # uniform [m] (the paper's two scenes use 1.35 and 0.85)
    "d_min_obstacle": 1.35,  # [m] (1 + d_r, as the paper)
    "d_max": (4.5, 6.5),  # uniform [m]
    "start_margin": 0.15,  # every start pair this far inside [d_min_agent, d_max] [m]
    "target_margin": 0.05,  # every target pair this far inside the bounds [m]
    "scale": (0.6, 1.5),  # s_d, uniform over the part of this range the bounds allow
    "theta_deg": (-180.0, 180.0),  # theta_d, uniform
    "distance": (8.0, 20.0),  # start centroid -> target centroid [m], uniform; direction uniform
    "obstacles": (0, 6),  # uniform integer count
    "on_path": 0.6,  # share of obstacles placed across the straight start -> target path
    "path_fraction": (0.25, 0.75),  # where along the path those sit (0 = start, 1 = target)
    "path_offset": (-1.5, 1.5),  # their offset across the path [m]
    "off_path_pad": 4.0,  # the others: uniform in the start/target box grown by this [m]
    "radius": (0.3, 0.8),  # obstacle radius [m]
    "moving": 0.4,  # share of obstacles that move
    "speed": (0.2, 1.0),  # their speed [m/s], direction uniform
    "clearance": 0.5,  # obstacle centre at least D + this from the start polygon (t = 0) and
    # from the target polygon (the whole run, t_max) [m], D = max(d_min_obstacle, r + d_r/2)
    "noise": (0.0, 0.05),  # actuation noise, fraction of alpha, uniform
    "dt": (0.01, 0.03),  # one of the two, equally likely
    "t_max": 60.0,  # [s]
    "detour": True,  # [planner] detour: the nominal steers around obstacles (controller/detour.py)
}

MAX_TRIES = 200  # rejection-sampling draws for one polygon / one obstacle


@dataclass(frozen=True)
class Scene:
    """One generated scene: its index, its TOML text and the facts a campaign bins by."""

    index: int
    name: str
    text: str
    n_robots: int
    n_obstacles: int
    n_moving: int
    dt: float
    noise: float
    distance: float

    def scenario(self) -> Scenario:
        return parse_scenario(toml_loads(self.text), f"<{self.name}>", self.name)


def toml_loads(text: str) -> dict:
    import tomllib

    return tomllib.loads(text)


def _polygon(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray | None:
    """A star-shaped polygon (2xN, counter-clockwise, centred) whose every vertex pair is in
    [lo, hi]: sorted random angles, radii around the size that fits; None if no draw fits."""
    # a regular N-gon of circumradius R has smallest pair 2 R sin(pi/N), largest <= 2 R
    r_lo, r_hi = lo / (2 * math.sin(math.pi / n)), hi / 2
    if r_lo > r_hi:
        return None
    for _ in range(MAX_TRIES):
        R = rng.uniform(r_lo, r_hi)
        gaps = rng.uniform(0.6, 1.4, n)
        ang = np.cumsum(gaps / gaps.sum() * 2 * math.pi) + rng.uniform(0, 2 * math.pi)
        rad = R * rng.uniform(0.8, 1.0, n)
        P = np.vstack((rad * np.cos(ang), rad * np.sin(ang)))
        P -= P.mean(axis=1, keepdims=True)
        I, J = np.triu_indices(n, 1)
        d = np.hypot(*(P[:, I] - P[:, J]))
        if d.min() >= lo and d.max() <= hi:
            return P
    return None


def _obstacle(rng: np.random.Generator, start: np.ndarray, target: np.ndarray, D_min: float,
              d_r: float, t_max: float) -> dict | None:
    """One obstacle as a scenario table, clear of the start (at t = 0) and of the target (over
    its whole motion), or None if no draw is."""
    g0, g1 = start.mean(axis=1), target.mean(axis=1)
    path = g1 - g0
    across = np.array([-path[1], path[0]]) / np.linalg.norm(path)
    lo = np.minimum(g0, g1) - DISTRIBUTION["off_path_pad"]
    hi = np.maximum(g0, g1) + DISTRIBUTION["off_path_pad"]
    for _ in range(MAX_TRIES):
        r = rng.uniform(*DISTRIBUTION["radius"])
        if rng.random() < DISTRIBUTION["on_path"]:
            c = g0 + rng.uniform(*DISTRIBUTION["path_fraction"]) * path + rng.uniform(*DISTRIBUTION["path_offset"]) * across
        else:
            c = rng.uniform(lo, hi)
        need = max(D_min, r + d_r / 2) + DISTRIBUTION["clearance"]
        if polygon_distance(start, c) < need:
            continue
        if rng.random() < DISTRIBUTION["moving"]:
            # constant velocity for the whole run (the sound rows' model of an obstacle: one
            # that stops or turns at will is a different scene, docs/campaign.md)
            speed, heading = rng.uniform(*DISTRIBUTION["speed"]), rng.uniform(0, 2 * math.pi)
            v = speed * np.array([math.cos(heading), math.sin(heading)])
            samples = [c + v * t for t in np.linspace(0, t_max, 241)]
            if min(polygon_distance(target, q) for q in samples) < need:
                continue
            return {"center": _r(c), "radius": _r1(r), "velocity": _r(v)}
        if polygon_distance(target, c) < need:
            continue
        return {"center": _r(c), "radius": _r1(r)}
    return None


def _r1(x: float) -> float:
    return round(float(x), 4)


def _r(v: np.ndarray) -> list[float]:
    return [_r1(x) for x in v]


def scene_data(seed: int, k: int) -> dict:
    """Scene k of campaign `seed` as scenario TOML data (a dict)."""
    D = DISTRIBUTION
    rng = np.random.default_rng([seed, k])
    n = int(rng.integers(D["n_robots"][0], D["n_robots"][1] + 1))  # drawn once: N stays uniform
    for _ in range(MAX_TRIES):
        d_min = _r1(rng.uniform(*D["d_min_agent"]))
        d_max = _r1(rng.uniform(*D["d_max"]))
        start = _polygon(rng, n, d_min + D["start_margin"], d_max - D["start_margin"])
        shape = _polygon(rng, n, 0.1, 4 * d_max)  # any polygon: the scale makes it fit
        if start is None or shape is None:
            continue
        I, J = np.triu_indices(n, 1)
        d = np.hypot(*(shape[:, I] - shape[:, J]))
        s_lo = max(D["scale"][0], (d_min + D["target_margin"]) / d.min())
        s_hi = min(D["scale"][1], (d_max - D["target_margin"]) / d.max())
        if s_lo > s_hi:
            continue
        # the start polygon keeps the robots in order; rotate it so robot 0 is anywhere
        start = rot(rng.uniform(0, 2 * math.pi)) @ start
        s_d = _r1(rng.uniform(s_lo, s_hi))
        theta = _r1(rng.uniform(*D["theta_deg"]))
        dist = rng.uniform(*D["distance"])
        heading = rng.uniform(0, 2 * math.pi)
        g_d = dist * np.array([math.cos(heading), math.sin(heading)])
        P_d = shape + g_d[:, None]
        target = target_configuration(P_d, s_d, math.radians(theta))
        obstacles = []
        for _ in range(int(rng.integers(D["obstacles"][0], D["obstacles"][1] + 1))):
            o = _obstacle(rng, start, target, D["d_min_obstacle"], D["d_r"], D["t_max"])
            if o is not None:
                obstacles.append(o)
        dt = float(rng.choice(D["dt"]))
        return {
            "name": f"campaign-{seed}-{k:04d}",
            "dt": dt,
            "t_max": D["t_max"],
            "seed": int(rng.integers(0, 2**31 - 1)),
            "robots": {"start": [_r(p) for p in start.T], "alpha": D["alpha"], "diameter": D["d_r"]},
            "target": {"vertices": [_r(p) for p in shape.T], "centroid": _r(g_d), "scale": s_d,
                       "theta_deg": theta},
            "cbf": {"form": "sound", "d_min_agent": d_min, "d_min_obstacle": D["d_min_obstacle"],
                    "d_max": d_max},
            "obstacles": obstacles,
            "noise": {"actuation": _r1(rng.uniform(*D["noise"]))},
            "planner": {"detour": D["detour"]},
        }
    raise RuntimeError(f"scene {k} of seed {seed}: no draw in {MAX_TRIES} fits the bounds")


def scene(seed: int, k: int) -> Scene:
    """Scene k of campaign `seed`, checked: it parses, its start passes the start checks, its
    target is allowed. A generator bug is an AssertionError naming the scene."""
    data = scene_data(seed, k)
    text = toml_dumps(data, header=f"flexform campaign scene {k} of seed {seed} "
                                    f"(common/scene_gen.py; docs/campaign.md)")
    sc = parse_scenario(toml_loads(text), f"<{data['name']}>", data["name"])
    problems = start_problems(sc) + target_problems(sc)
    assert not problems, f"{data['name']}: generated scene fails its checks: {problems[0]}"
    obstacles = data["obstacles"]
    return Scene(index=k, name=data["name"], text=text, n_robots=sc.n, n_obstacles=len(obstacles),
                 n_moving=sum(1 for o in obstacles if "velocity" in o), dt=sc.dt, noise=sc.noise,
                 distance=_r1(np.linalg.norm(sc.g_d - sc.start.mean(axis=1))))


# ---------------------------------------------------------------- a small TOML writer


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"not a finite number: {v!r}")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def toml_dumps(data: dict, header: str = "") -> str:
    """TOML text for a scenario-shaped dict: scalars and arrays, tables of them, and arrays
    of such tables ([[obstacles]]). Enough for scenario files; not a general writer."""
    lines = [f"# {header}"] if header else []
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict) and not _table_list(v)}
    lines += [f"{k} = {_value(v)}" for k, v in scalars.items()]
    for key, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{key}]"] + [f"{k} = {_value(x)}" for k, x in v.items()]
        elif _table_list(v):
            for t in v:
                lines += ["", f"[[{key}]]"] + [f"{k} = {_value(x)}" for k, x in t.items()]
    return "\n".join(lines) + "\n"


def _table_list(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)
