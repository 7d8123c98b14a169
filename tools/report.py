"""`flexform report RUN_DIR|REC.mcap`: figures and metrics from a recording alone.

Reads the recording (a run folder's segments in order, or one .mcap), the
scenario and stack text from its "flexform" metadata record, and recomputes the
summary.json safety/convergence fields with the supervisor's own bookkeeping
(``deploy.run_summary.Books`` over world/truth, controller/status, world/events),
fed in tick order so the result does not depend on receive interleaving: a
replayed run gives the same metrics.json as the original. Writes metrics.json,
recording.json (segments, seq gaps, truncation) and the PNG figures of
``tools.report_figures``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from common.messages import ControllerStatus, Event, Message, MessageError, Sheet, Target, Truth
from common.scenario import Scenario, load_scenario, parse_scenario
from common.toml_fields import ConfigError
from common.topics import SUPERVISOR

EXIT_OK, EXIT_DISAGREE, EXIT_BAD_INPUT = 0, 1, 2
WANTED = (Truth, ControllerStatus, Event, Sheet, Target)
RANK = {Truth: 0, ControllerStatus: 1, Event: 2, Sheet: 3, Target: 4}  # order within a tick


@dataclass
class RunData:
    source: str
    meta: dict[str, str]
    scenario: Scenario
    hold_s: float
    seq: list[dict] = field(default_factory=list)  # the recorder's accounting, per finished segment
    segments: list[str] = field(default_factory=list)
    truncated: list[str] = field(default_factory=list)
    messages: int = 0
    rejected: int = 0
    truth: list[Truth] = field(default_factory=list)
    status: list[ControllerStatus] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    sheets: list[Sheet] = field(default_factory=list)
    targets: list[Target] = field(default_factory=list)


def _scenario(meta: dict[str, str], override: str | None) -> Scenario:
    if override:
        return load_scenario(override)
    text = meta.get("scenario_toml", "")
    if not text:
        raise ConfigError("recording", "metadata.scenario_toml", "missing: pass --scenario")
    src = meta.get("scenario_path") or "recording:scenario_toml"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(src, "(recorded text)", f"not valid TOML: {e}") from None
    sc = parse_scenario(data, src, default_name=Path(src).stem)
    if meta.get("seed", "").isdigit():
        sc = sc.replace(seed=int(meta["seed"]))
    return sc


def _hold(meta: dict[str, str]) -> float:
    try:
        return float(tomllib.loads(meta.get("stack_toml", "")).get("hold_reached_s", 1.0))
    except (tomllib.TOMLDecodeError, TypeError, ValueError):
        return 1.0


def load_run(path: str | Path, scenario: str | None = None) -> RunData:
    from services.recorder.core import ReadStats, decode_recorded, read_messages, read_metadata

    metas = read_metadata(path)
    run_meta = next((d for _, name, d in metas if name == "flexform"), {})
    run = RunData(str(path), run_meta, _scenario(run_meta, scenario), _hold(run_meta))
    run.seq = [json.loads(d["seq"]) for _, name, d in metas if name == "flexform.seq" and "seq" in d]
    stats = ReadStats([], [])
    got: list[tuple[int, int, int, Message]] = []
    names = {cls.__name__ for cls in WANTED}
    for r in read_messages(path, stats=stats):
        if r.schema_name not in names:
            continue
        try:
            m = decode_recorded(r)
        except MessageError:
            run.rejected += 1
            continue
        got.append((m.tick, RANK[type(m)], m.seq, m))
    got.sort(key=lambda x: x[:3])  # tick order: independent of how the streams interleaved
    run.segments, run.truncated, run.messages = stats.segments, stats.truncated, stats.messages
    lists = {Truth: run.truth, ControllerStatus: run.status, Event: run.events, Sheet: run.sheets,
             Target: run.targets}
    for *_, m in got:
        lists[type(m)].append(m)
    return run


def run_metrics(run: RunData) -> dict:
    """The summary.json safety/convergence fields, from the recorded messages alone."""
    from deploy.run_summary import Books

    # the run ends where the world said it did; a recording from before the world ended runs
    # (no "end" event) is judged by the books' own hold rule and t_max, as it was then
    book = Books(run.scenario, run.hold_s, world_ends=any(e.kind == "end" for e in run.events))
    for m in sorted([*run.truth, *run.status, *run.events], key=lambda m: (m.tick, RANK[type(m)], m.seq)):
        book.take(m)  # Books takes each truth tick once and ignores what comes after the end tick
    return {
        "scenario": run.scenario.name,
        "mode": run.meta.get("mode"),
        "seed": run.scenario.seed,
        **book.outcome(),
    }


def clip_to_end(run: RunData, end_tick: int) -> None:
    """Drop what a recording holds after the run's end (older recordings: the stack ticked on
    while it was stopped), so every figure covers the run and only the run."""
    for name in ("truth", "status", "events", "sheets"):
        setattr(run, name, [m for m in getattr(run, name) if m.tick <= end_tick])


def _normal(v):
    """A value as summary.json holds it (tuples are lists, keys are strings)."""
    return json.loads(json.dumps(v))


def disagreements(summary: dict, metrics: dict, fields: list[str]) -> list[str]:
    """Each field on which summary.json and the recording's metrics differ, as a line."""
    out = []
    for k in fields:
        a, b = _normal(summary.get(k)), _normal(metrics.get(k))
        if isinstance(a, dict) and isinstance(b, dict):  # what the recording cannot know (a
            a = {kk: v for kk, v in a.items() if kk in b}  # node's own counters) is not compared
        if a != b:
            out.append(f"{k}: summary.json {json.dumps(a)[:300]} / recording {json.dumps(b)[:300]}")
    return out


def recording_account(run_dir: Path) -> dict | None:
    """The run folder's account recomputed (ledgers against the segments); None without ledgers."""
    from services.recorder.ledger import account_run, read_ledgers

    ledgers = read_ledgers(run_dir)
    if not ledgers:
        return None
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        services = summary["stack"]["services"]
        processes = [(name, pid) for name, v in services.items() for pid in v.get("pids", [])]
        processes += [(d["service"], d["pid"]) for d in ledgers if d["service"] == SUPERVISOR]
    except (OSError, ValueError, KeyError, TypeError):
        processes = [(d["service"], d["pid"]) for d in ledgers]
    return account_run(run_dir, processes)


ACCOUNT_FIELDS = ("complete", "published", "recorded", "missing", "surplus", "unchecked", "no_ledger")


def check_agreement(src: Path, metrics: dict) -> tuple[list[str], int] | None:
    """(disagreements, fields compared) with the run folder's summary.json; None if it has none."""
    try:
        summary = json.loads((src / "summary.json").read_text()) if src.is_dir() else None
    except (OSError, ValueError):
        summary = None
    if summary is None:
        return None
    fields = [k for k in metrics if k in summary and k not in ("mode",)]
    lines = disagreements(summary, metrics, fields)
    acc = recording_account(src)
    if acc is not None and summary.get("recording"):
        got = {k: acc[k] for k in ACCOUNT_FIELDS}
        want = {k: summary["recording"].get(k) for k in ACCOUNT_FIELDS}
        lines += [f"recording.{line}" for line in disagreements(want, got, list(ACCOUNT_FIELDS))]
        fields += [f"recording.{k}" for k in ACCOUNT_FIELDS]
    return lines, len(fields)


def recording_info(run: RunData) -> dict:
    return {"source": run.source, "segments": run.segments, "truncated": run.truncated,
            "messages": run.messages, "rejected": run.rejected, "seq": run.seq,
            "git_commit": run.meta.get("git_commit"), "versions": json.loads(run.meta.get("versions", "{}"))}


def default_out(path: Path) -> Path:
    return path / "report" if path.is_dir() else path.with_name(f"{path.stem}-report")


def cmd_report(args: argparse.Namespace) -> int:
    src = Path(args.recording)
    try:
        run = load_run(src, args.scenario)
    except FileNotFoundError as e:
        sys.stderr.write(f"flexform report: error: {e}\n")
        return EXIT_BAD_INPUT
    if not run.truth:
        sys.stderr.write(f"flexform report: error: no world/truth messages in {src}\n")
        return EXIT_BAD_INPUT
    out = Path(args.out) if args.out else default_out(src)
    out.mkdir(parents=True, exist_ok=True)
    metrics = run_metrics(run)
    clip_to_end(run, metrics["end_tick"])
    agreement = check_agreement(src, metrics)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    (out / "recording.json").write_text(json.dumps(recording_info(run), indent=2) + "\n")
    written = [out / "metrics.json", out / "recording.json"]
    if agreement is not None:
        (out / "agreement.json").write_text(json.dumps({"fields": agreement[1], "disagree": agreement[0]},
                                                       indent=2) + "\n")
        written.append(out / "agreement.json")
    if not args.no_figures:
        from tools.report_figures import write_figures

        written += write_figures(run, metrics, out)
    md = metrics["min_dist"]
    print(f"report {run.scenario.name}: reached={metrics['reached']} t_reached={metrics['t_reached']} "
          f"t_end={metrics['t_end']} min agent-agent={md['agent_agent']} agent-obst={md['agent_obstacle']} "
          f"violations={sum(metrics['violations'].values())} contacts={sum(metrics['contacts'].values())}")
    if run.truncated:
        print(f"note: {len(run.truncated)} segment(s) cut short (crash): read up to their last flushed chunk")
    for f in written:
        print(f"wrote {f}")
    if agreement is None:
        print("summary.json: none beside the recording, nothing to compare")
        return EXIT_OK
    lines, n = agreement
    if not lines:
        print(f"summary.json: agrees on all {n} fields")
        return EXIT_OK
    print(f"summary.json: DISAGREES on {len(lines)} of {n} fields:")
    for line in lines:
        print(f"  {line}")
    acc = recording_account(src)
    if acc is not None and acc["missing"]:
        print(f"  (the recording lost {sum(acc['missing'].values())} messages, per key in summary.json "
              f"recording.missing: what it lacks, the report cannot count)")
    return EXIT_DISAGREE


def register(subparsers) -> None:
    r = subparsers.add_parser(
        "report", help="figures + metrics.json from a recording",
        description="Trajectories, formation snapshots, gamma/e_s/e_theta/|e_g|, min distances and QP "
                    "times as PNG, and metrics.json (the summary.json safety/convergence fields) "
                    "recomputed from the recording alone.")
    r.add_argument("recording", metavar="RUN_DIR|REC.mcap")
    r.add_argument("--out", metavar="DIR", help="output folder (default RUN_DIR/report or REC-report/)")
    r.add_argument("--scenario", help="scenario to use if the recording has none in its metadata")
    r.add_argument("--no-figures", action="store_true", help="metrics.json and recording.json only")
    r.set_defaults(func=cmd_report)


if __name__ == "__main__":
    from tools.cli import standalone

    sys.exit(standalone("report"))
