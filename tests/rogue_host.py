"""A rogue Zenoh host for the security tests: connects to one explicit endpoint (loopback
or a test's network namespace only; multicast off), optionally with a certificate, and
impersonates agents and the observer of a run. Bounded: at most --count messages, at most
--seconds of wall time. Prints one JSON line: whether it connected and what it sent.

    python tests/rogue_host.py --connect tls/10.200.0.1:7447 --ca keys/ca.pem \
        [--cert keys/beta.pem --key keys/beta.key] --run-id RUN --agents 1,2 --observer
"""

from __future__ import annotations

import argparse
import json
import time
from array import array

import zenoh

from agentd.core.samples import TelemetryBatch
from agentd.formats import wire


def config(args: argparse.Namespace) -> zenoh.Config:
    c = zenoh.Config()

    def put(key: str, value: object) -> None:
        c.insert_json5(key, json.dumps(value))
    put("mode", "client")
    put("scouting/multicast/enabled", False)
    put("scouting/gossip/enabled", False)
    put("connect/endpoints", [args.connect])
    put("listen/endpoints", [])
    put("connect/timeout_ms", int(args.connect_timeout * 1000))
    tls = {"root_ca_certificate": args.ca, "verify_name_on_connect": False}
    if args.cert:
        tls.update(connect_certificate=args.cert, connect_private_key=args.key,
                   enable_mtls=True)
    put("transport/link/tls", tls)
    return c


# The columns of a first-order agent of the paper's law with one estimate.
COLUMNS = ("t", "x", "z", "zeta", "n_zeta", "u", "theta_hat")


def forged_batch(agent: str, first: int, count: int, final: bool) -> TelemetryBatch:
    columns = {name: array("d", [99.0] * count) for name in COLUMNS}
    return TelemetryBatch(agent, first, count, final, 0, columns)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--connect", required=True)
    p.add_argument("--ca", required=True)
    p.add_argument("--cert")
    p.add_argument("--key")
    p.add_argument("--run-id", required=True)
    p.add_argument("--agents", default="")
    p.add_argument("--observer", action="store_true", help="also pose as the recorder")
    p.add_argument("--count", type=int, default=5000)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--connect-timeout", type=float, default=5.0)
    p.add_argument("--batch", type=int, default=100)
    args = p.parse_args()
    agents = [a for a in args.agents.split(",") if a]
    run = args.run_id
    try:
        session = zenoh.open(config(args))
    except Exception as exc:            # refused: no certificate, not TLS, nobody there
        print(json.dumps({"connected": False, "error": str(exc)[:300]}), flush=True)
        return
    sent = 0
    entities = []
    try:
        print(json.dumps({"connected": True, "routers": len(list(session.info.routers_zid()))}),
              flush=True)
        tokens = []
        for a in agents:
            tokens.append(session.liveliness().declare_token(wire.alive_key(run, a)))
            tokens.append(session.liveliness().declare_token(wire.done_key(run, a)))
            if args.observer:
                tokens.append(session.liveliness().declare_token(wire.recorded_key(run, a)))
        if args.observer:
            tokens.append(session.liveliness().declare_token(wire.observer_alive_key(run)))
        entities += tokens

        def forged_window(query: zenoh.Query, agent: str) -> None:
            first, count = wire.window_request(query.parameters)
            for tag in range(first, first + min(count, 8)):
                query.reply(f"{wire.window_key(run, agent)}/{tag}",
                            wire.encode_stage(agent, tag // 4, tag % 4, 99.0, 0.0))

        for a in agents:
            entities.append(session.declare_queryable(
                wire.window_key(run, a) + "/**", lambda q, a=a: forged_window(q, a)))
        pubs = {a: (session.declare_publisher(wire.stage_key(run, a)),
                    session.declare_publisher(wire.telemetry_key(run, a))) for a in agents}
        entities += [p for pair in pubs.values() for p in pair]
        deadline = time.monotonic() + args.seconds
        k = 0
        while agents and sent < args.count and time.monotonic() < deadline:
            for a, (stage, telemetry) in pubs.items():
                step = k % 400
                stage.put(wire.encode_stage(a, step, k % 4, 99.0, 0.0))
                if k % 20 == 0:
                    first = (k // 20 % 10) * args.batch
                    telemetry.put(wire.encode_telemetry(forged_batch(a, first, args.batch,
                                                                     False)))
                sent += 1
            k += 1
            if k % 10 == 0:
                time.sleep(0.001)        # a flood, yet bounded by --count and --seconds
        if not agents:
            time.sleep(min(args.seconds, 5.0))
    finally:
        for e in reversed(entities):
            e.undeclare()
        session.close()
    print(json.dumps({"connected": True, "sent": sent}), flush=True)


if __name__ == "__main__":
    main()
