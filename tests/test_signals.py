"""Signals at either end of a process's event loop, in real child processes (no Zenoh):
none lost before the loop starts, none turned into a traceback or another exit code after
the program has decided how it ends (seen in CI: `OSError: [Errno 9]` in asyncio's
`_sighandler_noop` when the launcher's SIGTERM met an agent that was ending on its own)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

STORM_AFTER_THE_END = """
    import os, signal, sys, threading, time
    from agentd.runtime.lifecycle import run_process

    def storm():
        while True:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.0001)

    async def main():
        # The storm starts as main() returns: every SIGTERM arrives after the exit code is
        # decided, through the loop's shutdown and close, and after it.
        threading.Thread(target=storm, daemon=True).start()
        return 7

    code = run_process(main, "stopped by signal")
    time.sleep(0.2)                  # more signals with no event loop at all
    print("exit code", code, flush=True)
    sys.exit(code)
"""

BEFORE_AND_AFTER = """
    import asyncio, os, signal
    from agentd.runtime.signals import SignalBridge

    bridge = SignalBridge([signal.SIGUSR1])
    os.kill(os.getpid(), signal.SIGUSR1)          # before any loop exists

    async def main():
        got = asyncio.Event()
        with bridge.attached(asyncio.get_running_loop(), lambda signum: got.set()):
            await asyncio.wait_for(got.wait(), 5)
            got.clear()
            os.kill(os.getpid(), signal.SIGUSR1)  # while attached
            await asyncio.wait_for(got.wait(), 5)
        return "delivered twice"

    print(asyncio.run(main()), flush=True)
    os.kill(os.getpid(), signal.SIGUSR1)          # after: absorbed, the process goes on
    print("received", bridge.received[signal.SIGUSR1], flush=True)
"""


def run_script(source: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(source)],
                          capture_output=True, text=True, timeout=60)


def test_signals_after_the_program_has_ended_change_nothing():
    for _ in range(5):
        result = run_script(STORM_AFTER_THE_END)
        assert result.returncode == 7, (result.returncode, result.stderr)
        assert result.stderr == "", result.stderr
        assert result.stdout == "exit code 7\n"


def test_a_signal_before_the_loop_is_delivered_and_one_after_it_is_absorbed():
    result = run_script(BEFORE_AND_AFTER)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    assert result.stdout.splitlines() == ["delivered twice", "received 3"]
