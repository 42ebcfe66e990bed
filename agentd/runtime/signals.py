"""Signals handed to an asyncio program as callbacks in its event loop, with none lost before
the loop starts and none mishandled after the program has decided how it ends.

asyncio's own `loop.add_signal_handler` routes signals through the loop's self-pipe, and
`loop.close()` closes that pipe *before* it removes the handlers: a signal in between is
written to a closed descriptor and Python prints a traceback (`OSError: [Errno 9]` in
`_sighandler_noop`; seen in CI when the launcher's SIGTERM met an agent that was ending on
its own). After the loop, the default actions are back: a late SIGINT raises
KeyboardInterrupt, a late SIGTERM kills the process with another exit code.

Here the Python-level handlers are installed once, before the loop exists, and stay until
the process exits. While a loop is attached, a signal wakes it through a socket owned here
(`signal.set_wakeup_fd`) and runs the callback in the loop; the socket is detached from the
signal machinery before the loop ends and is never closed, so no signal can write to a
closed descriptor. A signal before the loop is attached is delivered when it is; one after
it is detached is recorded and otherwise absorbed.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import signal
import socket
from collections.abc import Callable, Iterable, Iterator


class SignalBridge:
    """Install with the signals to catch (main thread only); then `attached(loop, callback)`
    around the program's main coroutine."""

    def __init__(self, signals: Iterable[int]) -> None:
        self.received: collections.Counter[int] = collections.Counter()
        self._undelivered: dict[int, None] = {}      # each signal once, in order of arrival
        self._ended = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._callback: Callable[[int], None] | None = None
        self._wake_reader, self._wake_writer = socket.socketpair()
        for sock in (self._wake_reader, self._wake_writer):
            sock.setblocking(False)
        for sig in signals:
            signal.signal(sig, self._handler)

    def _handler(self, signum: int, _frame: object) -> None:
        # A Python-level handler runs in the main thread between bytecodes; the loop call
        # is what makes the callback run as an ordinary loop callback.
        self.received[signum] += 1
        loop, callback = self._loop, self._callback
        if loop is None or callback is None:
            if not self._ended:
                self._undelivered[signum] = None
            return
        with contextlib.suppress(RuntimeError):           # the loop is closing
            loop.call_soon_threadsafe(callback, signum)

    def _drain(self) -> None:
        with contextlib.suppress(OSError):
            while self._wake_reader.recv(4096):
                pass

    @contextlib.contextmanager
    def attached(self, loop: asyncio.AbstractEventLoop,
                 callback: Callable[[int], None]) -> Iterator[None]:
        """Deliver signals to `callback` in `loop` for the duration of the block, starting
        with any received before it."""
        loop.add_reader(self._wake_reader.fileno(), self._drain)
        signal.set_wakeup_fd(self._wake_writer.fileno(), warn_on_full_buffer=False)
        self._loop, self._callback = loop, callback
        for signum in self._undelivered:
            loop.call_soon(callback, signum)
        self._undelivered.clear()
        try:
            yield
        finally:
            self._loop = self._callback = None
            self._ended = True                # the program has decided how it ends
            signal.set_wakeup_fd(-1)
            loop.remove_reader(self._wake_reader.fileno())
