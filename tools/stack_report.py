"""The short table `flexform up` prints from a run's summary.json."""

from __future__ import annotations

from common.verdict import why_not_reached


def uncontrolled_line(intervals: list[dict]) -> str:
    """The intervals on one line, `robot 2 10.31-12.05 s (no_driver, min dist 1.020 m); ...`,
    or `none`."""
    def one(iv: dict) -> str:
        m = iv.get("min_dist")
        dist = "-" if m is None else f"{m:.3f} m"
        return f"robot {iv['robot']} {iv['from']:.2f}-{iv['to']:.2f} s ({iv['why']}, min dist {dist})"

    return "; ".join(one(iv) for iv in intervals) if intervals else "none"


def recording_line(rec: dict | None) -> str:
    """`complete: 70834 messages, lag p99 13 ms (max 30)`, or what is missing / unchecked."""
    if rec is None:
        return "off (--no-record)"
    lag = rec.get("arrival_lag_ms") or {}
    tail = f", lag p99 {lag['p99']:g} ms (max {lag['max']:g})" if lag.get("p99") is not None else ""
    if rec["complete"]:
        return f"complete: {rec['recorded']} messages{tail}"
    parts = []
    if rec["missing"]:
        lost = sum(rec["missing"].values())
        parts.append(f"LOST {lost} of {rec['published']}: " + ", ".join(
            f"{k.split('/', 2)[-1]} {n}" for k, n in list(rec["missing"].items())[:4])
            + (" ..." if len(rec["missing"]) > 4 else ""))
    if rec["unchecked"]:
        parts.append(f"{len(rec['unchecked'])} keys unchecked (no count from {', '.join(rec['no_ledger']) or 'their publisher'})")
    if rec.get("surplus"):
        parts.append(f"surplus on {len(rec['surplus'])} keys")
    return "INCOMPLETE: " + "; ".join(parts) + tail


def summary_table(s: dict) -> str:
    def f(x, p=3):
        return "-" if x is None else f"{x:.{p}f}"

    md, st, ctl = s["min_dist"], s["stack"], s["controller"]
    fin = s.get("final") or {}
    rows = [
        ("run", f"{s['scenario']}  mode={s['mode']}  form={s['form']}  backend={s['backend']}  seed={s['seed']}"),
        ("reached", f"{s['reached']}  t_reached={f(s['t_reached'], 2)} s  t_end={f(s['t_end'], 2)} s"
                    + why_not_reached(s)
                    + ("  INTERRUPTED" if s.get("interrupted") else "")
                    + (f"  FAILED: {s['failed_service']}" if s.get("failed_service") else "")),
        ("final", f"gamma={fin.get('gamma', float('nan')):.2e}  |e_g|={fin.get('e_g', float('nan')):.3f} m"),
        ("min dist [m]", f"agent-agent {f(md['agent_agent'])}  agent-obst {f(md['agent_obstacle'])}  "
                         f"virtual-obst {f(md['virtual_obstacle'])}  polygon-obst {f(md['polygon_obstacle'])}"),
        ("violations", "  ".join(f"{k}={n}" for k, n in s["violations"].items())),
        ("contacts", "  ".join(f"{k}={n}" for k, n in s["contacts"].items()) + f"  max_strain={s['max_strain']:.3f}"),
        *([("uncontrolled", uncontrolled_line(s["uncontrolled"]))] if "uncontrolled" in s else []),
        ("controller", f"ticks={ctl['ticks']}  tick p50={f(ctl['tick_ms']['p50'])} ms  "
                       f"infeasible={ctl['infeasible']}  fallbacks={ctl['fallbacks']}"),
        *([("recording", recording_line(s["recording"]))] if "recording" in s else []),
        ("stack", f"wall={st['wall_s']:.1f} s  realtime_factor={f(st['realtime_factor'], 2)}  "
                  f"restarts={st['restarts']}  rejected={st['rejected']}  "
                  f"state->cmd p50={f(st['state_to_cmd_ms']['p50'])} ms p99={f(st['state_to_cmd_ms']['p99'])} ms"),
    ]
    sched = {}  # "rr:10": [world, driver-0, ...]; one line, so a refused priority is seen
    for name, svc in st.get("services", {}).items():
        sched.setdefault(svc.get("sched") or "unknown", []).append(name)
    if sched:
        line = "  ".join(f"{k}: {', '.join(v)}" for k, v in sched.items())
        if "cpu_latency" in st:
            line += f"  cpu_latency: {st['cpu_latency']}"
        rows.append(("scheduling", line))
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)
