"""A TCP relay that delays every chunk by delay +- jitter milliseconds, keeping byte order.

    python tools/delay_relay.py --listen 10.200.1.1:17447 --to 127.0.0.1:7447 --delay 5 --jitter 2

This kernel has no `tc netem`; the LAN tests put this relay between network namespaces to
emulate link latency. It prints "ready" once listening.
"""

from __future__ import annotations

import argparse
import asyncio
import random
import time


async def pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: float,
               jitter: float, rng: random.Random) -> None:
    queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

    async def deliver() -> None:
        while True:
            due, chunk = await queue.get()
            if not chunk:
                break
            wait = due - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(chunk)
            await writer.drain()
        writer.close()

    sender = asyncio.create_task(deliver())
    last_due = 0.0
    try:
        while chunk := await reader.read(65536):
            # Each chunk leaves no earlier than the one before it: TCP order is kept.
            last_due = max(last_due, time.monotonic() + delay + rng.uniform(-jitter, jitter))
            queue.put_nowait((last_due, chunk))
    except ConnectionError:
        pass
    queue.put_nowait((0.0, b""))
    await sender


async def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--listen", required=True, help="host:port")
    p.add_argument("--to", required=True, help="host:port")
    p.add_argument("--delay", type=float, default=5.0, help="ms")
    p.add_argument("--jitter", type=float, default=2.0, help="ms")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    rng = random.Random(a.seed)
    to_host, to_port = a.to.rsplit(":", 1)

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_reader, up_writer = await asyncio.open_connection(to_host, int(to_port))
        except OSError:
            writer.close()
            return
        await asyncio.gather(pump(reader, up_writer, a.delay / 1e3, a.jitter / 1e3, rng),
                             pump(up_reader, writer, a.delay / 1e3, a.jitter / 1e3, rng),
                             return_exceptions=True)

    host, port = a.listen.rsplit(":", 1)
    server = await asyncio.start_server(handle, host, int(port))
    print("ready", flush=True)
    async with server:
        await server.serve_forever()


if __name__ == "__main__":
    asyncio.run(main())
