"""`flexform report RUN_DIR|REC.mcap`: figures and metrics from a recording alone.

Reads the recording (a run folder's segments in order, or one .mcap), the
scenario and stack text from its "flexform" metadata record, and recomputes the
summary.json safety/convergence fields with the supervisor's own bookkeeping
(``deploy.supervisor.Books`` over world/truth, controller/status, world/events),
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

from common.config import ConfigError, Scenario, load_scenario, parse_scenario
from common.messages import ControllerStatus, Event, Message, MessageError, Sheet, Target, Truth

EXIT_OK, EXIT_BAD_INPUT = 0, 2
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
    from deploy.supervisor import Books

    book = Books(run.scenario, run.hold_s)
    for m in sorted([*run.truth, *run.status, *run.events], key=lambda m: (m.tick, RANK[type(m)], m.seq)):
        book.take(m)  # Books takes each truth tick once and ignores what comes after the end tick
    return {
        "scenario": run.scenario.name,
        "mode": run.meta.get("mode"),
        "seed": run.scenario.seed,
        **book.outcome(),
    }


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
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    (out / "recording.json").write_text(json.dumps(recording_info(run), indent=2) + "\n")
    written = [out / "metrics.json", out / "recording.json"]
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
    return EXIT_OK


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
