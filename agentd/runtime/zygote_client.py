"""The launcher's side of the zygote (agentd.runtime.zygote): start it, ask it to fork the
child of a ChildSpec, and hold the forked child as a process. The zygote's server side
imports what children run; this side does not, so neither does the launcher."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import sys

from agentd.runtime import lifecycle
from agentd.runtime.child import ChildSpec, encode

MAX_REQUEST = 1 << 20
TITLE_ROOM = 8192            # bytes of command line a forked child can show
PR_SET_CHILD_SUBREAPER = 36
REPARENT_WAIT_S = 5.0
SPAWN_TIMEOUT_S = 15.0       # a zygote that does not answer (stopped, hung): exec instead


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

    async def spawn(self, spec: ChildSpec, env: dict[str, str]) -> ForkedProcess:
        """Fork the child of this spec with this environment, stdout and stderr piped."""
        loop = asyncio.get_running_loop()
        async with self._lock:
            out_r, out_w = os.pipe()
            err_r, err_w = os.pipe()
            try:
                request = json.dumps({"spec": encode(spec), "env": env}).encode()
                socket.send_fds(self._sock, [request], [out_w, err_w])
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
