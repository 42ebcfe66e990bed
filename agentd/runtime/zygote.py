"""Children forked from a pre-imported template process (a "zygote"), so that each one
skips the interpreter start and the imports, most of a child's start-up cost.

The launcher starts one zygote (`python -m agentd.runtime.zygote FD PADDING`) per run,
connected by an unnamed socket pair (no path: nobody else can reach it). The zygote imports
what a child needs but opens no Zenoh session and starts no thread, so a fork of it is a
clean, single-threaded copy. Per request (argv, environment, and the child's stdout and
stderr pipes as file descriptors) it forks twice: the grandchild is re-parented to the
launcher (a child subreaper), becomes a session leader, takes the pipes as fds 1 and 2,
shows `python -m agentd ARGV` as its command line (written over the zygote's PADDING) and
runs `agentd.runtime.cli.main(argv)`, exactly as `python -m agentd ARGV` would. So every
child is the launcher's own child, as with exec: the launcher waits for it, and it gets the
parent-death signal when the launcher dies; the zygote is needed only to start children.
It exits when the launcher closes the socket or dies. `launch --spawn exec` starts
children the plain way.

Before each fork the zygote loads the request's topology file (`cli.preload`: no thread,
no session, no output), so every child inherits the validated file instead of parsing it
again (formats.topology keeps the last one it loaded and hands it out for the same bytes).
"""

from __future__ import annotations

import ctypes
import json
import os
import socket
import sys
import time
import traceback

from agentd.runtime import lifecycle
from agentd.runtime.zygote_client import MAX_REQUEST, REPARENT_WAIT_S

# -- the zygote process -------------------------------------------------------------------

def serve(sock: socket.socket) -> None:
    """Fork a child per request until the launcher closes its end."""
    from agentd.runtime.cli import preload
    while True:
        try:
            data, fds, _, _ = socket.recv_fds(sock, MAX_REQUEST, 2)
        except OSError:
            return
        if not data:
            return                                  # the launcher is gone or done
        if len(fds) != 2:
            for fd in fds:
                os.close(fd)
            sock.send(b'{"error": "a request needs two file descriptors"}')
            continue
        request = json.loads(data)
        preload(request["argv"])            # the topology, parsed once for every child
        pid_r, pid_w = os.pipe()
        try:
            middle = os.fork()
        except OSError as exc:                      # e.g. the user's process limit
            for fd in (*fds, pid_r, pid_w):
                os.close(fd)
            sock.send(json.dumps({"error": f"fork: {exc}"}).encode())
            continue
        if middle == 0:                             # the intermediate: fork and leave
            try:
                os.close(pid_r)
                me = os.getpid()
                child = os.fork()
                if child == 0:
                    os.close(pid_w)
                    _child(sock, fds, request["argv"], request["env"], me)
                os.write(pid_w, str(child).encode())
            finally:
                os._exit(0)
        os.close(pid_w)
        for fd in fds:
            os.close(fd)
        with os.fdopen(pid_r, "rb") as reader:
            text = reader.read()
        os.waitpid(middle, 0)
        sock.send(json.dumps({"spawned": int(text)} if text else {"error": "fork failed"})
                  .encode())


def _child(sock: socket.socket, fds: list[int], argv: list[str], env: dict[str, str],
           middle: int) -> None:
    """In the grandchild: become `python -m agentd ARGV`, a child of the launcher; never
    returns."""
    code = 1
    try:
        sock.close()
        deadline = time.monotonic() + REPARENT_WAIT_S
        while os.getppid() == middle and time.monotonic() < deadline:
            time.sleep(0.0005)                      # the intermediate is exiting
        os.setsid()
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        os.close(devnull)
        for target, fd in zip((1, 2), fds, strict=True):
            os.dup2(fd, target)
            os.close(fd)
        os.environ.clear()
        os.environ.update(env)
        set_title([sys.executable, "-m", "agentd", *argv])
        sys.argv = [sys.argv[0], *argv]
        from agentd.runtime.cli import main
        code = main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
    except BaseException:
        traceback.print_exc()
    finally:
        try:
            import threading
            threading._shutdown()   # what the interpreter does at exit: join our threads
            import atexit
            atexit._run_exitfuncs()
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code if isinstance(code, int) else 1)


def set_title(argv: list[str]) -> None:
    """Show `argv` as this process's command line (ps, /proc/PID/cmdline), written over the
    memory of the original arguments (cut to its size; Linux)."""
    try:
        with open("/proc/self/stat", "rb") as stat:
            fields = stat.read().rsplit(b")", 1)[1].split()
        start, end = int(fields[45]), int(fields[46])      # arg_start, arg_end
    except (OSError, IndexError, ValueError):
        return
    room = end - start
    text = b"\0".join(a.encode(errors="replace") for a in argv)[:room - 1]
    ctypes.memmove(start, text.ljust(room, b"\0"), room)


def main() -> None:
    sock = socket.socket(fileno=int(sys.argv[1]))
    if not lifecycle.watch_parent():     # the launcher died while we started
        return
    set_title([sys.executable, "-m", "agentd.runtime.zygote"])
    # What every child imports, once here instead of once per child.
    import agentd.runtime.agent
    import agentd.runtime.cli  # noqa: F401
    serve(sock)


# -- the launcher's side ------------------------------------------------------------------

if __name__ == "__main__":
    try:
        main()
    except Exception as exc:   # the launcher falls back to exec; one line, no traceback
        print(f"agentd zygote: {type(exc).__name__}: {exc}", file=sys.stderr)
        sys.exit(1)
