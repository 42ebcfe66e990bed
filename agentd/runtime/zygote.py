"""Children forked from a pre-imported template process (a "zygote"), so that each one
skips the interpreter start and the imports (~0.15 s of CPU per process, measured: most of
a child's start-up cost; on 2 cores 64 children spent ~5 of their ~7 s of start-up
importing the same modules).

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

import asyncio
import contextlib
import ctypes
import json
import os
import signal
import socket
import sys
import time
import traceback

from agentd.runtime import lifecycle

MAX_REQUEST = 1 << 20
TITLE_ROOM = 8192            # bytes of command line a forked child can show
PR_SET_CHILD_SUBREAPER = 36
REPARENT_WAIT_S = 5.0
SPAWN_TIMEOUT_S = 15.0       # a zygote that does not answer (stopped, hung): exec instead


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

def become_subreaper() -> bool:
    """Make this process (the launcher) the parent of orphaned descendants, so that the
    zygote's grandchildren are its children (Linux >= 3.4)."""
    return lifecycle.prctl(PR_SET_CHILD_SUBREAPER, 1)


class ForkedProcess:
    """The parts of asyncio.subprocess.Process the launcher uses, for a child the zygote
    forked (the launcher's own child: it reaps it)."""

    def __init__(self, pid: int, stdout: asyncio.StreamReader,
                 stderr: asyncio.StreamReader) -> None:
        self.pid, self.stdout, self.stderr = pid, stdout, stderr
        self.returncode: int | None = None
        loop = asyncio.get_running_loop()
        self._exited = loop.create_future()
        self._pidfd = os.pidfd_open(pid)
        loop.add_reader(self._pidfd, self._reap)
        self._reap()

    def _reap(self) -> None:
        try:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
        except ChildProcessError:             # not ours (cannot happen) or already reaped
            pid, status = self.pid, 255 << 8
        if pid == 0 or self.returncode is not None:
            return
        asyncio.get_running_loop().remove_reader(self._pidfd)
        os.close(self._pidfd)
        self.returncode = os.waitstatus_to_exitcode(status)
        self._exited.set_result(self.returncode)

    async def wait(self) -> int:
        return await asyncio.shield(self._exited)


class Zygote:
    """The launcher's handle on its zygote: `await spawn(argv, env)`."""

    def __init__(self, proc: asyncio.subprocess.Process, sock: socket.socket) -> None:
        self._proc, self._sock = proc, sock
        self._lock = asyncio.Lock()

    @classmethod
    async def start(cls, env: dict[str, str]) -> Zygote | None:
        """The zygote, or None where forking children cannot work here."""
        if not hasattr(os, "pidfd_open") or not become_subreaper():
            return None
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "agentd.runtime.zygote", str(theirs.fileno()),
                "-" * TITLE_ROOM, pass_fds=(theirs.fileno(),),
                stdin=asyncio.subprocess.DEVNULL, start_new_session=True, env=env)
        finally:
            theirs.close()
        ours.setblocking(False)
        return cls(proc, ours)

    async def spawn(self, argv: list[str], env: dict[str, str]) -> ForkedProcess:
        """Fork `python -m agentd ARGV` with this environment, stdout and stderr piped."""
        loop = asyncio.get_running_loop()
        async with self._lock:
            out_r, out_w = os.pipe()
            err_r, err_w = os.pipe()
            try:
                socket.send_fds(self._sock, [json.dumps({"argv": argv, "env": env}).encode()],
                                [out_w, err_w])
                try:
                    reply = await asyncio.wait_for(loop.sock_recv(self._sock, 4096),
                                                   SPAWN_TIMEOUT_S)
                except TimeoutError:
                    await self._kill()
                    raise OSError(f"no answer within {SPAWN_TIMEOUT_S:g} s (stopped?)")\
                        from None
                message = json.loads(reply) if reply else {}
                pid = message.get("spawned")
                if not isinstance(pid, int):
                    raise OSError(message.get("error", "the zygote is gone"))
            except (OSError, ValueError) as exc:
                os.close(out_r)
                os.close(err_r)
                raise OSError(str(exc) or "the zygote is gone") from None
            finally:
                os.close(out_w)
                os.close(err_w)
            streams = []
            for fd in (out_r, err_r):
                reader = asyncio.StreamReader(limit=1 << 16)
                await loop.connect_read_pipe(lambda r=reader: asyncio.StreamReaderProtocol(r),
                                             os.fdopen(fd, "rb", buffering=0))
                streams.append(reader)
            return ForkedProcess(pid, *streams)

    async def _kill(self) -> None:
        """Kill a zygote that does not answer, and a child it forked too late to say so."""
        if self._proc.returncode is None:
            self._proc.kill()
            await self._proc.wait()
        try:
            late = json.loads(self._sock.recv(4096)).get("spawned")
        except (OSError, ValueError, AttributeError):
            return
        if isinstance(late, int):
            with contextlib.suppress(ProcessLookupError):
                os.kill(late, signal.SIGKILL)

    async def close(self) -> None:
        """Stop the zygote (its children do not depend on it)."""
        self._sock.close()
        try:
            await asyncio.wait_for(self._proc.wait(), 5.0)
        except TimeoutError:
            self._proc.kill()
            await self._proc.wait()


if __name__ == "__main__":
    try:
        main()
    except Exception as exc:   # the launcher falls back to exec; one line, no traceback
        print(f"agentd zygote: {type(exc).__name__}: {exc}", file=sys.stderr)
        sys.exit(1)
