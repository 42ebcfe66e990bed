"""Process lifecycle shared by the agent and observer processes: the asyncio entry point,
signals, parent death, a worker thread owned by a task, and output that never raises.

Every path ends the same way: the main task is cancelled (SIGINT, SIGTERM, the launcher's
death) or returns, its `with`/`finally` blocks undeclare Zenoh entities and close files, and
the process exits with a code; no traceback.
"""

from __future__ import annotations

import asyncio
import ctypes
import json
import os
import signal
import sys
import threading
from collections.abc import Awaitable, Callable

from agentd.runtime.exit_codes import ExitCode
from agentd.runtime.placement import pin_self
from agentd.runtime.signals import SignalBridge

EXIT_SIGNAL = ExitCode.INTERRUPTED
PARENT_ENV = "AGENTD_PARENT_PID"   # set by the launcher for its children
PR_SET_PDEATHSIG = 1
PR_SET_NAME = 15
PARENT_DEATH_SIGNAL = signal.SIGHUP


def emit(event: str, **fields: object) -> None:
    """One JSON event line on stdout (read by the launcher); lost if nobody reads."""
    try:
        print(json.dumps({"event": event, **fields}), flush=True)
    except (OSError, ValueError):
        pass


def say(text: str, end: str = "\n") -> None:
    """One line for humans on stderr; lost if nobody reads."""
    try:
        print(text, end=end, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def show(text: str) -> None:
    """One line of a result for humans on stdout; lost if nobody reads."""
    try:
        print(text, flush=True)
    except (OSError, ValueError):
        pass


def _silence_output() -> None:
    """The reader of our pipes is gone: write nothing more there (no BrokenPipeError)."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    for fd in (1, 2):
        os.dup2(devnull, fd)
    os.close(devnull)


def name_thread(name: str) -> None:
    """The calling thread's name as the kernel shows it (/proc, ps, top; 15 bytes)."""
    prctl(PR_SET_NAME, name.encode()[:15])


def prctl(option: int, value: int | bytes) -> bool:
    """Linux prctl(2) with one argument; False where it is missing or refused."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(option, value, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def watch_parent() -> bool:
    """Ask the kernel for PARENT_DEATH_SIGNAL when the launcher dies (Linux); False if it
    has died already."""
    expected = os.environ.get(PARENT_ENV)
    if expected is None:
        return True
    prctl(PR_SET_PDEATHSIG, int(PARENT_DEATH_SIGNAL))
    return str(os.getppid()) == expected


def run_process(main: Callable[[], Awaitable[int]], stopped: str) -> int:
    """Run `main()` in a new event loop. SIGINT/SIGTERM or the parent's death cancel it;
    then print `stopped` (unless the parent is gone) and give exit code 130. A signal after
    `main()` has returned changes nothing (see signals.py)."""

    pin_self()
    signals = SignalBridge((signal.SIGINT, signal.SIGTERM, PARENT_DEATH_SIGNAL))

    async def runner() -> int:
        task = asyncio.current_task()
        orphaned = []

        def on_signal(signum: int) -> None:
            if signum == PARENT_DEATH_SIGNAL and not orphaned:
                orphaned.append(True)
                _silence_output()
            task.cancel()

        with signals.attached(asyncio.get_running_loop(), on_signal):
            if not watch_parent():
                on_signal(PARENT_DEATH_SIGNAL)
            try:
                return await main()
            except asyncio.CancelledError:
                if not orphaned:
                    say(stopped)
                return EXIT_SIGNAL

    return asyncio.run(runner())


async def run_thread(body: Callable[[], None], name: str, stop: Callable[[], None]) -> None:
    """Run `body` in a worker thread owned by the calling task. If the task is cancelled,
    `stop()` asks the body to return, and the task still waits for the thread to end before
    the cancellation goes on, so nothing outlives its owner. The body's exception is raised
    here."""
    loop = asyncio.get_running_loop()
    finished = loop.create_future()
    failure: list[BaseException] = []

    def wrapper() -> None:
        try:
            body()
        except BaseException as exc:  # handed to the owner
            failure.append(exc)
        finally:
            try:
                loop.call_soon_threadsafe(lambda: finished.done() or finished.set_result(None))
            except RuntimeError:      # the loop is gone (cannot happen while we wait)
                pass

    thread = threading.Thread(target=wrapper, name=name, daemon=True)
    thread.start()
    try:
        await asyncio.shield(finished)
    except asyncio.CancelledError:
        stop()
        await _wait_through_cancellation(finished, STOP_WAIT_S)
        raise
    thread.join()
    if failure:
        raise failure[0]


STOP_WAIT_S = 5.0   # a worker blocked in Zenoh beyond this is left behind (daemon thread)


async def _wait_through_cancellation(future: asyncio.Future, timeout: float) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not future.done() and loop.time() < deadline:
        try:
            await asyncio.wait([future], timeout=deadline - loop.time())
        except asyncio.CancelledError:
            continue
