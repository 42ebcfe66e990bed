"""The observer: the only process that subscribes with a wildcard. It records every
telemetry batch of every agent into an .rrd file, in columns, and confirms each agent's
completeness with a `recorded` liveliness token so agents may close their sessions.

Agents never wait for it during the run (telemetry uses congestion control DROP). Batches
arrive in a ring channel polled by the control plane (a burst never blocks Zenoh); a batch
it missed (dropped, evicted, or sent while the observer was paused) is asked for again from
the agent's history queryable, once a second, until every batch is in.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from dataclasses import dataclass, field

import zenoh

from agentd.core.samples import batch_count, batch_index
from agentd.core.spec import Topology
from agentd.formats import wire
from agentd.runtime.lifecycle import emit, run_process, say
from agentd.runtime.presence import Presence
from agentd.runtime.zenoh_config import NetworkOptions, open_session

EXIT_OK, EXIT_INCOMPLETE = 0, 6
RING_CAPACITY = 4096          # telemetry batches held between two polls
ASK_AGAIN_S = 1.0             # how often missing batches are asked for
MERGE_TIMEOUT_S = 120.0
HISTORY_TIMEOUT_S = 5.0
GONE_AFTER_S = 12.0           # an agent absent this long has left (Zenoh's lease is ~10 s)
DRAIN_BUDGET_S = 0.2          # recording per tick, at most (the tick also beats every 0.5 s)
FLUSH_TIMEOUT_S = 1.0         # a periodic flush waits this long at most (the data stays queued)


@dataclass(frozen=True)
class ObserverOptions:
    run_id: str
    path: str
    flush_interval: float = 1.0
    end_timeout: float = 60.0    # after all agents are done, longest wait for missing data
    start_timeout: float = 60.0
    resume: bool = False         # a restarted observer: keep the segments written so far


@dataclass
class AgentRecord:
    batches: set[int] = field(default_factory=set)
    final_state: dict | None = None
    dropped: int = 0
    confirmed: bool = False
    done: bool = False


class Observer:
    def __init__(self, topo: Topology, opts: ObserverOptions, net: NetworkOptions) -> None:
        self.topo, self.opts, self.net = topo, opts, net
        s = topo.settings
        self.expected = batch_count(s.n_steps, s.telemetry_batch)
        self.agents = {a.id: AgentRecord() for a in topo.agents}
        self.bad_messages = 0
        self.scalars = 0
        self.tokens: list = []
        self.asked = 0
        self._replies: list = []              # (deadline, reply channel) of history queries
        self.rec = None                       # the Rerun stream, once open

    def _on_batch(self, payload: bytes) -> None:
        try:
            batch = wire.decode_telemetry(payload)
        except wire.WireError:
            self.bad_messages += 1
            return
        rec = self.agents.get(batch.agent)
        k = batch_index(batch.first, self.topo.settings.telemetry_batch)
        if rec is None or k is None or k >= self.expected:
            self.bad_messages += 1
            return
        if k in rec.batches:
            return                                  # duplicate (a replay raced the original)
        rec.batches.add(k)
        rec.dropped = max(rec.dropped, batch.dropped)
        if batch.final:
            c = batch.columns
            rec.final_state = {"x": c["x"][-1], "v": c["v"][-1], "zeta": c["zeta"][-1],
                               "theta_hat": list(batch.theta_hat[-batch.n_params:])}
        self.scalars += self._layout.log_batch(self.rec, self.topo, batch, self.present)
        self._confirm(batch.agent)

    def _confirm(self, agent_id: str) -> None:
        rec = self.agents[agent_id]
        if not rec.confirmed and len(rec.batches) == self.expected:
            rec.confirmed = True
            self.tokens.append(self.session.liveliness().declare_token(
                wire.recorded_key(self.opts.run_id, agent_id)))

    def _on_change(self, key: str, alive: bool) -> None:
        for agent_id, rec in self.agents.items():
            if alive and key == wire.done_key(self.opts.run_id, agent_id):
                rec.done = True

    def _missing_batches(self, rec: AgentRecord) -> list[int]:
        """Batches that should have arrived: below the newest one seen, or all once done."""
        if rec.confirmed:
            return []
        top = self.expected if rec.done else max(rec.batches, default=-1)
        return [k for k in range(top) if k not in rec.batches]

    def _ask_again(self) -> None:
        for agent_id, rec in self.agents.items():
            missing = self._missing_batches(rec)
            if not missing:
                continue
            self.asked += 1
            key = wire.history_key(self.opts.run_id, agent_id)
            self._replies.append((time.monotonic() + HISTORY_TIMEOUT_S + 1.0, self.session.get(
                f"{key}/**?{wire.history_parameters(missing)}",
                # FIFO: a ring drops what it holds when the query ends. Honest replies
                # are at most MAX_PER_QUERY and are drained every 10 ms.
                zenoh.handlers.FifoChannel(4 * wire.MAX_PER_QUERY),
                consolidation=zenoh.ConsolidationMode.NONE, timeout=HISTORY_TIMEOUT_S)))

    def _take_replies(self, budget_end: float) -> None:
        """Replies to our history queries, polled (no Python code on Zenoh's threads), until
        `budget_end` (monotonic); the rest wait for the next tick."""
        now, keep = time.monotonic(), []
        for until, replies in self._replies:
            try:
                while (time.monotonic() < budget_end
                       and (reply := replies.try_recv()) is not None):
                    if reply.ok is not None:
                        self._on_batch(reply.ok.payload.to_bytes())
            except zenoh.ZError:             # the query is over and its channel gone
                continue
            if now < until:
                keep.append((until, replies))
        self._replies = keep

    def _drain(self, budget_s: float = DRAIN_BUDGET_S) -> None:
        """Record what has arrived, for at most `budget_s`: batches that come in faster
        than they are recorded (a backlog after a restart, a starved CPU) wait in the ring
        for the next tick instead of keeping the tick, and the launcher's sign of life,
        from coming round."""
        until = time.monotonic() + budget_s
        while time.monotonic() < until and (sample := self.telemetry.try_recv()) is not None:
            self._on_batch(sample.payload.to_bytes())
        self._take_replies(until)

    async def _tick(self) -> None:
        """Record what arrived, flush, ask again for what is missing."""
        loop = asyncio.get_running_loop()
        next_flush = next_ask = next_beat = loop.time()
        while True:
            self._drain()
            now = loop.time()
            if now >= next_beat:                 # the launcher's sign of life
                emit("progress", id="observer", step=sum(len(r.batches)
                                                         for r in self.agents.values()))
                next_beat = now + 0.5
            if now >= next_flush:                # short: a slow disk must not look hung
                self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
                next_flush = now + self.opts.flush_interval
            if now >= next_ask:
                self._ask_again()
                next_ask = now + ASK_AGAIN_S
            await asyncio.sleep(0.01)

    async def _observe(self, presence: Presence) -> None:
        run = self.opts.run_id
        alive = [wire.alive_key(run, a) for a in self.agents]
        ok = await presence.wait_until(lambda: set(alive) <= presence.seen,
                                       self.opts.start_timeout)
        if not ok:
            return
        # Until every agent is recorded completely or has gone away for good: absent for
        # longer than a Zenoh lease (a pause of ours, or of the network, looks like a
        # departure of everybody until the links are back).
        await presence.wait_until(
            lambda: all(r.confirmed or presence.gone_for(wire.alive_key(run, a)) > GONE_AFTER_S
                        for a, r in self.agents.items()), float("inf"), poll=lambda: None)
        # Keep `recorded` tokens up until the agents have seen them and left.
        await presence.wait_until(lambda: not set(alive) & presence.present,
                                  self.opts.end_timeout)

    async def run(self) -> int:
        run = self.opts.run_id
        t0 = time.perf_counter()
        try:
            with contextlib.ExitStack() as stack:
                self.session = open_session(self.net)
                stack.callback(self.session.close)
                self.telemetry = self.session.declare_subscriber(
                    wire.telemetry_wildcard(run), zenoh.handlers.RingChannel(RING_CAPACITY))
                stack.callback(self.telemetry.undeclare)
                keys = [wire.alive_key(run, a) for a in self.agents]
                keys += [wire.done_key(run, a) for a in self.agents]
                presence = Presence(self.session, keys, self._on_change)
                stack.callback(presence.close)
                stack.callback(lambda: [t.undeclare() for t in self.tokens])
                # Alive before the recording is open: importing Rerun takes ~0.5 s, which
                # the agents would otherwise spend waiting at their start barrier. What
                # they publish meanwhile waits in the ring channel (RING_CAPACITY batches;
                # anything beyond is asked for again from their history).
                self.tokens.append(self.session.liveliness().declare_token(
                    wire.observer_alive_key(run)))
                self._open_recording()
                for agent_id in self.agents:        # complete in earlier segments already
                    self._confirm(agent_id)
                async with asyncio.TaskGroup() as tg:
                    ticker = tg.create_task(self._tick())
                    try:
                        await self._observe(presence)
                    finally:
                        ticker.cancel()
                self._drain(budget_s=math.inf)     # the last of it, however long
        finally:
            if self.rec is not None:
                self.rec.flush()
                self.rec.disconnect()
                self._merge_segments()
            self._report(time.perf_counter() - t0)
        complete = all(r.confirmed for r in self.agents.values())
        if not complete:
            say(f"observer: recording incomplete: {self._missing()}")
        return EXIT_OK if complete else EXIT_INCOMPLETE

    def _open_recording(self) -> None:
        from agentd.formats import recording  # imports Rerun (see run())
        self._layout = recording
        self.rec = recording.open_recording(self._open_segment(), self.topo,
                                            self.opts.run_id)

    def _open_segment(self) -> str:
        """The file this observer writes: segment k of the recording. A restarted observer
        reads the earlier segments and from then on writes only the (entity, step) rows
        they lack, so the merged recording holds every row exactly once."""
        from agentd.formats import rrd
        path = self.opts.path
        earlier = rrd.segments(path)
        self.present: dict[str, set[int]] = {}
        if not self.opts.resume:
            for old in earlier:
                old.unlink()
            earlier = []
        for seg in earlier:
            try:
                got = rrd.read(str(seg))
            except Exception as exc:  # a segment cut short mid-write: use what we can
                say(f"observer: segment {seg} unreadable ({exc}); its rows are fetched again")
                continue
            for entity, (steps, _) in got.series.items():
                self.present.setdefault(entity, set()).update(steps.tolist())
        size = self.topo.settings.telemetry_batch
        n_steps = self.topo.settings.n_steps
        for agent_id, rec in self.agents.items():
            entities = [*self._layout.signal_paths(self.topo, agent_id),
                        f"dropped/{agent_id}"]
            for k in range(self.expected):
                wanted = range(k * size, min((k + 1) * size, n_steps + 1))
                if all(self.present.get(e, set()).issuperset(wanted) for e in entities):
                    rec.batches.add(k)
        return f"{path}.part{len(earlier)}" if earlier else f"{path}.part0"

    def _merge_segments(self) -> None:
        """Merge and compact the segments into the recording's own path; on failure the
        segments stay, and agentd.formats.rrd.read reads them."""
        from agentd.formats import rrd
        why = rrd.compact(rrd.segments(self.opts.path), self.opts.path, MERGE_TIMEOUT_S)
        if why is not None:
            say(f"observer: could not merge the recording's segments ({why}); they stay")

    def _missing(self) -> dict[str, int]:
        return {a: self.expected - len(r.batches) for a, r in self.agents.items()
                if not r.confirmed}

    def _report(self, wall: float) -> None:
        emit("recorded", path=self.opts.path, scalars=self.scalars, wall_s=wall,
             bad_messages=self.bad_messages, missing_batches=self._missing(),
             requests=self.asked,
             agents={a: {"final": r.final_state, "dropped": r.dropped,
                         "batches": len(r.batches)} for a, r in self.agents.items()})


def main(topo: Topology, opts: ObserverOptions, net: NetworkOptions) -> int:
    return run_process(lambda: Observer(topo, opts, net).run(),
                       "observer: stopped by signal; recording closed")
