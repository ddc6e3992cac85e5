#!/usr/bin/env python3
"""Drive a running Rerun viewer (0.36.x) and save PNG screenshots of it.

Helper for tools/screenshots.sh, which starts Xvfb and the viewer and cleans up
afterwards. This script only talks to the already running viewer:

* it checks that the viewer process really listens on its gRPC port (and
  exits with status 3 if not, so that the caller can retry with another port),
* it runs `rerun viewer-mcp` (the viewer's own MCP control server, JSON-RPC
  over stdio) and uses its tools `connect`, `viewer_state`, `set_time`,
  `wait_for` and `screenshot`,
* it waits until the recording is loaded (the timeline exists and its range
  stops growing), sets the time cursor (which also pauses playback), and takes
  screenshots until two in a row are identical and not blank.

Needs Pillow and psutil (both come with rerun-sdk).
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time

try:
    import psutil
    from PIL import Image, ImageChops, ImageStat
except ImportError as err:  # pragma: no cover
    sys.exit(f"screenshots.py: missing Python module ({err}); pip install pillow psutil (they come with rerun-sdk)")


EXIT_PORT = 3  # the viewer did not get its port: retry with another


def log(msg: str) -> None:
    print(f"[screenshots] {msg}", file=sys.stderr, flush=True)


class Fail(Exception):
    pass


class PortFail(Fail):
    """The viewer never listened on its port; the caller may retry with another one."""


class Mcp:
    """Minimal MCP (JSON-RPC 2.0 over stdio) client for `rerun viewer-mcp`."""

    def __init__(self, rerun: str, stderr_path: str) -> None:
        self._err = open(stderr_path, "ab")
        self._proc = subprocess.Popen(
            [rerun, "viewer-mcp"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._err,
        )
        self._lines: queue.Queue[bytes | None] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()
        self._next_id = 0
        res = self._request(
            "initialize",
            {
                "protocolVersion": "2024-11-05",
                "capabilities": {},
                "clientInfo": {"name": "camal-screenshots", "version": "1"},
            },
            timeout=30,
        )
        log(f"MCP server: {res.get('serverInfo')}")
        self._send({"jsonrpc": "2.0", "method": "notifications/initialized"})

    def _pump(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            self._lines.put(line)
        self._lines.put(None)

    def _send(self, obj: dict) -> None:
        assert self._proc.stdin is not None
        self._proc.stdin.write((json.dumps(obj) + "\n").encode())
        self._proc.stdin.flush()

    def _request(self, method: str, params: dict, timeout: float) -> dict:
        self._next_id += 1
        rid = self._next_id
        self._send({"jsonrpc": "2.0", "id": rid, "method": method, "params": params})
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise Fail(f"MCP request {method} timed out after {timeout:.0f}s")
            try:
                line = self._lines.get(timeout=left)
            except queue.Empty:
                continue
            if line is None:
                raise Fail(f"`rerun viewer-mcp` exited (rc={self._proc.poll()}) during {method}")
            try:
                msg = json.loads(line)
            except json.JSONDecodeError:
                continue
            if msg.get("id") != rid:
                continue  # notification or stale reply
            if "error" in msg:
                raise Fail(f"MCP {method} error: {msg['error']}")
            return msg["result"]

    def call(self, tool: str, args: dict | None = None, timeout: float = 60) -> tuple[list[dict], list[bytes]]:
        """Call a tool; returns (JSON text items, PNG images). Raises Fail on tool error."""
        res = self._request("tools/call", {"name": tool, "arguments": args or {}}, timeout)
        texts, images = [], []
        for item in res.get("content", []):
            if item.get("type") == "text":
                try:
                    texts.append(json.loads(item["text"]))
                except json.JSONDecodeError:
                    texts.append({"text": item["text"]})
            elif item.get("type") == "image":
                images.append(base64.b64decode(item["data"]))
        if res.get("isError"):
            raise Fail(f"MCP tool {tool} failed: {texts}")
        return texts, images

    def close(self) -> None:
        try:
            if self._proc.stdin:
                self._proc.stdin.close()  # the server exits on EOF
            self._proc.wait(timeout=5)
        except Exception:
            self._proc.kill()
            self._proc.wait()
        self._err.close()


def wait_grpc_port(viewer_pid: int, port: int, timeout: float, viewer_log: str | None) -> None:
    """Wait until the viewer process (or one of its children) listens on `port`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if viewer_log and os.path.exists(viewer_log):
            with open(viewer_log, errors="replace") as f:
                if "Address already in use" in f.read():
                    raise PortFail(f"gRPC port {port} is already in use")
        try:
            root = psutil.Process(viewer_pid)
            if root.status() == psutil.STATUS_ZOMBIE:
                raise psutil.NoSuchProcess(viewer_pid)
        except psutil.NoSuchProcess:
            raise PortFail("the viewer process exited before it listened for gRPC (see the viewer log)")
        for proc in [root, *root.children(recursive=True)]:
            try:
                conns = proc.net_connections(kind="tcp")
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
            if any(c.status == psutil.CONN_LISTEN and c.laddr.port == port for c in conns):
                return
        time.sleep(0.2)
    raise PortFail(f"the viewer did not listen on gRPC port {port} within {timeout:.0f}s (port taken?)")


def viewer_alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def active_timeline_range(state: dict, timeline: str) -> tuple[int, int, dict] | None:
    active = state.get("active_store_id")
    if not active:
        return None
    for rec in state.get("recordings", []):
        if rec.get("store_id") == active:
            for tl in rec.get("timelines", []):
                if tl.get("timeline") == timeline:
                    return int(tl["min"]), int(tl["max"]), rec
    return None


def wait_loaded(mcp: Mcp, timeline: str, viewer_pid: int, timeout: float) -> tuple[int, int]:
    """Wait until the active recording has `timeline` and its range is stable for ~1.5 s."""
    deadline = time.monotonic() + timeout
    last, stable, state = None, 0, {}
    while time.monotonic() < deadline:
        if not viewer_alive(viewer_pid):
            raise Fail("the viewer exited while loading the recording (see the viewer log)")
        (state, *_), _ = mcp.call("viewer_state", timeout=20)
        rng = active_timeline_range(state, timeline)
        if rng is not None:
            cur = rng[:2]
            stable = stable + 1 if cur == last else 0
            last = cur
            if stable >= 3:
                return cur
        time.sleep(0.5)
    if last is None:
        timelines = sorted(
            {tl.get("timeline") for rec in state.get("recordings", []) for tl in rec.get("timelines", [])}
        )
        raise Fail(
            f"no recording with timeline {timeline!r} became active within {timeout:.0f}s "
            f"(viewer_state: active={state.get('active_store_id')}, timelines seen: {timelines})"
        )
    raise Fail(f"timeline {timeline!r} was still growing after {timeout:.0f}s")


def is_blank(img: Image.Image) -> bool:
    stat = ImageStat.Stat(img.convert("L"))
    return stat.stddev[0] < 2.0


def settled_screenshot(mcp: Mcp, timeout: float, display: str | None) -> tuple[bytes, int]:
    """Screenshot repeatedly until two consecutive captures are identical and not blank."""
    deadline = time.monotonic() + timeout
    prev: Image.Image | None = None
    png = b""
    tries = 0
    while time.monotonic() < deadline:
        tries += 1
        mcp.call("wait_for", {"min_steps": 2, "timeout_secs": 10}, timeout=30)
        png = capture(mcp, display)
        img = Image.open(io.BytesIO(png)).convert("RGB")
        if prev is not None and img.size == prev.size and ImageChops.difference(img, prev).getbbox() is None:
            if not is_blank(img):
                return png, tries
        prev = img
        time.sleep(0.25)
    if png and prev is not None and not is_blank(prev):
        log(f"WARNING: the picture was still changing after {timeout:.0f}s; keeping the last capture")
        return png, tries
    raise Fail(f"the viewer only showed a blank picture for {timeout:.0f}s")


def capture(mcp: Mcp, display: str | None) -> bytes:
    try:
        _, images = mcp.call("screenshot", {"pixels_per_point": 1.0}, timeout=30)
        if images:
            return images[0]
        raise Fail("MCP screenshot returned no image")
    except Fail as err:
        if not display:
            raise
        # Fallback: grab the X screen with ImageMagick.
        log(f"MCP screenshot failed ({err}); falling back to `import -window root`")
        out = subprocess.run(
            ["import", "-display", display, "-window", "root", "png:-"], capture_output=True, check=True
        )
        return out.stdout


def set_time(mcp: Mcp, timeline: str, t: int) -> None:
    mcp.call("set_time", {"time": t, "timeline": timeline, "play": False})
    (state, *_), _ = mcp.call("viewer_state")
    for rec in state.get("recordings", []):
        if rec.get("store_id") == state.get("active_store_id"):
            cur = rec.get("current_time") or {}
            if cur.get("timeline") == timeline and int(cur.get("time", -1)) == t:
                return
            raise Fail(f"time cursor is at {cur} after set_time({timeline}={t})")
    raise Fail("no active recording after set_time")


def write_png(path: str, png: bytes) -> None:
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(png)
    os.replace(tmp, path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--viewer-pid", type=int, required=True)
    ap.add_argument("--port", type=int, required=True, help="the viewer's gRPC port (its --port)")
    ap.add_argument("--rerun", required=True, help="rerun executable (for `rerun viewer-mcp`)")
    ap.add_argument("--out-dir", required=True)
    ap.add_argument("--timeline", default="frame")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=1000)
    ap.add_argument("--display", default=None, help="X display for the `import` fallback")
    ap.add_argument("--mcp-log", default=os.devnull)
    ap.add_argument("--viewer-log", default=None, help="the viewer's log, to spot a port clash early")
    ap.add_argument("--load-timeout", type=float, default=120)
    ap.add_argument("--settle-timeout", type=float, default=30)
    ap.add_argument("frames", nargs="*", type=int)
    args = ap.parse_args()

    t0 = time.monotonic()
    port = args.port
    try:
        wait_grpc_port(args.viewer_pid, port, timeout=30, viewer_log=args.viewer_log)
    except PortFail as err:
        log(f"ERROR: {err}")
        return EXIT_PORT
    log(f"viewer pid {args.viewer_pid} listens on gRPC port {port}")
    mcp = Mcp(args.rerun, args.mcp_log)
    try:
        endpoint = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 30
        while True:
            try:
                mcp.call("connect", {"endpoint": endpoint}, timeout=20)
                break
            except Fail as err:
                if time.monotonic() > deadline:
                    raise Fail(f"could not connect to the viewer at {endpoint}: {err}")
                time.sleep(0.5)

        lo, hi = wait_loaded(mcp, args.timeline, args.viewer_pid, args.load_timeout)
        log(f"recording loaded: timeline {args.timeline!r} spans {lo}..{hi} ({time.monotonic() - t0:.1f}s)")
        bad = [f for f in args.frames if not lo <= f <= hi]
        if bad:
            raise Fail(f"frame(s) {bad} outside the {args.timeline!r} range {lo}..{hi}")

        # --window-size should have given the right size already; enforce it otherwise.
        (shot, *_), _ = mcp.call("screenshot", {"pixels_per_point": 1.0}, timeout=30)
        if (shot.get("width"), shot.get("height")) != (args.width, args.height):
            log(f"viewer is {shot.get('width')}x{shot.get('height')}, resizing to {args.width}x{args.height}")
            mcp.call("resize", {"width": args.width, "height": args.height})
            mcp.call("wait_for", {"min_steps": 3, "timeout_secs": 10}, timeout=30)

        shots = [("review.png", hi)] + [(f"frame-{f}.png", f) for f in args.frames]
        for name, t in shots:
            t1 = time.monotonic()
            set_time(mcp, args.timeline, t)
            png, tries = settled_screenshot(mcp, args.settle_timeout, args.display)
            path = os.path.join(args.out_dir, name)
            write_png(path, png)
            w, h = Image.open(io.BytesIO(png)).size
            log(f"wrote {path} ({w}x{h}, {args.timeline}={t}, {tries} captures, {time.monotonic() - t1:.1f}s)")
            print(path)
        log(f"done in {time.monotonic() - t0:.1f}s")
        return 0
    except Fail as err:
        log(f"ERROR: {err}")
        return 1
    finally:
        mcp.close()


if __name__ == "__main__":
    # Let `finally:` blocks run (closing the MCP server) when the shell script is interrupted.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        sys.exit(main())
    except Fail as err:
        log(f"ERROR: {err}")
        sys.exit(1)
