"""One campaign run, pure: a scene's TOML text and a CBF form in, one result record out.

This is what a Dask task runs (tools/campaign.py), so it needs nothing but its
arguments: no files, no Zenoh, no clock but the run's own wall time. The record is
the same bit for bit on any worker (the run is seeded by its scene), except `wall_s`.
"""

from __future__ import annotations

import tomllib

import numpy as np

from common.scenario import parse_scenario

FORMS = ("sound", "paper", "none")  # "none": no CBF rows (the clipped nominal, --no-cbf)
HOLD_S = 1.0  # a run ends once its target is reached and held this long, as a stack run does
# "stuck": not reached, obstacle rows active on most of the last STUCK_WINDOW_S, and gamma or
# |e_g| did not get below STUCK_PROGRESS x its best value before that window
STUCK_WINDOW_S = 10.0
STUCK_PROGRESS = 0.98
STUCK_ACTIVE_SHARE = 0.5
CLASSES = ("ok", "collision", "bound broken", "unreachable", "stuck", "timeout", "error")
WALL_FIELDS = ("wall_s",)  # the only fields that differ between two runs of one task


def classify(summary: dict, traj: dict[str, np.ndarray] | None) -> str:
    """A run's class, worst first: a contact is a collision, a violation a bound broken
    (reached or not); then why an otherwise safe run did not reach: an unreachable target, a
    stall against obstacles (traj needed; without it, a timeout), or the clock."""
    if any(summary["contacts"].values()):
        return "collision"
    if any(summary["violations"].values()):
        return "bound broken"
    if summary["reached"]:
        return "ok"
    if not summary.get("target_feasible", True):
        return "unreachable"
    if traj is not None and stuck(traj):
        return "stuck"
    return "timeout"


def stuck(traj: dict[str, np.ndarray]) -> bool:
    """gamma or |e_g| stopped decreasing over the last STUCK_WINDOW_S while obstacle rows
    were active on most of its ticks."""
    t = traj["t"]
    late = t >= t[-1] - STUCK_WINDOW_S
    if late.all() or not late.any():
        return False
    if np.mean(traj["obstacle_active"][late]) < STUCK_ACTIVE_SHARE:
        return False
    e_g = np.hypot(traj["e_g"][:, 0], traj["e_g"][:, 1])
    for series in (traj["gamma"], e_g):
        if np.min(series[late]) >= STUCK_PROGRESS * np.min(series[~late]):
            return True
    return False


def scene_path(index: int) -> str:
    return f"scenes/{index:04d}.toml"


def run_task(meta: dict, text: str, form: str, backend: str) -> dict:
    """Run one (scene, form) in `flexform sim`'s setting, ended as a stack run ends (the target
    held HOLD_S, or t_max); the record of docs/campaign.md."""
    from tools.sim import run_sim

    if form not in FORMS:
        raise ValueError(f"unknown form {form!r}; expected one of {', '.join(FORMS)}")
    sc = parse_scenario(tomllib.loads(text), scene_path(meta["scene"]), meta["name"])
    cbf = form != "none"
    res = run_sim(sc, backend=backend, form=form if cbf else None, cbf=cbf, hold_s=HOLD_S)
    return record(meta, form, "sim", res.summary, classify(res.summary, res.trajectory))


def record(meta: dict, form: str, through: str, s: dict, cls: str) -> dict:
    """The result record of one run from its summary.json (sim or stack)."""
    ctl = s["controller"]
    return {
        **meta,
        "form": form,
        "through": through,
        "class": cls,
        "success": cls == "ok",
        "reached": bool(s["reached"]),
        "t_reached": s["t_reached"],
        "end_t": s.get("end_t", s.get("t_end")),
        "violations": s["violations"],
        "contacts": s["contacts"],
        "min_dist": s["min_dist"],
        "max_pair_dist": s["max_pair_dist"],
        "infeasible": ctl.get("infeasible", 0),
        "fallbacks": ctl.get("fallbacks", 0),
        "brakes": ctl.get("brakes", 0),
        "ticks": ctl.get("ticks"),
        "backend": s.get("backend"),
        "wall_s": s.get("wall_s", (s.get("stack") or {}).get("wall_s")),
    }


def without_wall(rec: dict) -> dict:
    """A record without the fields that measure wall time (to compare two campaigns)."""
    return {k: v for k, v in rec.items() if k not in WALL_FIELDS}


def replay_command(rec: dict, out: str = "DIR") -> str:
    """The command that replays a record's run."""
    if rec["through"] == "stack":
        return f"flexform up {out}/{scene_path(rec['scene'])}"
    form = "--no-cbf" if rec["form"] == "none" else f"--form {rec['form']}"
    return f"flexform sim {out}/{scene_path(rec['scene'])} {form} --backend {rec['backend']} --hold {HOLD_S:g}"
