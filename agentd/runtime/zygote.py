"""Children forked from a pre-imported template process (a "zygote"), so that each one
skips the interpreter start and the imports, most of a child's start-up cost.

The launcher starts one zygote (`python -m agentd.runtime.zygote FD PADDING`) per run,
connected by an unnamed socket pair (no path: nobody else can reach it). The zygote imports
what a child needs but opens no Zenoh session and starts no thread, so a fork of it is a
clean, single-threaded copy. Per request (a ChildSpec, the environment, and the child's stdout
and stderr pipes as file descriptors) it forks twice: the grandchild is re-parented to the
launcher (a child subreaper), becomes a session leader, takes the pipes as fds 1 and 2,
shows the spec's exec command line (written over the zygote's PADDING) and runs
`agentd.runtime.child.run_child(spec)`, exactly as that command line would. So every
child is the launcher's own child, as with exec: the launcher waits for it, and it gets the
parent-death signal when the launcher dies; the zygote is needed only to start children.
It exits when the launcher closes the socket or dies. `launch --spawn exec` starts
children the plain way.

Before each fork the zygote loads the spec's topology (no thread, no session, no output),
so every child inherits the validated file instead of parsing it again; it keeps the last
one and loads again only when the file's bytes or the spec's overrides differ. A file it
cannot load is left to the child to report.
"""

from __future__ import annotations

import ctypes
import json
import os
import socket
import sys
import time
import traceback

from agentd.core.spec import Topology
from agentd.runtime import lifecycle
from agentd.runtime.child import ChildSpec, decode, load_topology
from agentd.runtime.zygote_client import MAX_REQUEST, REPARENT_WAIT_S

# -- the zygote process -------------------------------------------------------------------

class TopologyCache:
    """The topology of the last spec, loaded again only if the file or the overrides
    changed (a restarted child after the file was edited gets the new one, or its error)."""

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._topo: Topology | None = None

    def get(self, spec: ChildSpec) -> Topology | None:
        try:
            with open(spec.topology, "rb") as fh:
                key = (spec.topology, fh.read(), spec.sets, spec.changes, spec.limits)
        except OSError:
            return None
        if key != self._key:
            self._key, self._topo = key, None
            try:
                self._topo = load_topology(spec)
            except Exception:                # the child reports it, one line per problem
                self._key = None
        return self._topo


def serve(sock: socket.socket) -> None:
    """Fork a child per request until the launcher closes its end."""
    topologies = TopologyCache()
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
        try:
            request = json.loads(data)
            spec = decode(request["spec"])
            env = dict(request["env"])
        except (ValueError, KeyError, TypeError) as exc:
            for fd in fds:
                os.close(fd)
            sock.send(json.dumps({"error": f"bad request: {exc}"}).encode())
            continue
        topo = topologies.get(spec)         # parsed once for every child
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
                    _child(sock, fds, spec, topo, env, me)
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


def _child(sock: socket.socket, fds: list[int], spec: ChildSpec, topo: Topology | None,
           env: dict[str, str], middle: int) -> None:
    """In the grandchild: become the spec's child process, a child of the launcher; never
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
        argv = spec.argv()
        set_title(argv)
        sys.argv = [sys.argv[0], *argv[3:]]
        from agentd.runtime.child import run_child
        code = run_child(spec, topo)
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
    import agentd.runtime.observer  # noqa: F401
    serve(sock)


if __name__ == "__main__":
    try:
        main()
    except Exception as exc:   # the launcher falls back to exec; one line, no traceback
        print(f"agentd zygote: {type(exc).__name__}: {exc}", file=sys.stderr)
        sys.exit(1)
