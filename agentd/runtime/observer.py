"""The observer: the only process that subscribes with a wildcard. It records every
telemetry batch of every agent into an .rrd file, in columns, and confirms each agent's
completeness with a `recorded` liveliness token so agents may close their sessions.

Agents never wait for it during the run (telemetry uses congestion control DROP). Batches
arrive in a ring channel polled by the control plane (a burst never blocks Zenoh); a batch
it missed (dropped, evicted, or sent while the observer was paused) is asked for again from
the agent's history queryable, once a second, until every batch is in.

Only batches an agent of this run could have sent are recorded (agentd.core.
telemetry_check), each (agent, step) once, with its digest; a different batch for steps
already recorded is a conflict that makes the recording suspect (exit 7). A failed agent's
last, partial batch is recorded once and its failure marked.

A link Zenoh does not form again is not waited out: when an agent not yet recorded has been
absent for REJOIN_AFTER_S, the observer leaves the mesh and joins it again with a new
session (a new Zenoh id, which every peer links to afresh), keeping what it has recorded.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import math
import os
import time
from dataclasses import dataclass, field

import zenoh

from agentd.core import telemetry_check
from agentd.core.samples import TelemetryBatch, batch_count, column_keys
from agentd.core.spec import Topology
from agentd.formats import wire
from agentd.runtime import faults
from agentd.runtime.exit_codes import ExitCode
from agentd.runtime.lifecycle import emit, run_process, say
from agentd.runtime.presence import Presence, wait_until
from agentd.runtime.zenoh_config import NetworkOptions, open_session

EXIT_OK, EXIT_INCOMPLETE, EXIT_SUSPECT, EXIT_UNWRITABLE = (
    ExitCode.OK, ExitCode.RECORDING_INCOMPLETE, ExitCode.RECORDING_SUSPECT, ExitCode.DISK)
MAX_FAILURES = 64             # failure marks per run (a restarted agent may fail again)
RING_CAPACITY = 4096          # telemetry batches held between two polls
ASK_AGAIN_S = 1.0             # how often missing batches are asked for
MERGE_TIMEOUT_S = 120.0
HISTORY_TIMEOUT_S = 5.0
GONE_AFTER_S = 12.0           # an agent absent this long has left (Zenoh's lease is ~10 s)
REJOIN_AFTER_S = 4.0          # an agent absent this long: rejoin (at most this often)
DRAIN_BUDGET_S = 0.2          # recording per tick, at most (the tick also beats every 0.5 s)
FLUSH_TIMEOUT_S = 1.0         # a periodic flush waits this long at most (the data stays queued)


class RecordingUnwritable(RuntimeError):
    """The recording cannot be written (Rerun's file writer stopped: a full disk)."""


@dataclass(frozen=True)
class ObserverOptions:
    run_id: str
    path: str
    flush_interval: float = 1.0
    end_timeout: float = 60.0    # after all agents are done, longest wait for missing data
    start_timeout: float = 60.0
    resume: bool = False         # a restarted observer: keep the segments written so far
    isolate: bool = False        # testing only: once all agents are seen, lose every link
                                 # (the session is replaced by one linked to nobody)
    signal_at: tuple[tuple[int, str], ...] = ()   # testing only: (step, signal) to send self
    gone_after_s: float = GONE_AFTER_S            # an agent absent this long has left


@dataclass
class AgentRecord:
    batches: set[int] = field(default_factory=set)
    digests: dict[int, bytes] = field(default_factory=dict)   # of the batches recorded
    partials: dict[int, tuple[int, bytes]] = field(default_factory=dict)  # a failed
    # agent's last batch k: (its samples, their digest)
    conflicts: set[int] = field(default_factory=set)           # batches that differed
    final_state: dict | None = None
    dropped: int = 0
    confirmed: bool = False
    done: bool = False


class Observer:
    def __init__(self, topo: Topology, opts: ObserverOptions, net: NetworkOptions) -> None:
        self.topo, self.opts, self.net = topo, opts, net
        s = topo.settings
        self.expected = batch_count(s.n_steps, self.topo.deployment.telemetry_batch)
        self.agents = {a.id: AgentRecord() for a in topo.agents}
        self.bad_messages = 0
        self.refused = dict.fromkeys(telemetry_check.REFUSALS, 0)
        self._failures: set[tuple[str, str]] = set()   # (agent, reason) marked so far
        self._marks: list[TelemetryBatch] = []         # failures still to be marked
        self._keys = {a.id: column_keys(a.series) for a in topo.agents}
        self.scalars = 0
        self.tokens: list = []
        self.asked = 0
        self._replies: list = []              # (deadline, reply channel) of history queries
        self._backlog = False                 # the last drain left batches in the ring
        self.rec = None                       # the Rerun stream, once open
        self.session = self.telemetry = self.presence = None
        self._absent_since: dict[str, float] = {}  # agent -> monotonic time it went away
        self._last_join = 0.0
        self.rejoins = 0
        self._signal_at = faults.SignalAt(opts.signal_at)

    def _accept(self, payload: bytes, key: str) -> TelemetryBatch | None:
        """A telemetry batch to record, or None: refused (malformed, or not a batch this
        run's agent could have sent; counted by reason), or a second copy of a recorded
        batch (a replay raced the original). A second batch for recorded steps that
        differs from the recorded one is a conflict: counted, never recorded."""
        try:
            batch = wire.decode_telemetry(payload)
        except wire.WireError:
            return self._refuse("malformed")
        s = self.topo.settings
        sender = wire.telemetry_sender(self.opts.run_id, key)
        why = telemetry_check.inconsistency(batch, sender, self._keys.get(sender), s.n_steps,
                                            self.topo.deployment.telemetry_batch, s.dt)
        if why is not None:
            return self._refuse(why)
        rec = self.agents[batch.agent]
        k = batch.first // self.topo.deployment.telemetry_batch
        if batch.failure is not None:
            return self._failed(rec, k, batch)
        digest = telemetry_check.batch_digest(batch)
        if k in rec.batches:
            if rec.digests.get(k, digest) != digest:
                self._conflict(rec, k, batch)
            return None
        if k in rec.partials:             # a failed agent's samples of it are recorded
            count, partial = rec.partials[k]
            if telemetry_check.batch_digest(telemetry_check.prefix(batch, count)) != partial:
                self._conflict(rec, k, batch)
        rec.batches.add(k)
        rec.digests[k] = digest
        rec.dropped = max(rec.dropped, batch.dropped)
        if batch.final:
            plant = self.topo.agent(batch.agent).plant
            keys = list(batch.columns)[1:1 + plant.state_size]      # after "t"
            rec.final_state = {"plant_state": [batch.columns[k][-1] for k in keys],
                               **{k: col[-1] for k, col in batch.columns.items() if k != "t"}}
        return batch

    def _failed(self, rec: AgentRecord, k: int, batch: TelemetryBatch
                ) -> TelemetryBatch | None:
        """A failed agent's last batch: its samples up to the failure (once: a restarted
        agent that fails again sends the same ones), and the failure, marked once per
        reason. Not a complete batch: never counted as recorded."""
        digest = telemetry_check.batch_digest(batch)
        if k in rec.batches:             # recorded whole: a later partial copy adds nothing
            return None
        if k in rec.partials:            # recorded in part: the same samples, or a conflict
            count, known = rec.partials[k]
            if count == batch.count and known != digest:
                self._conflict(rec, k, batch)
            return None
        if (batch.agent, batch.failure) in self._failures or len(self._failures) >= MAX_FAILURES:
            return None
        self._failures.add((batch.agent, batch.failure))
        rec.partials[k] = (batch.count, digest)
        self._marks.append(batch)
        return batch if batch.count else None

    def _conflict(self, rec: AgentRecord, k: int, batch: TelemetryBatch) -> None:
        if k not in rec.conflicts:
            rec.conflicts.add(k)
            say(f"observer: agent {batch.agent}: a different telemetry batch for steps "
                f"{batch.first}-{batch.first + batch.count - 1}, already recorded; the "
                "recording is suspect")

    def _refuse(self, reason: str) -> None:
        self.bad_messages += 1
        self.refused[reason] += 1

    def _record(self, batches: list[TelemetryBatch]) -> None:
        """Write the batches of one drain together (one call per entity), then confirm
        the agents whose every batch is now in the recording."""
        marks, self._marks = self._marks, []
        try:
            if batches:
                self.scalars += self._layout.log_batches(self.rec, self.topo, batches,
                                                         self.present)
            for batch in marks:
                self._layout.log_failure(self.rec, self.topo, batch)
        except RuntimeError as exc:              # Rerun's file writer has stopped
            raise RecordingUnwritable(self._why_unwritable(exc)) from None
        for batch in batches:
            if batch.failure is not None:        # a later copy of these steps: not again
                for entity in self._layout.signal_paths(self.topo, batch.agent):
                    self.present.setdefault(entity, set()).update(
                        range(batch.first, batch.first + batch.count))
        for agent_id in {b.agent for b in batches}:
            self._confirm(agent_id)
        if self._signal_at and batches:
            self._signal_at(max(b.first + b.count - 1 for b in batches))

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
        """Ask the agents' history for the batches we lack, once what has arrived is
        recorded: while the ring still holds a backlog (a starved CPU, a restart), the
        'missing' batches of an agent that is done are mostly in it, and asking would
        have the agents send them twice."""
        if self._backlog:
            return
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

    def _take_replies(self, budget_end: float, into: list[TelemetryBatch]) -> None:
        """Replies to our history queries, polled (no Python code on Zenoh's threads), until
        `budget_end` (monotonic); the rest wait for the next tick."""
        now, keep = time.monotonic(), []
        for until, replies in self._replies:
            try:
                while (time.monotonic() < budget_end
                       and (reply := replies.try_recv()) is not None):
                    if reply.ok is not None and (batch := self._accept(
                            reply.ok.payload.to_bytes(), str(reply.ok.key_expr))) is not None:
                        into.append(batch)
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
        batches: list[TelemetryBatch] = []
        self._backlog = True
        while time.monotonic() < until:
            if (sample := self.telemetry.try_recv()) is None:
                self._backlog = False
                break
            if (batch := self._accept(sample.payload.to_bytes(),
                                      str(sample.key_expr))) is not None:
                batches.append(batch)
        self._take_replies(until, batches)
        self._record(batches)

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
                try:
                    self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
                except RuntimeError as exc:      # Rerun's file writer has stopped
                    raise RecordingUnwritable(self._why_unwritable(exc)) from None
                next_flush = now + self.opts.flush_interval
            if now >= next_ask:
                self._ask_again()
                next_ask = now + ASK_AGAIN_S
            await asyncio.sleep(0.01)

    # -- membership of the mesh (one Zenoh session at a time) ----------------------------
    def _join(self, net: NetworkOptions | None = None) -> None:
        """Open a session and declare everything on it: the telemetry subscriber, the
        presence of the agents, our `alive` token and the `recorded` tokens so far."""
        run = self.opts.run_id
        self.session = open_session(net or self.net)
        self.telemetry = self.session.declare_subscriber(
            wire.telemetry_wildcard(run), zenoh.handlers.RingChannel(RING_CAPACITY))
        keys = [wire.alive_key(run, a) for a in self.agents]
        keys += [wire.done_key(run, a) for a in self.agents]
        self.presence = Presence(self.session, keys, self._on_change)
        self.tokens = [self.session.liveliness().declare_token(wire.observer_alive_key(run))]
        self.tokens += [self.session.liveliness().declare_token(wire.recorded_key(run, a))
                        for a, r in self.agents.items() if r.confirmed]
        self._last_join = time.monotonic()

    def _leave(self) -> None:
        """Undeclare, then close (what has arrived is recorded first)."""
        if self.session is None:
            return
        if self.rec is not None:
            self._drain()
        for token in self.tokens:
            token.undeclare()
        self.tokens = []
        self.presence.close()
        self.telemetry.undeclare()
        self._replies = []
        self.session.close()
        self.session = None

    def _rejoin(self, net: NetworkOptions | None = None) -> None:
        self._leave()
        self._join(net)

    def _absent_for(self, agent_id: str) -> float:
        """Seconds agent_id's `alive` token has been absent (0 while present); counted
        across our sessions, so a rejoin does not restart the count."""
        now = time.monotonic()
        if wire.alive_key(self.opts.run_id, agent_id) in self.presence.present:
            self._absent_since.pop(agent_id, None)
            return 0.0
        return now - self._absent_since.setdefault(agent_id, now)

    def _check_links(self) -> None:
        """Rejoin when an agent not yet recorded has been absent for REJOIN_AFTER_S (its
        link did not form again: after a pause of ours longer than the lease, a peer may
        find a stale link and not retry), at most once every REJOIN_AFTER_S."""
        if time.monotonic() - self._last_join < REJOIN_AFTER_S:
            return
        if any(not r.confirmed and self._absent_for(a) > REJOIN_AFTER_S
               for a, r in self.agents.items()):
            self.rejoins += 1
            self._rejoin()

    async def _until(self, condition, timeout: float, watch_links: bool = True) -> bool:
        """Poll the current presence until condition() holds; False on timeout."""
        return await wait_until(lambda: self.presence, condition, timeout,
                                self._check_links if watch_links else None)

    async def _observe(self) -> None:
        run = self.opts.run_id
        alive = [wire.alive_key(run, a) for a in self.agents]
        ok = await self._until(lambda: set(alive) <= self.presence.seen,
                               self.opts.start_timeout, watch_links=False)
        if not ok:
            return
        if self.opts.isolate:      # testing only: once every agent runs (a batch of each
            # is in), long before any can be confirmed; isolated at the start barrier
            # instead, the agents would wait for us and we would miss nothing.
            await self._until(lambda: all(r.batches for r in self.agents.values()),
                              self.opts.start_timeout, watch_links=False)
            self._rejoin(NetworkOptions())
        # Until every agent is recorded completely or has gone away for good: absent for
        # longer than a Zenoh lease (a pause of ours, or of the network, looks like a
        # departure of everybody until the links are back).
        gone = self.opts.gone_after_s
        await self._until(lambda: all(r.confirmed or self._absent_for(a) > gone
                                      for a, r in self.agents.items()), float("inf"))
        # Keep `recorded` tokens up until the agents have seen them and left.
        await self._until(lambda: not set(alive) & self.presence.present,
                          self.opts.end_timeout, watch_links=False)

    async def run(self) -> int:
        t0 = time.perf_counter()
        unwritable: str | None = None
        try:
            with contextlib.ExitStack() as stack:
                # The recording is open (Rerun imported) before we are alive, so the
                # agents wait for it at their start barrier, while the CPUs are idle
                # (about 0.5 s). Alive first, the import ran beside the lockstep and, under
                # split placement on 2 cores, took 9.5 s of a 10 s run: nothing was
                # recorded live (README, "Process placement").
                self._open_recording()
                self._join()
                stack.callback(self._leave)
                for agent_id in self.agents:        # complete in earlier segments already
                    self._confirm(agent_id)
                try:
                    async with asyncio.TaskGroup() as tg:
                        ticker = tg.create_task(self._tick())
                        try:
                            await self._observe()
                        finally:
                            ticker.cancel()
                except BaseExceptionGroup as group:
                    raise group.exceptions[0] from None
                self._drain(budget_s=math.inf)     # the last of it, however long
        except RecordingUnwritable as exc:
            unwritable = str(exc)
        finally:
            if self.rec is not None:
                try:
                    self._layout.log_contents(self.rec, {a: len(r.batches)
                                                         for a, r in self.agents.items()})
                    self.rec.flush()
                    self.rec.disconnect()
                except RuntimeError as exc:
                    unwritable = unwritable or self._why_unwritable(exc)
                if unwritable is None:
                    self._merge_segments()
            self._report(time.perf_counter() - t0)
        if unwritable is not None:
            emit("disk", id="observer", text=f"cannot write the recording {self.opts.path} "
                 f"({unwritable})", fatal=True, then="the run stops")
            return EXIT_UNWRITABLE
        complete = all(r.confirmed for r in self.agents.values())
        if not complete:
            say(f"observer: recording incomplete: {self._missing()}")
            return EXIT_INCOMPLETE
        if self._conflicts():
            say(f"observer: recording suspect: {self._conflict_text()}")
            return EXIT_SUSPECT
        return EXIT_OK

    def _why_unwritable(self, exc: RuntimeError) -> str:
        """Why Rerun's file writer stopped: its own error names it only in its log, so a
        full file system is recognised by its free space."""
        where = os.path.dirname(os.path.abspath(self.opts.path))
        with contextlib.suppress(OSError):
            if os.statvfs(where).f_bavail == 0:
                return os.strerror(errno.ENOSPC)
        return f"Rerun: {exc}"

    def _conflicts(self) -> dict[str, list[int]]:
        return {a: sorted(r.conflicts) for a, r in self.agents.items() if r.conflicts}

    def _conflict_text(self) -> str:
        size = self.topo.deployment.telemetry_batch
        return "; ".join(f"agent {a}: {len(ks)} telemetry batches differ from the recorded "
                         f"ones (steps {ks[0] * size}-{ks[-1] * size + size - 1})"
                         for a, ks in self._conflicts().items())

    def _open_recording(self) -> None:
        from agentd.formats import recording  # imports Rerun (see run())
        self._layout = recording
        self.rec = recording.open_recording(self._open_segment(), self.topo,
                                            self.opts.run_id)
        for agent_id, entries in self._undigested.items():   # rows of earlier segments
            recording.log_digests(self.rec, self.topo, agent_id, entries)  # without one

    def _open_segment(self) -> str:
        """The file this observer writes: segment k of the recording. A restarted observer
        reads the earlier segments and from then on writes only the (entity, step) rows
        they lack, so the merged recording holds every row exactly once."""
        from agentd.formats import rrd
        path = self.opts.path
        earlier = rrd.segments(path)
        self.present: dict[str, set[int]] = {}
        recorded: dict[str, list] = {}     # entity -> (steps, values) of each segment
        digested: dict[str, dict] = {}     # agent -> the digests the segments hold
        self._undigested: dict[str, list] = {}   # complete batches without a digest
        if not self.opts.resume:
            for old in earlier:
                old.unlink()
            earlier = []
        for seg in earlier:
            try:
                got = rrd.read(str(seg), verify=False)
            except Exception as exc:  # a segment cut short mid-write: use what we can
                try:
                    if not rrd.cut_to_whole_frames(seg, str(exc)):
                        raise
                    got = rrd.read(str(seg), verify=False)
                except Exception as exc:
                    say(f"observer: segment {seg} unreadable ({exc}); its rows are fetched "
                        "again")
                    continue
            for entity, (steps, values) in got.series.items():
                self.present.setdefault(entity, set()).update(steps.tolist())
                recorded.setdefault(entity, []).append((steps, values))
            for agent_id, found in got.digests.items():
                digested.setdefault(agent_id, {}).update(found)
        size = self.topo.deployment.telemetry_batch
        n_steps = self.topo.settings.n_steps
        for agent_id, rec in self.agents.items():
            signals = self._layout.signal_paths(self.topo, agent_id)
            entities = [*signals, f"dropped/{agent_id}"]
            series = {e: _by_step(recorded.get(e, [])) for e in signals}
            for k in range(self.expected):
                wanted = range(k * size, min((k + 1) * size, n_steps + 1))
                if all(self.present.get(e, set()).issuperset(wanted) for e in entities):
                    rec.batches.add(k)
                    rec.digests[k] = telemetry_check.digest(
                        _values_at(*series[e], wanted).tobytes() for e in signals)
                    if wanted.start not in digested.get(agent_id, {}):
                        self._undigested.setdefault(agent_id, []).append(
                            (wanted.start, len(wanted), rec.digests[k].hex()))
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
             bad_messages=self.bad_messages, refused=self.refused,
             conflicts=self._conflicts(), missing_batches=self._missing(),
             requests=self.asked, rejoins=self.rejoins,
             agents={a: {"final": r.final_state, "dropped": r.dropped,
                         "batches": len(r.batches)} for a, r in self.agents.items()})


def _by_step(parts: list) -> tuple:
    """One entity's (steps, values) from the segments, sorted by step, each step once."""
    import numpy as np
    if not parts:
        return np.empty(0, dtype=np.int64), np.empty(0)
    steps = np.concatenate([p[0] for p in parts])
    values = np.concatenate([p[1] for p in parts])
    steps, first = np.unique(steps, return_index=True)
    return steps, values[first]


def _values_at(steps, values, wanted: range):
    """The values at the steps of `wanted` (all present: checked by the caller)."""
    import numpy as np
    return np.ascontiguousarray(values[np.searchsorted(steps, wanted.start):][:len(wanted)],
                                dtype=np.float64)


def main(topo: Topology, opts: ObserverOptions, net: NetworkOptions) -> int:
    return run_process(lambda: Observer(topo, opts, net).run(),
                       "observer: stopped by signal; recording closed")
