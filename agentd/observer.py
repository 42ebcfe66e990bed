"""The observer: the only process that subscribes with a wildcard. It records every
telemetry batch of every agent into an .rrd file, in columns, and confirms each agent's
completeness with a `recorded` liveliness token so agents may close their sessions.

Agents never wait for it during the run (telemetry uses congestion control DROP); a batch
it missed is fetched from the agent's history queryable once the agent is done.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from dataclasses import dataclass, field

from agentd import recording, wire
from agentd.presence import Presence, post
from agentd.process import run_until_signal
from agentd.topology import Topology
from agentd.zconfig import NetworkOptions, open_session

EXIT_OK, EXIT_INCOMPLETE = 0, 6


@dataclass(frozen=True)
class ObserverOptions:
    run_id: str
    path: str
    flush_interval: float = 1.0
    end_timeout: float = 60.0    # after all agents are done, longest wait for missing data
    start_timeout: float = 60.0


@dataclass
class AgentRecord:
    batches: set[int] = field(default_factory=set)
    final_state: dict | None = None
    dropped: int = 0
    requested: bool = False
    confirmed: bool = False


class Observer:
    def __init__(self, topo: Topology, opts: ObserverOptions, net: NetworkOptions) -> None:
        self.topo, self.opts, self.net = topo, opts, net
        s = topo.settings
        self.expected = -(-(s.n_steps + 1) // s.telemetry_batch)   # batches per agent
        self.agents = {a.id: AgentRecord() for a in topo.agents}
        self.bad_messages = 0
        self.scalars = 0
        self.tokens: list = []

    def _on_batch(self, payload: bytes) -> None:
        try:
            batch = wire.decode_telemetry(payload)
        except wire.WireError:
            self.bad_messages += 1
            return
        rec = self.agents.get(batch.agent)
        s = self.topo.settings
        if rec is None or batch.first % s.telemetry_batch:
            self.bad_messages += 1
            return
        k = batch.first // s.telemetry_batch
        if k in rec.batches:
            return                                  # duplicate (a replay raced the original)
        rec.batches.add(k)
        rec.dropped = max(rec.dropped, batch.dropped)
        if batch.final:
            c = batch.columns
            rec.final_state = {"x": c["x"][-1], "v": c["v"][-1], "zeta": c["zeta"][-1],
                               "theta_hat": list(batch.theta_hat[-batch.n_params:])}
        self.scalars += recording.log_batch(self.rec, self.topo, batch)
        self._confirm(batch.agent)

    def _confirm(self, agent_id: str) -> None:
        rec = self.agents[agent_id]
        if not rec.confirmed and len(rec.batches) == self.expected:
            rec.confirmed = True
            self.tokens.append(self.session.liveliness().declare_token(
                wire.recorded_key(self.opts.run_id, agent_id)))

    def _on_change(self, key: str, alive: bool) -> None:
        """An agent declared `done`: fetch whatever of its telemetry we missed."""
        for agent_id, rec in self.agents.items():
            if alive and key == wire.done_key(self.opts.run_id, agent_id):
                missing = sorted(set(range(self.expected)) - rec.batches)
                if missing and not rec.requested:
                    rec.requested = True
                    self._request(agent_id, missing)

    def _request(self, agent_id: str, batches: list[int]) -> None:
        key = wire.history_key(self.opts.run_id, agent_id)
        for start in range(0, len(batches), 200):
            part = ",".join(map(str, batches[start:start + 200]))
            self.session.get(f"{key}?batch={part}",
                             lambda reply: reply.ok is not None and post(
                                 self.loop, self._on_batch, reply.ok.payload.to_bytes()),
                             timeout=10.0)

    async def run(self) -> int:
        self.loop = asyncio.get_running_loop()
        run = self.opts.run_id
        self.rec = recording.open_recording(self.opts.path, self.topo, run)
        self.session = open_session(self.net)
        sub = self.session.declare_subscriber(
            wire.telemetry_wildcard(run),
            lambda sample: post(self.loop, self._on_batch, sample.payload.to_bytes()))
        alive = [wire.alive_key(run, a) for a in self.agents]
        done = [wire.done_key(run, a) for a in self.agents]
        presence = Presence(self.session, self.loop, alive + done, self._on_change)
        self.tokens.append(self.session.liveliness().declare_token(wire.observer_alive_key(run)))
        t0 = time.perf_counter()
        try:
            ok = await presence.wait_until(lambda: set(alive) <= presence.seen,
                                           self.opts.start_timeout, poll=self._tick)
            if ok:
                # Until every agent is recorded completely or has gone away.
                await presence.wait_until(
                    lambda: all(r.confirmed or wire.alive_key(run, a) not in presence.present
                                for a, r in self.agents.items()),
                    float("inf"), poll=self._tick)
                # Keep `recorded` tokens up until the agents have seen them and left.
                await presence.wait_until(lambda: not set(alive) & presence.present,
                                          self.opts.end_timeout, poll=self._tick)
        finally:
            presence.close()
            sub.undeclare()
            for token in self.tokens:
                token.undeclare()
            self.session.close()
            self.rec.flush()
            self.rec.disconnect()
            self._report(time.perf_counter() - t0)
        complete = all(r.confirmed for r in self.agents.values())
        if not complete:
            print(f"observer: recording incomplete: {self._missing()}", file=sys.stderr)
        return EXIT_OK if complete else EXIT_INCOMPLETE

    def _tick(self) -> None:
        now = time.monotonic()
        if now >= getattr(self, "_next_flush", 0.0):
            self.rec.flush(timeout_sec=5.0)
            self._next_flush = now + self.opts.flush_interval

    def _missing(self) -> dict[str, int]:
        return {a: self.expected - len(r.batches) for a, r in self.agents.items()
                if not r.confirmed}

    def _report(self, wall: float) -> None:
        print(json.dumps({
            "event": "recorded", "path": self.opts.path, "scalars": self.scalars,
            "wall_s": wall, "bad_messages": self.bad_messages, "missing_batches": self._missing(),
            "agents": {a: {"final": r.final_state, "dropped": r.dropped,
                           "batches": len(r.batches)} for a, r in self.agents.items()},
        }), flush=True)


def main(topo: Topology, opts: ObserverOptions, net: NetworkOptions) -> int:
    return run_until_signal(lambda: Observer(topo, opts, net).run(),
                            "observer: stopped by signal; recording closed")
