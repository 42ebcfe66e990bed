"""The asyncio entry point shared by the agent and observer processes."""

from __future__ import annotations

import asyncio
import signal
import sys
from collections.abc import Awaitable, Callable

EXIT_SIGNAL = 130


def run_until_signal(main: Callable[[], Awaitable[int]], stopped: str) -> int:
    """Run `main()` in a new event loop; SIGINT/SIGTERM cancel it (its `finally` blocks
    close Zenoh entities and files), print `stopped` and give exit code 130."""

    async def runner() -> int:
        task = asyncio.current_task()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, task.cancel)
        try:
            return await main()
        except asyncio.CancelledError:
            print(stopped, file=sys.stderr)
            return EXIT_SIGNAL

    return asyncio.run(runner())
