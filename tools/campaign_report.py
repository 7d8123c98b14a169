"""A campaign's report: DIR/report.md and DIR/success.png from its result records.

Pure bookkeeping over records (tools/campaign_core.record); matplotlib for the figure.
Success = reached with 0 violations and 0 contacts; rates with a 95 % Wilson interval.
"""

from __future__ import annotations

import math
import statistics
from collections import Counter
from pathlib import Path

from tools.campaign_core import CLASSES, FORMS, replay_command

Z95 = 1.959964


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a proportion k/n (0, 1 for n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    return (0.0 if k == 0 else lo), (1.0 if k == n else hi)


def _pct(k: int, n: int) -> str:
    return "-" if n == 0 else f"{100 * k / n:.1f} %"


def _ci(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    return "-" if n == 0 else f"{100 * k / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


def _forms(recs: list[dict]) -> list[str]:
    return [f for f in FORMS if any(r["form"] == f for r in recs)]


def form_table(recs: list[dict]) -> list[str]:
    """Per form: success with its interval, collisions, broken bounds, infeasible ticks,
    fallbacks, reach, and t_reached against the no-CBF run of the same scene."""
    none_t = {r["scene"]: r["t_reached"] for r in recs if r["form"] == "none" and r.get("reached")}
    lines = ["| form | runs | success (95 % CI) | reached | any contact | any violation | "
             "any infeasible tick | any fallback | t_reached / no-CBF (median, n) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for f in _forms(recs):
        rs = [r for r in recs if r["form"] == f]
        ok = [r for r in rs if r.get("class") != "error"]
        n = len(rs)

        def count(pred, ok=ok) -> int:
            return sum(1 for r in ok if pred(r))

        ratios = [r["t_reached"] / none_t[r["scene"]] for r in ok
                  if r.get("reached") and none_t.get(r["scene"])]
        ratio = f"{statistics.median(ratios):.2f} ({len(ratios)})" if ratios else "-"
        lines.append(f"| {f} | {n} | {_ci(count(lambda r: r['success']), n)} | "
                     f"{_pct(count(lambda r: r['reached']), n)} | "
                     f"{_pct(count(lambda r: any(r['contacts'].values())), n)} | "
                     f"{_pct(count(lambda r: any(r['violations'].values())), n)} | "
                     f"{_pct(count(lambda r: r['infeasible'] > 0), n)} | "
                     f"{_pct(count(lambda r: r['fallbacks'] > 0), n)} | {ratio} |")
    return lines


def binned(recs: list[dict], key: str, label: str) -> list[str]:
    """Success rate per form, binned by a scene fact (N, obstacle count)."""
    forms = _forms(recs)
    values = sorted({r[key] for r in recs})
    lines = [f"| {label} | scenes | " + " | ".join(forms) + " |", "|---" * (len(forms) + 2) + "|"]
    for v in values:
        cells = []
        for f in forms:
            rs = [r for r in recs if r["form"] == f and r[key] == v]
            cells.append(_pct(sum(r["success"] for r in rs), len(rs)))
        n = len({r["scene"] for r in recs if r[key] == v})
        lines.append(f"| {v} | {n} | " + " | ".join(cells) + " |")
    return lines


def class_table(recs: list[dict]) -> list[str]:
    forms = _forms(recs)
    lines = ["| class | " + " | ".join(forms) + " |", "|---" * (len(forms) + 1) + "|"]
    counts = {f: Counter(r["class"] for r in recs if r["form"] == f) for f in forms}
    for c in CLASSES:
        if any(counts[f][c] for f in forms):
            lines.append(f"| {c} | " + " | ".join(str(counts[f][c]) for f in forms) + " |")
    return lines


def failure_lines(recs: list[dict], form: str = "sound") -> list[str]:
    """Every failing run of a form: scene, class, what broke, the replay command."""
    bad = sorted((r for r in recs if r["form"] == form and not r["success"]), key=lambda r: r["scene"])
    if not bad:
        return [f"No `{form}` run failed."]
    lines = ["| scene | N | obstacles (moving) | dt | class | detail | replay |", "|---|---|---|---|---|---|---|"]
    for r in bad:
        lines.append(f"| {r['scene']} | {r['n_robots']} | {r['n_obstacles']} ({r['n_moving']}) | {r['dt']} | "
                     f"{r['class']} | {detail(r)} | `{replay_command(r)}` |")
    return lines


def detail(r: dict) -> str:
    if r["class"] == "error":
        return r.get("error", "")
    parts = [f"{k} {v} ticks" for k, v in r["violations"].items() if v]
    parts += [f"contact {k} {v} ticks" for k, v in r["contacts"].items() if v]
    md = r["min_dist"]
    if r["class"] in ("collision", "bound broken"):
        parts.append("min " + ", ".join(f"{k} {v:.3f}" for k, v in md.items() if v is not None))
        if r.get("max_pair_dist") is not None:
            parts.append(f"max pair {r['max_pair_dist']:.3f}")
    if r["infeasible"]:
        parts.append(f"{r['infeasible']} infeasible ticks")
    return "; ".join(parts) or ("not reached by t_max" if not r["reached"] else "")


def stack_lines(recs: list[dict]) -> list[str]:
    """The scenes run through the stack, beside their sim runs."""
    stack = [r for r in recs if r["through"] == "stack"]
    if not stack:
        return []
    sim = {(r["scene"], r["form"]): r for r in recs if r["through"] == "sim"}
    lines = ["", "## Through the stack", "",
             "| scene | form | stack class | sim class | stack t_reached | sim t_reached | stack min agent-agent | sim min agent-agent |",
             "|---|---|---|---|---|---|---|---|"]
    for r in sorted(stack, key=lambda r: (r["scene"], r["form"])):
        s = sim.get((r["scene"], r["form"]), {})

        def g(x, k):
            v = x.get(k)
            return "-" if v is None else (f"{v:.2f}" if isinstance(v, float) else str(v))

        lines.append(f"| {r['scene']} | {r['form']} | {r['class']} | {s.get('class', '-')} | {g(r, 't_reached')} | "
                     f"{g(s, 't_reached')} | {g(r.get('min_dist') or {}, 'agent_agent')} | "
                     f"{g(s.get('min_dist') or {}, 'agent_agent')} |")
    for through in ("stack", "sim"):
        rs = [x for x in (stack if through == "stack" else [sim[(r["scene"], r["form"])] for r in stack
                                                            if (r["scene"], r["form"]) in sim])]
        n = len(rs)
        lines.append(f"\n{through}: {n} runs, success {_ci(sum(x['success'] for x in rs), n)}, "
                     f"contacts in {_pct(sum(any(x['contacts'].values()) for x in rs if 'contacts' in x), n)}, "
                     f"violations in {_pct(sum(any(x['violations'].values()) for x in rs if 'violations' in x), n)}")
    return lines


def report_text(recs: list[dict], wall_s: float | None = None, runs_now: int | None = None) -> str:
    sim = [r for r in recs if r["through"] == "sim"]
    scenes = len({r["scene"] for r in sim})
    head = f"# Campaign: {scenes} scenes, {len(sim)} sim runs"
    lines = [head, "", "Success: reached (held 1 s) with 0 violations and 0 contacts. "
             "Classes and the distribution: docs/campaign.md.", "", "## Per form", ""]
    lines += form_table(sim)
    lines += ["", "## Classes", ""] + class_table(sim)
    lines += ["", "## Success by N", ""] + binned(sim, "n_robots", "N")
    lines += ["", "## Success by obstacle count", ""] + binned(sim, "n_obstacles", "obstacles")
    lines += ["", "## Success by moving obstacle count", ""] + binned(sim, "n_moving", "moving")
    lines += ["", "## Failures of the sound form", ""] + failure_lines(sim)
    lines += stack_lines(recs)
    walls = [r["wall_s"] for r in sim if r.get("wall_s") is not None]
    if walls:
        lines += ["", f"Run wall time: {sum(walls):.0f} s in all, median {statistics.median(walls):.2f} s per run"
                      + (f"; the last invocation ran {runs_now} runs in {wall_s:.0f} s "
                         f"({runs_now / wall_s * 60:.0f} runs/min)" if wall_s and runs_now else "") + "."]
    return "\n".join(lines) + "\n"


def success_figure(recs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tools.palette import FORMS as FORM_RGB
    from tools.palette import mpl

    def colour(f: str):
        return mpl(FORM_RGB.get(f, (127, 127, 127)))

    sim = [r for r in recs if r["through"] == "sim"]
    forms = _forms(sim)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    ax = axes[0]
    for x, f in enumerate(forms):
        rs = [r for r in sim if r["form"] == f]
        k, n = sum(r["success"] for r in rs), len(rs)
        lo, hi = wilson(k, n)
        ax.bar(x, 100 * k / max(n, 1), color=colour(f))
        ax.errorbar(x, 100 * k / max(n, 1), yerr=[[100 * (k / max(n, 1) - lo)], [100 * (hi - k / max(n, 1))]],
                    color="black", capsize=5)
    ax.set_xticks(range(len(forms)), forms)
    ax.set_ylim(0, 100)
    ax.set_ylabel("success [% of scenes], 95 % CI")
    ax.set_title("reached, 0 violations, 0 contacts")
    for ax, key, label in ((axes[1], "n_robots", "N (robots)"), (axes[2], "n_obstacles", "obstacles")):
        values = sorted({r[key] for r in sim})
        for f in forms:
            ys = []
            for v in values:
                rs = [r for r in sim if r["form"] == f and r[key] == v]
                ys.append(100 * sum(r["success"] for r in rs) / max(len(rs), 1))
            ax.plot(values, ys, marker="o", color=colour(f), label=f)
        ax.set_xlabel(label)
        ax.set_ylim(0, 102)
        ax.set_ylabel("success [%]")
        ax.grid(alpha=0.3)
    axes[1].legend()
    fig.suptitle(f"flexform campaign: {len({r['scene'] for r in sim})} random scenes")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(out: Path, recs: list[dict], wall_s: float | None = None, runs_now: int | None = None) -> str:
    text = report_text(recs, wall_s, runs_now)
    (out / "report.md").write_text(text)
    success_figure(recs, out / "success.png")
    return text
