"""`flexform campaign`: many seeded random scenes, every CBF form, on Dask.

Scenes come from common/scene_gen.py and are written to DIR/scenes/<k>.toml (any result
replays from them). One Dask task per (scene, form) runs tools/campaign_core.run_task;
records stream to DIR/results.jsonl as they finish, one line each (a torn last line, from
a kill, is dropped on --resume). Then DIR/report.md and DIR/success.png
(tools/campaign_report.py). docs/campaign.md: the distribution, the classes, the figures.

Engine: a local cluster of W worker processes (default: one per core), or an existing one
(--scheduler tcp://host:8786: `dask scheduler`, `dask worker` on each host, the same
flexform installed on every worker).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from common.toml_fields import ConfigError
from tools.campaign_core import FORMS, record, run_task, scene_path

CONNECT_TIMEOUT_S = 5  # an unreachable --scheduler fails after this
RESULTS = "results.jsonl"
STACK_TIMEOUT_S = 900  # one stack run (flexform up), start-up included


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "campaign", help="many seeded random scenes per CBF form, on Dask (docs/campaign.md)",
        description="Generate seeded random scenes, run each with every CBF form (a Dask task per "
                    "scene and form), stream the records to DIR/results.jsonl, then write "
                    "DIR/report.md and DIR/success.png.")
    p.add_argument("--scenes", type=int, default=500, help="number of scenes (default 500)")
    p.add_argument("--seed", type=int, default=1, help="campaign seed (default 1): scene k is the same "
                                                       "for a seed whatever --scenes")
    p.add_argument("--forms", default="sound,paper,none", help="CBF forms, comma-separated "
                                                               f"(default sound,paper,none; of {', '.join(FORMS)})")
    p.add_argument("--through", choices=("sim", "stack"), default="sim",
                   help="sim: flexform sim's setting on Dask (default); stack: --sample K of the scenes "
                        "through flexform up (lockstep, physics), one at a time, beside their sim runs")
    p.add_argument("--sample", type=int, metavar="K", help="--through stack: how many scenes (default 30)")
    p.add_argument("--backend", choices=("daqp", "cvxpy-param", "cvxpy"), default="daqp",
                   help="QP backend of the sim runs (default daqp: the fastest; docs/campaign.md)")
    eng = p.add_mutually_exclusive_group()
    eng.add_argument("--workers", type=int, metavar="W", help="local cluster size (default: one per core)")
    eng.add_argument("--scheduler", metavar="ADDR", help="an existing Dask scheduler, tcp://host:8786")
    p.add_argument("--out", metavar="DIR", help="campaign folder (default runs/campaign-<seed>-<time>/)")
    p.add_argument("--resume", action="store_true", help="keep DIR's results and run only what is missing")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=main)


def parse_forms(text: str) -> tuple[str, ...]:
    forms = tuple(dict.fromkeys(f.strip() for f in text.split(",") if f.strip()))
    bad = [f for f in forms if f not in FORMS]
    if bad or not forms:
        raise ConfigError("command line", "--forms",
                          (f"unknown form {bad[0]!r}" if bad else "no form given")
                          + f"; expected some of {', '.join(FORMS)}")
    return forms


def check_args(args: argparse.Namespace) -> tuple[str, ...]:
    if args.scenes < 1:
        raise ConfigError("command line", "--scenes", f"expected at least 1 scene, got {args.scenes}")
    if args.seed < 0:
        raise ConfigError("command line", "--seed", f"expected a seed >= 0, got {args.seed}")
    if args.workers is not None and args.workers < 1:
        raise ConfigError("command line", "--workers", f"expected at least 1 worker, got {args.workers}")
    if args.sample is not None and args.through != "stack":
        raise ConfigError("command line", "--sample", "only with --through stack")
    if args.through == "stack" and not 1 <= (args.sample or 30) <= args.scenes:
        raise ConfigError("command line", "--sample", f"expected 1..{args.scenes} (--scenes), got {args.sample}")
    return parse_forms(args.forms)


# ---------------------------------------------------------------- the results file


def read_results(path: Path) -> list[dict]:
    """The records of a results file; a torn last line (a campaign killed mid-write) is cut."""
    if not path.exists():
        return []
    raw = path.read_bytes()
    recs, good = [], 0
    for line in raw.splitlines(keepends=True):
        try:
            recs.append(json.loads(line))
        except ValueError:
            break
        if not line.endswith(b"\n"):
            recs.pop()
            break
        good += len(line)
    if good < len(raw):
        with path.open("r+b") as f:
            f.truncate(good)
    return recs


def task_key(rec: dict) -> tuple:
    return rec["scene"], rec["form"], rec["through"]


class Results:
    """DIR/results.jsonl, appended one whole line per record, flushed at once. Records of
    class "error" (a run that raised: a bug) are dropped when the file is opened again, so
    --resume runs them again."""

    def __init__(self, path: Path):
        self.path = path
        recs = read_results(path)
        self.records = [r for r in recs if r.get("class") != "error"]
        if len(self.records) < len(recs):
            tmp = path.with_suffix(".tmp")
            tmp.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in self.records))
            tmp.replace(path)
        self.done = {task_key(r) for r in self.records}
        self._f = path.open("a")

    def add(self, rec: dict) -> None:
        self._f.write(json.dumps(rec, sort_keys=True) + "\n")
        self._f.flush()
        self.records.append(rec)
        self.done.add(task_key(rec))

    def close(self) -> None:
        self._f.close()


# ---------------------------------------------------------------- scenes and the folder


def prepare(out: Path, args: argparse.Namespace, forms: tuple[str, ...]) -> list:
    """Write DIR/campaign.json and DIR/scenes/; check a resumed folder is the same campaign."""
    from common.scene_gen import scene

    meta = {"seed": args.seed, "scenes": args.scenes, "backend": args.backend}
    info = out / "campaign.json"
    if out.exists() and any(out.iterdir()) and not args.resume:
        raise ConfigError(str(out), "--out", "campaign folder exists and is not empty (pass --resume to go on)")
    if args.resume and info.exists():
        old = json.loads(info.read_text())
        for k in ("seed", "backend"):
            if old.get(k) != meta[k]:
                raise ConfigError(str(info), k, f"this folder's campaign has {k}={old.get(k)!r}, "
                                                f"not {meta[k]!r} (--resume goes on with the same campaign)")
        meta["scenes"] = max(meta["scenes"], old.get("scenes", 0))
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    before = json.loads(info.read_text()).get("forms", []) if info.exists() else []
    meta["forms"] = [f for f in FORMS if f in forms or f in before]
    info.write_text(json.dumps(meta, indent=2) + "\n")
    scenes = [scene(args.seed, k) for k in range(args.scenes)]
    for s in scenes:
        p = out / scene_path(s.index)
        if p.exists() and p.read_text() != s.text:
            raise ConfigError(str(p), "(file)", "differs from the generator's scene (common/scene_gen.py "
                                                "changed?): start a new campaign folder")
        p.write_text(s.text)
    return scenes


def scene_meta(s) -> dict:
    return {"scene": s.index, "name": s.name, "n_robots": s.n_robots, "n_obstacles": s.n_obstacles,
            "n_moving": s.n_moving, "dt": s.dt, "noise": s.noise, "distance": s.distance}


# ---------------------------------------------------------------- the engine


def open_client(args: argparse.Namespace):
    """A Dask client: on --scheduler, or on a new local cluster (returned too, to close)."""
    import logging

    from distributed import Client, LocalCluster

    if args.scheduler:
        try:
            return Client(args.scheduler, timeout=f"{CONNECT_TIMEOUT_S}s"), None
        except (OSError, TimeoutError, ValueError) as e:
            raise ConfigError("command line", "--scheduler",
                              f"no Dask scheduler answers at {args.scheduler} within {CONNECT_TIMEOUT_S} s "
                              f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'no detail'})") from None
    workers = args.workers or os.cpu_count() or 1
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=logging.ERROR)
    return Client(cluster), cluster


class Bar:
    """Progress on stderr: runs, scenes done, failures, rate (a line per 10 % off a terminal)."""

    def __init__(self, total: int, n_forms: int, enabled: bool):
        self.total, self.n_forms, self.enabled = total, n_forms, enabled
        self.tty = sys.stderr.isatty()
        self.t0, self.n, self.fail, self.last = time.monotonic(), 0, 0, -1
        self.per_scene: dict[int, int] = {}

    def update(self, rec: dict) -> None:
        self.n += 1
        self.fail += not rec["success"] and rec["form"] == "sound"
        self.per_scene[rec["scene"]] = self.per_scene.get(rec["scene"], 0) + 1
        if not self.enabled:
            return
        done = sum(1 for v in self.per_scene.values() if v >= self.n_forms)
        rate = self.n / max(time.monotonic() - self.t0, 1e-9) * 60
        pct = int(100 * self.n / max(self.total, 1))
        line = (f"campaign {self.n}/{self.total} runs  {done} scenes done  {self.fail} sound failures  "
                f"{rate:.0f} runs/min")
        if self.tty:
            sys.stderr.write(f"\r{line}   ")
        elif pct // 10 != self.last // 10:
            sys.stderr.write(line + "\n")
        self.last = pct
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")


class Stop:
    """Ctrl-C / SIGTERM as a flag the loops look at between results (a Dask client swallowed a
    KeyboardInterrupt raised inside its wait: a campaign went on to the end). A second one
    raises at once. A running `flexform up` child gets SIGINT (it halts and exits)."""

    def __init__(self):
        self.requested = False
        self.child: subprocess.Popen | None = None

    def __call__(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        if self.child is not None and self.child.poll() is None:
            self.child.send_signal(signal.SIGINT)

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt


def run_sim_tasks(args, scenes, forms, results: Results, stop: Stop) -> int:
    """Every missing (scene, form) sim task on Dask; records appended as they finish."""
    todo = [(s, f) for s in scenes for f in forms if (s.index, f, "sim") not in results.done]
    if not todo:
        return 0
    from distributed import wait

    client, cluster = open_client(args)
    bar = Bar(len(todo), len(forms), not args.quiet)
    futures = []
    try:
        futures = [client.submit(run_task, scene_meta(s), s.text, f, args.backend, pure=False,
                                 key=f"flexform-{args.seed}-{s.index}-{f}-{time.time_ns()}") for s, f in todo]
        index = {fut.key: i for i, fut in enumerate(futures)}
        pending = set(futures)
        while pending:
            stop.check()
            try:
                done, pending = wait(pending, timeout=0.5, return_when="FIRST_COMPLETED")
            except TimeoutError:
                continue
            for fut in sorted(done, key=lambda f: index[f.key]):
                try:
                    rec = fut.result()
                except Exception as e:  # a bug in a run: recorded, the campaign goes on
                    s, f = todo[index[fut.key]]
                    rec = {**scene_meta(s), "form": f, "through": "sim", "class": "error", "success": False,
                           "error": f"{type(e).__name__}: {e}"}
                results.add(rec)
                bar.update(rec)
        stop.check()
    finally:
        bar.close()
        for fut in futures:
            fut.cancel()
        client.close()
        if cluster is not None:
            cluster.close()
    return len(todo)


def run_stack_tasks(args, out: Path, scenes, forms, results: Results, stop: Stop) -> None:
    """The sample through `flexform up` (lockstep), one at a time: every core is the stack's."""
    for s in scenes:
        for form in forms:
            stop.check()
            if form == "none" or (s.index, form, "stack") in results.done:
                continue
            path = out / scene_path(s.index)
            if form != "sound":  # a variant of the scene with that form
                path = out / "stack" / f"{s.index:04d}-{form}.toml"
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(s.text.replace('form = "sound"', f'form = "{form}"'))
            run_dir = out / "stack" / f"{s.index:04d}-{form}"
            if run_dir.exists():
                import shutil

                shutil.rmtree(run_dir)  # an interrupted run: run it again
            cmd = [sys.executable, "-m", "tools.cli", "up", str(path), "--out", str(run_dir), "--quiet"]
            if not args.quiet:
                sys.stderr.write(f"campaign: stack run {s.index} ({form}): {' '.join(cmd[2:])}\n")
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            stop.child = proc
            try:
                _, err = proc.communicate(timeout=STACK_TIMEOUT_S)
            except BaseException:
                proc.send_signal(signal.SIGINT)
                proc.wait(30)
                raise
            finally:
                stop.child = None
            stop.check()  # an interrupted run is not a result
            summary = run_dir / "summary.json"
            if not summary.exists():
                rec = {**scene_meta(s), "form": form, "through": "stack", "class": "error", "success": False,
                       "error": ((err or "").strip().splitlines() or [f"exit {proc.returncode}"])[-1]}
            else:
                from tools.campaign_core import classify

                sm = json.loads(summary.read_text())
                rec = record(scene_meta(s), form, "stack", sm, classify(sm, None))
                rec["run"] = str(run_dir.relative_to(out))
            results.add(rec)


def stack_sample(args, scenes) -> list:
    import numpy as np

    k = args.sample or 30
    pick = np.random.default_rng([args.seed, 1_000_003]).choice(len(scenes), size=k, replace=False)
    return [scenes[i] for i in sorted(pick.tolist())]


def main(args: argparse.Namespace) -> int:
    forms = check_args(args)
    stop = Stop()
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    out = Path(args.out or f"runs/campaign-{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
    scenes = prepare(out, args, forms)
    results = Results(out / RESULTS)
    t0 = time.monotonic()
    before = len(results.records)
    try:
        if args.through == "stack":
            scenes = stack_sample(args, scenes)
            run_sim_tasks(args, scenes, forms, results, stop)
            run_stack_tasks(args, out, scenes, forms, results, stop)
        else:
            run_sim_tasks(args, scenes, forms, results, stop)
    except KeyboardInterrupt:
        results.close()
        sys.stderr.write(f"flexform campaign: interrupted; {len(results.records)} records in {out / RESULTS} "
                         f"(--resume --out {out} goes on)\n")
        return 130
    results.close()
    wall = time.monotonic() - t0
    from tools.campaign_report import write_report

    text = write_report(out, read_results(out / RESULTS), wall_s=wall, runs_now=len(results.records) - before)
    print(text.split("\n## ", 2)[1].split("\n", 1)[1].strip() if "\n## " in text else text)
    print(f"wrote {out}/{RESULTS}, {out}/report.md and {out}/success.png ({wall:.0f} s)")
    sound = [r for r in results.records if r["form"] == "sound"]
    return 0 if all(r["success"] for r in sound) else 1


if __name__ == "__main__":
    from tools.cli import standalone

    sys.exit(standalone("campaign"))
