"""How many puts of one size arrive, with Zenoh's low-latency transport or its default one
(BENCHMARKS.md, ninth pass: why agentd does not use the low-latency transport).

    python tools/lowlatency_loss.py [--lowlatency] [--links tcp|unix] [--count 200]
        SIZE [SIZE ...]

Two sessions in this process, agentd's session settings (peer mode, multicast scouting
off): one listens on a loopback TCP port or a Unix socket in a private temporary
directory, the other connects to it and puts COUNT payloads of SIZE bytes with
`CongestionControl.BLOCK`. Prints one JSON line per size: sent, received.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import threading
import time

import zenoh
from floor import LOWLATENCY  # tools/floor.py, beside this file

from agentd.runtime.launcher import free_loopback_endpoint
from agentd.runtime.zenoh_config import NetworkOptions, open_session

SETTLE_S = 1.0     # after the last put: time for the last payloads to arrive


def arrived(size: int, count: int, endpoint: str, tuning: str | None) -> int:
    listener = open_session(NetworkOptions(listen=(endpoint,), tuning=tuning))
    sender = open_session(NetworkOptions(connect=(endpoint,), tuning=tuning))
    got, lock = [0], threading.Lock()

    def count_one(_sample: zenoh.Sample) -> None:
        with lock:
            got[0] += 1

    sub = listener.declare_subscriber("lowlatency-loss/**", count_one)
    pub = sender.declare_publisher("lowlatency-loss/x",
                                   congestion_control=zenoh.CongestionControl.BLOCK)
    deadline = time.monotonic() + 10
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    payload = b"a" * size
    for _ in range(count):
        pub.put(payload)
    time.sleep(SETTLE_S)
    pub.undeclare()
    sub.undeclare()
    sender.close()
    listener.close()
    return got[0]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sizes", type=int, nargs="+", metavar="SIZE")
    p.add_argument("--lowlatency", action="store_true")
    p.add_argument("--links", choices=["tcp", "unix"], default="tcp")
    p.add_argument("--count", type=int, default=200)
    a = p.parse_args()
    tuning = LOWLATENCY if a.lowlatency else None
    for size in a.sizes:
        private = tempfile.mkdtemp(prefix="agentd-lowlatency-") if a.links == "unix" else None
        endpoint = (f"unixsock-stream/{private}/l.sock" if private
                    else free_loopback_endpoint())
        try:
            got = arrived(size, a.count, endpoint, tuning)
        finally:
            if private:
                shutil.rmtree(private, ignore_errors=True)
        print(json.dumps({"lowlatency": a.lowlatency, "links": a.links, "size": size,
                          "sent": a.count, "received": got}), flush=True)


if __name__ == "__main__":
    main()
