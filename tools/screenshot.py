"""A PNG of the Rerun web viewer showing an .rrd: the pictures in docs/img.

    python -m tools.screenshot VIEW.rrd OUT.png [--at SECONDS] [--size 1600x1000]

Serves the .rrd with the Rerun web viewer (`rerun --serve-web`, as `flexform monitor
--web` does), opens it in headless Chromium with SwiftShader's WebGL, and drives the
page over the DevTools protocol (a websocket; the small client below is all the venv
needs). Chromium's own --screenshot fires before the viewer's wasm has drawn anything,
so this waits until the wasm app has started and holds the recording up to its last
sim_time (the viewer's state, read through its Viewer Control API), puts the time
cursor at --at seconds, paused (the view itself opens playing from t = 0), and saves the
first screenshot that equals the one before it.

Needs `chromium` (apt-get install -y chromium) and the venv's `rerun`.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

from tools.monitor_log import TIMELINE

RERUN = Path(sys.executable).with_name("rerun")
CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--no-first-run", "--no-default-browser-check",
                  "--hide-scrollbars", "--mute-audio", "--disable-extensions",
                  "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--ignore-gpu-blocklist", "--enable-webgl")
TIMEOUT_S = 300.0  # per stage: software WebGL on a busy machine is slow
STABLE_GAP_S = 3.0  # two screenshots this far apart agree: drawn


class DevTools:
    """The Chrome DevTools protocol over one websocket (RFC 6455, client side, text frames)."""

    def __init__(self, ws_url: str, timeout: float = 60.0):
        u = urllib.parse.urlparse(ws_url)
        self.sock = socket.create_connection((u.hostname, u.port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {u.path} HTTP/1.1\r\nHost: {u.hostname}:{u.port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                           "Sec-WebSocket-Version: 13\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError(f"{ws_url}: closed during the websocket handshake")
            head += chunk
        head, self._buf = head.split(b"\r\n\r\n", 1)
        accept = base64.b64encode(hashlib.sha1((key + "258EAFA5-E914-47DA-95CA-C5AB0DC85B11").encode()).digest())
        if b" 101 " not in head.split(b"\r\n")[0] or accept not in head:
            raise ConnectionError(f"{ws_url}: websocket handshake refused: {head[:200]!r}")
        self._id = 0

    def call(self, method: str, **params) -> dict:
        """Send one command; return its result (events that come first are skipped)."""
        self._id += 1
        self._send(json.dumps({"id": self._id, "method": method, "params": params}).encode())
        while True:
            reply = json.loads(self._recv())
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"DevTools {method}: {reply['error']}")
                return reply.get("result", {})

    def evaluate(self, expression: str):
        res = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        return res.get("result", {}).get("value")

    def close(self) -> None:
        try:
            self._frame(0x8, b"")
        except OSError:
            pass
        self.sock.close()

    def _send(self, payload: bytes) -> None:
        self._frame(0x1, payload)

    def _frame(self, opcode: int, payload: bytes) -> None:
        n, mask = len(payload), os.urandom(4)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack("!H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack("!Q", n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))  # clients mask every frame
        self.sock.sendall(head + mask + masked)

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(max(65536, n - len(self._buf)))
            if not chunk:
                raise ConnectionError("DevTools websocket closed")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _recv(self) -> bytes:
        """One message, its fragments joined; pings answered, control frames skipped."""
        parts = []
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack("!H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack("!Q", self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else None
            data = self._read(n)
            if mask:
                data = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
            opcode = b0 & 0x0F
            if opcode == 0x9:  # ping
                self._frame(0xA, data)
                continue
            if opcode == 0x8:
                raise ConnectionError("DevTools websocket closed by Chromium")
            if opcode in (0x0, 0x1, 0x2):
                parts.append(data)
                if b0 & 0x80:
                    return b"".join(parts)


# ------------------------------------------------------------------ the viewer's control API
# The wasm viewer takes encoded `ViewerControlRequest`s (rerun/v1alpha1/viewer_control.proto,
# no compatibility promise: field numbers as in rerun 0.41) and reports its state as an encoded
# `GetViewerStateResponse`. Protobuf's wire format is small enough to write by hand here.

def pb(*fields: tuple[int, int | str | bytes]) -> bytes:
    """A protobuf message: (field number, varint | string | encoded message) pairs."""
    out = b""
    for num, v in fields:
        if isinstance(v, int):
            out += _varint((num << 3) | 0) + _varint(v & (1 << 64) - 1)
        else:
            data = v.encode() if isinstance(v, str) else v
            out += _varint((num << 3) | 2) + _varint(len(data)) + data
    return out


def pb_fields(data: bytes) -> list[tuple[int, int | bytes]]:
    """(field number, varint or bytes) of one message's fields, in order."""
    out, i = [], 0
    while i < len(data):
        key, i = _read_varint(data, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _read_varint(data, i)
        elif wire == 2:
            n, i = _read_varint(data, i)
            v, i = data[i:i + n], i + n
        elif wire in (1, 5):
            n = 8 if wire == 1 else 4
            v, i = data[i:i + n], i + n
        else:
            raise ValueError(f"protobuf wire type {wire} at byte {i}")
        out.append((num, v))
    return out


def _varint(n: int) -> bytes:
    out = b""
    while True:
        out += bytes([(n & 0x7F) | (0x80 if n > 0x7F else 0)])
        n >>= 7
        if not n:
            return out


def _read_varint(data: bytes, i: int) -> tuple[int, int]:
    n = shift = 0
    while True:
        c = data[i]
        i += 1
        n |= (c & 0x7F) << shift
        shift += 7
        if not c & 0x80:
            return n, i


def field(msg: bytes, num: int) -> list:
    return [v for n, v in pb_fields(msg) if n == num]


PAUSED = 1  # viewer_control PlayState: 1 paused, 2 playing, 3 following


def timeline_state(state: bytes, timeline: str) -> tuple[int | None, int | None, int | None]:
    """(max time on timeline, cursor time, play state) of the active recording, ns; None unknown.

    GetViewerStateResponse: 2 active store id, 3 recordings {1 store id, 2 timelines {1 Timeline
    {1 name}, 3 range {1 min, 2 max}}, 3 cursor {1 Timeline, 3 {1 time}}, 5 play state}."""
    active = field(state, 2)
    for rec in field(state, 3):
        if active and field(rec, 1) != active:
            continue
        t_max = cursor = None
        for tl in field(rec, 2):
            if field(field(tl, 1)[0], 1) == [timeline.encode()]:
                rng = field(tl, 3)
                t_max = (field(rng[0], 2) or [0])[0] if rng else None
        cur = field(rec, 3)
        if cur and field(field(cur[0], 1)[0], 1) == [timeline.encode()] and field(cur[0], 3):
            cursor = (field(field(cur[0], 3)[0], 1) or [0])[0]
        play = field(rec, 5)
        return t_max, cursor, play[0] if play else None
    return None, None, None


# ------------------------------------------------------------------ the page

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(what: str, check, timeout: float, period: float = 0.5):
    """check() until it returns something truthy, or raise saying what never came."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = check()
        if got:
            return got
        time.sleep(period)
    raise TimeoutError(f"{what}: not within {timeout:g} s")


def http_up(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return r.status == 200
    except OSError:
        return False


def devtools_page(port: int) -> str | None:
    """The websocket URL of Chromium's first page target, once it listens."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
            pages = [t for t in json.load(r) if t.get("type") == "page"]
    except OSError:
        return None
    return pages[0]["webSocketDebuggerUrl"] if pages else None


JS_BYTES = "(b => { let s = ''; for (const c of b) s += String.fromCharCode(c); return btoa(s); })"


class Viewer:
    """The Rerun web viewer in a DevTools-driven page."""

    def __init__(self, dt: DevTools):
        self.dt = dt

    def state(self) -> bytes:
        return base64.b64decode(self.dt.evaluate(f"{JS_BYTES}(window._handle.viewer_state())"))

    def control(self, request: bytes) -> bytes:
        arg = base64.b64encode(request).decode()
        js = (f"window._handle.viewer_control(Uint8Array.from(atob('{arg}'), c => c.charCodeAt(0)))"
              f".then({JS_BYTES})")
        return base64.b64decode(self.dt.evaluate(js))

    def set_time(self, timeline: str, t_ns: int) -> None:
        """SetTimeCursorRequest (field 6): 2 Timeline {1 name}, 3 TimelineTime {1 time}, 5 PlayState
        (the field numbers of the descriptor in rerun 0.41's own binary; 4 is reserved)."""
        self.control(pb((6, pb((2, pb((1, timeline))), (3, pb((1, t_ns))), (5, PAUSED)))))

    def screenshot(self) -> bytes:
        return base64.b64decode(self.dt.call("Page.captureScreenshot", format="png")["data"])


def rrd_end(rrd: Path, timeline: str) -> int:
    """The last time on the timeline in the .rrd, ns."""
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    ends = [pc.max(chunk.to_record_batch().column(timeline).cast("int64")).as_py()
            for chunk in RrdReader(rrd).stream().to_chunks()
            if timeline in chunk.timeline_names and chunk.num_rows]
    if not ends:
        raise RuntimeError(f"{rrd}: nothing on the {timeline} timeline")
    return max(ends)


def stable(viewer: Viewer):
    """A check for wait_for: the screenshot once it equals the one before."""
    prev: list[bytes] = []

    def check() -> bytes | None:
        png = viewer.screenshot()
        same = bool(prev) and prev[-1] == png
        prev[:] = [png]
        return png if same else None

    return check


def shoot(rrd: Path, out: Path, at: float, size: tuple[int, int], chromium: str,
          timeout: float = TIMEOUT_S) -> str:
    """Write the PNG; returns what the viewer reported (time range, cursor, play state)."""
    web, grpc, devtools = free_port(), free_port(), free_port()
    procs: list[subprocess.Popen] = []
    profile = tempfile.mkdtemp(prefix="flexform-shot-")
    dt = None
    try:
        # Each in its own session, stopped as a group: the venv's `rerun` is a Python wrapper
        # around the viewer binary, and Chromium runs helper processes.
        procs.append(subprocess.Popen(
            [str(RERUN), "--serve-web", "--web-viewer-port", str(web), "--port", str(grpc), "--bind", "127.0.0.1",
             str(rrd)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env={**os.environ, "RERUN_ANALYTICS": "0"}, start_new_session=True))
        wait_for("the Rerun web viewer", lambda: http_up(f"http://127.0.0.1:{web}/"), 60)
        procs.append(subprocess.Popen(
            [chromium, *CHROMIUM_FLAGS, f"--remote-debugging-port={devtools}", f"--user-data-dir={profile}",
             f"--window-size={size[0]},{size[1]}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
        dt = DevTools(wait_for("Chromium's DevTools", lambda: devtools_page(devtools), 60))
        dt.call("Emulation.setDeviceMetricsOverride", width=size[0], height=size[1], deviceScaleFactor=1,
                mobile=False)
        data = f"rerun+http://127.0.0.1:{grpc}/proxy"
        dt.call("Page.navigate", url=f"http://127.0.0.1:{web}/?renderer=webgl&url={urllib.parse.quote(data, safe='')}")
        wait_for("the viewer's wasm app", lambda: dt.evaluate("!!window._handle"), timeout)
        viewer = Viewer(dt)
        t_end = rrd_end(rrd, TIMELINE)
        wait_for(f"the recording up to {TIMELINE} {t_end / 1e9:g} s in the viewer",
                 lambda: (timeline_state(viewer.state(), TIMELINE)[0] or -1) >= t_end, timeout, period=2.0)
        opened = timeline_state(viewer.state(), TIMELINE)
        if dt.evaluate("window._handle.has_panicked()"):
            raise RuntimeError(f"the Rerun viewer panicked: {dt.evaluate('window._handle.panic_message()')}")
        viewer.set_time(TIMELINE, int(at * 1e9))
        png = wait_for("a stable picture", stable(viewer), timeout, period=STABLE_GAP_S)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(png)
        _, cursor, play = timeline_state(viewer.state(), TIMELINE)
        return (f"{TIMELINE} 0..{seconds(t_end)}; as opened: cursor at {seconds(opened[1])}, play state "
                f"{opened[2]}; shot at {seconds(cursor)}, play state {play} (1 paused, 2 playing, 3 following)")
    finally:
        if dt is not None:
            dt.close()
        for p in reversed(procs):
            stop_group(p)
        shutil.rmtree(profile, ignore_errors=True)


def seconds(t_ns: int | None) -> str:
    return "?" if t_ns is None else f"{t_ns / 1e9:g} s"


def stop_group(p: subprocess.Popen) -> None:
    """SIGTERM to the session p leads, then SIGKILL to whatever of it is left."""
    try:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(timeout=10)
        time.sleep(0.5)  # its children follow their leader
    except (ProcessLookupError, subprocess.TimeoutExpired):
        pass
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    p.wait(timeout=10)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.screenshot", description=__doc__.split("\n\n")[0])
    p.add_argument("rrd", type=Path, help="an .rrd (e.g. from flexform monitor --from RUN --save X.rrd)")
    p.add_argument("out", type=Path, help="the PNG to write")
    p.add_argument("--at", type=float, default=0.0, metavar="SECONDS",
                   help="the time cursor, paused, at this sim time (default 0)")
    p.add_argument("--size", default="1600x1000", help="viewport WIDTHxHEIGHT in pixels (default 1600x1000)")
    p.add_argument("--chromium", default=shutil.which("chromium") or "chromium", help="the Chromium binary")
    p.add_argument("--timeout", type=float, default=TIMEOUT_S, help="s to wait for each stage")
    args = p.parse_args(argv)
    m = re.fullmatch(r"(\d+)x(\d+)", args.size)
    if m is None or not args.rrd.is_file():
        p.error(f"--size WIDTHxHEIGHT, got {args.size!r}" if m is None else f"{args.rrd}: no such file")
    try:
        seen = shoot(args.rrd, args.out, args.at, (int(m.group(1)), int(m.group(2))), args.chromium, args.timeout)
    except (OSError, TimeoutError, RuntimeError, ConnectionError) as e:
        sys.stderr.write(f"screenshot: error: {e}\n")
        return 1
    print(f"screenshot: wrote {args.out} ({seen})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
