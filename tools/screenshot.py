"""A screenshot of a recording in Rerun's web viewer, rendered by headless Chromium.

    python tools/screenshot.py case1.rrd -o tools/readme/viewer.png [--width 1600 --height 1000]

Both the viewer's server and the browser run inside a new network namespace that has only
loopback (`unshare -n`, as root; or `unshare -rn` as a user), because the web viewer tries to
reach the internet even with analytics disabled. Needs Debian's `chromium` package
(`apt-get install chromium`) and WebGL through SwiftShader (no GPU needed).
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

INSIDE = "AGENTD_SCREENSHOT_INSIDE"
SETTLE_S = 3.0    # between shots while waiting for the drawing to settle


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise SystemExit(f"screenshot: the web viewer did not listen on port {port}")


def browser() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    raise SystemExit("screenshot: no chromium here (apt-get install chromium)")


class DevTools:
    """Chrome DevTools protocol over --remote-debugging-pipe (fd 3 in, fd 4 out; messages
    are JSON ended by a NUL byte): no websocket library needed."""

    def __init__(self, cmd: list[str]) -> None:
        to_chrome_r, self._to_chrome = os.pipe()
        self._from_chrome, from_chrome_w = os.pipe()
        def fds() -> None:          # in the child: the pipe ends as fds 3 and 4
            r, w = os.dup(to_chrome_r), os.dup(from_chrome_w)
            os.dup2(r, 3)
            os.dup2(w, 4)
            os.set_inheritable(3, True)
            os.set_inheritable(4, True)
        # close_fds=False: the pipes are moved to fds 3 and 4 after Popen's own fd cleanup
        # would run, so that cleanup must not close them.
        self.proc = subprocess.Popen(cmd, close_fds=False, preexec_fn=fds,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)     # `python -m rerun` starts a child
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._buffer = b""
        self._next = 0

    def call(self, method: str, params: dict | None = None, session: str | None = None,
             timeout: float = 60.0) -> dict:
        self._next += 1
        message = {"id": self._next, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = session
        os.write(self._to_chrome, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            while b"\0" in self._buffer:
                raw, self._buffer = self._buffer.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._next:
                    if "error" in reply:
                        raise SystemExit(f"screenshot: {method}: {reply['error']}")
                    return reply["result"]
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._from_chrome], [], [], left)[0]:
                raise SystemExit(f"screenshot: chromium did not answer {method}")
            chunk = os.read(self._from_chrome, 1 << 20)
            if not chunk:
                raise SystemExit("screenshot: chromium exited")
            self._buffer += chunk

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout=10)
        except SystemExit:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def capture(url: str, profile: Path, args: argparse.Namespace) -> bytes:
    """Open `url`, give the viewer at least `args.wait` seconds to load and draw, then take
    shots every SETTLE_S until two in a row are the same (drawing has settled; on a slow
    machine it takes longer) or `args.max_wait` seconds have passed; the last shot."""
    tools = DevTools([browser(), "--headless=new", "--no-sandbox", "--no-first-run",
                      "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                      "--ignore-gpu-blocklist", "--hide-scrollbars",
                      f"--user-data-dir={profile}", f"--window-size={args.width},{args.height}",
                      "--remote-debugging-pipe", "about:blank"])
    try:
        target = tools.call("Target.createTarget", {"url": url})["targetId"]
        session = tools.call("Target.attachToTarget", {"targetId": target,
                                                       "flatten": True})["sessionId"]
        tools.call("Emulation.setDeviceMetricsOverride",
                   {"width": args.width, "height": args.height, "deviceScaleFactor": 1,
                    "mobile": False}, session)
        deadline = time.monotonic() + max(args.wait, args.max_wait)
        time.sleep(args.wait)
        shot = tools.call("Page.captureScreenshot", {"format": "png"}, session)["data"]
        while time.monotonic() < deadline:
            time.sleep(SETTLE_S)
            previous = shot
            shot = tools.call("Page.captureScreenshot", {"format": "png"}, session)["data"]
            if shot == previous:
                break
        return base64.b64decode(shot)
    finally:
        tools.close()


def inside(args: argparse.Namespace) -> None:
    """In the private namespace: loopback up, the viewer's server, the browser."""
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    web, grpc = free_port(), free_port()
    server = subprocess.Popen([sys.executable, "-m", "rerun", str(args.recording),
                               "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
                               str(web), "--port", str(grpc)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)     # `python -m rerun` starts a child
    try:
        wait_for_port(web, 60)
        wait_for_port(grpc, 60)
        proxy = f"rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        url = f"http://127.0.0.1:{web}/?url={proxy}&renderer=webgl"
        out = Path(args.output).resolve()
        profile = Path(tempfile.mkdtemp(prefix="agentd-chromium-"))
        try:
            png = capture(url, profile, args)
        finally:
            shutil.rmtree(profile, ignore_errors=True)
        out.write_bytes(png)
        print(out)
    finally:
        os.killpg(server.pid, signal.SIGTERM)          # the wrapper and the viewer's server
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recording")
    p.add_argument("-o", "--output", default="viewer.png")
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=1000)
    p.add_argument("--wait", type=float, default=15.0,
                   help="seconds the page gets to load and render before the first shot")
    p.add_argument("--max-wait", type=float, default=150.0,
                   help="seconds after which the shot is taken even if the drawing still "
                        "changes")
    args = p.parse_args()
    if not Path(args.recording).is_file():
        raise SystemExit(f"screenshot: {args.recording}: no such file")
    if os.environ.get(INSIDE):
        inside(args)
        return
    browser()
    if shutil.which("unshare") is None:
        raise SystemExit("screenshot: needs unshare (util-linux) for a loopback-only namespace")
    user = [] if os.geteuid() == 0 else ["-r"]
    env = {**os.environ, INSIDE: "1"}
    done = subprocess.run(["unshare", *user, "-n", sys.executable, *sys.argv], env=env)
    sys.exit(done.returncode)


if __name__ == "__main__":
    main()
