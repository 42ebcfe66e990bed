"""A screenshot of a recording in Rerun's web viewer, rendered by headless Chromium.

    python tools/screenshot.py case1.rrd -o tools/readme/viewer.png [--width 1600 --height 1000]

Both the viewer's server and the browser run inside a new network namespace that has only
loopback (`unshare -n`, as root; or `unshare -rn` as a user), because the web viewer tries to
reach the internet even with analytics disabled. Needs Debian's `chromium` package
(`apt-get install chromium`) and WebGL through SwiftShader (no GPU needed).
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

INSIDE = "AGENTD_SCREENSHOT_INSIDE"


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


def inside(args: argparse.Namespace) -> None:
    """In the private namespace: loopback up, the viewer's server, the browser."""
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    web, grpc = free_port(), free_port()
    server = subprocess.Popen([sys.executable, "-m", "rerun", str(args.recording),
                               "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
                               str(web), "--port", str(grpc)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for_port(web, 60)
        wait_for_port(grpc, 60)
        proxy = f"rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        url = f"http://127.0.0.1:{web}/?url={proxy}&renderer=webgl"
        out = Path(args.output).resolve()
        profile = out.parent / f".chromium-{os.getpid()}"
        cmd = [browser(), "--headless=new", "--no-sandbox", "--no-first-run",
               "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
               "--ignore-gpu-blocklist", f"--user-data-dir={profile}",
               f"--window-size={args.width},{args.height}", f"--screenshot={out}",
               f"--timeout={int(args.wait * 1000)}", "--hide-scrollbars", url]
        shot = subprocess.run(cmd, capture_output=True, text=True, timeout=args.wait + 120)
        shutil.rmtree(profile, ignore_errors=True)
        if not out.exists():
            raise SystemExit(f"screenshot: chromium wrote nothing ({shot.returncode}):\n"
                             f"{shot.stderr[-2000:]}")
        print(out)
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recording")
    p.add_argument("-o", "--output", default="viewer.png")
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=1000)
    p.add_argument("--wait", type=float, default=25.0,
                   help="seconds the page gets to load and render before the shot")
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
