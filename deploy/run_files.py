"""A joined host's share of the run folder, sent to the run's own supervisor over the bus.

On real machines the robot host (`flexform up --join`) writes its services' stats and ledgers
(`<run>/stats/*.json`, `<run>/published/*.json`) into its own copy of the run folder; the
base's `summary.json` needs them (digests, latencies, the watchdogs' brakes, the recording's
account). So the joined supervisor answers a query on `supervisor/files/<host>` with those
files once its services have stopped, and the base's supervisor asks `supervisor/files/*`
after the services started elsewhere are gone, and writes what it gets into its folder.
On one machine with one folder (the tests' namespaces) the files are the same: nothing is
rewritten.

Pure here (what to send, what to accept); the two supervisors do the Zenoh calls.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

# A file the base accepts: one level under stats/ or published/, a service's name, JSON
_NAME = re.compile(r"^(stats|published)/[A-Za-z0-9_.\-]+\.json$")
MAX_FILE_BYTES = 4 * 1024 * 1024  # a driver's stats with 3000 digest checkpoints: ~0.3 MB


def host_label(name: str, pid: int) -> str:
    """This joined supervisor's chunk of the key: <host name>-<pid>, key-safe."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", f"{name}-{pid}")


def collect(run_dir: Path, services: list[str], pids: list[int]) -> dict[str, str]:
    """The stats files of services and the ledgers of pids in run_dir, by relative name."""
    out: dict[str, str] = {}
    for svc in services:
        p = run_dir / "stats" / f"{svc}.json"
        if p.is_file():
            out[f"stats/{svc}.json"] = p.read_text()
    wanted = {str(pid) for pid in pids}
    folder = run_dir / "published"
    if folder.is_dir():
        for p in sorted(folder.glob("*.json")):
            if p.stem.rsplit("-", 1)[-1] in wanted:
                out[f"published/{p.name}"] = p.read_text()
    return out


def encode(host: str, files: dict[str, str]) -> bytes:
    return json.dumps({"host": host, "files": files}).encode()


def _service_of(name: str) -> str:
    """stats/<service>.json -> service; published/<service>-<pid>.json -> service."""
    stem = name.split("/", 1)[1][: -len(".json")]
    return stem.rsplit("-", 1)[0] if name.startswith("published/") else stem


def accept(run_dir: Path, payload: bytes, services: set[str]) -> tuple[str, list[str], list[str]]:
    """Write the files of one reply into run_dir; (host, written, refused with why). Only the
    files of ``services`` (the ones started elsewhere) are taken: a joined host cannot rewrite
    the base's own. A file already there with the same text is left alone; a name outside
    stats/ and published/, a file that is not JSON or too large, is refused."""
    try:
        data = json.loads(payload)
        host, files = str(data["host"]), data["files"]
        if not isinstance(files, dict):
            raise TypeError("files is not a table")
    except (ValueError, KeyError, TypeError) as e:
        return "?", [], [f"reply: {e}"]
    written, refused = [], []
    for name, text in files.items():
        if not isinstance(name, str) or not _NAME.match(name) or not isinstance(text, str):
            refused.append(f"{name!r}: not stats/<service>.json or published/<service>-<pid>.json")
            continue
        if _service_of(name) not in services:
            refused.append(f"{name}: not a service started elsewhere")
            continue
        if len(text) > MAX_FILE_BYTES:
            refused.append(f"{name}: {len(text)} bytes > {MAX_FILE_BYTES}")
            continue
        try:
            json.loads(text)
        except ValueError:
            refused.append(f"{name}: not JSON")
            continue
        path = run_dir / name
        if path.is_file() and path.read_text() == text:
            continue  # one folder for both hosts: already here
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
        written.append(name)
    return host, written, refused
