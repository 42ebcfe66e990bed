"""One agent as its own asyncio process with its own Zenoh session: a Zenoh driver of one
agentd.core.node.AgentNode.

Protocol (README "Distributed execution"): declare subscriptions to the in-neighbours' stage
keys, then the `alive` token; wait until in- and out-neighbours (and the observer, when
recording) are alive; then drive the node: publish its stage values, deliver the
in-neighbours' values, advance. After the last sample, declare `done` and stay until every
out-neighbour is done and the observer has recorded this agent. Events go to stdout as JSON
lines.

Threads: the asyncio loop is the control plane (liveliness, signals, queries, progress,
watchdog); the lockstep runs in one worker thread that blocks on Zenoh ring channels, so no
Python code runs on Zenoh's threads and nothing a peer sends can block Zenoh's receive path
(a ring keeps the newest values and never waits). A value lost in a ring or on a link is
fetched from the sender's served window. The control plane wakes a blocked worker with a
session-local put.
"""

from __future__ import annotations

import asyncio
import contextlib
import queue
import resource
import shutil
import time
from dataclasses import dataclass

import zenoh

from agentd.core.closed_loop import NonFiniteState
from agentd.core.node import AgentNode, build_node
from agentd.core.schedule import STAGES, exchanges_among, tag_of
from agentd.core.spec import Topology
from agentd.formats import checkpoint, wire
from agentd.runtime import faults
from agentd.runtime.exit_codes import ExitCode
from agentd.runtime.lifecycle import emit, name_thread, run_process, run_thread, say
from agentd.runtime.pacing import Pacer
from agentd.runtime.patience import Patience
from agentd.runtime.placement import express_stages, pin_lockstep_thread
from agentd.runtime.presence import Presence
from agentd.runtime.served import BatchHistory, serve_queries
from agentd.runtime.zenoh_config import NetworkOptions, open_session

EXIT_OK, EXIT_START_TIMEOUT, EXIT_RUN_FAILED, EXIT_END_TIMEOUT, EXIT_DISK = (
    ExitCode.OK, ExitCode.START_TIMEOUT, ExitCode.RUN_FAILED, ExitCode.END_TIMEOUT,
    ExitCode.DISK)
RING_CAPACITY = 1024          # stage messages kept per neighbour; older ones are evicted
WAKE = b"agentd-wake"         # session-local payload that wakes the lockstep thread
RECOVERY_AFTER_S = 0.05       # waiting this long for one value: ask the sender's window,
RECOVERY_MAX_S = 1.0          # or up to this long while values come late (patience.py)
RECOVERY_HALF_LIFE_S = 5.0
NUDGE_MEMORY = 4096           # (sender, tag) fetched by nudges, to recognise needless ones
NUDGE_FETCH = 8               # tags a nudge asks for: a late value's successors are late
                              # too; a gap (a later value in) asks for wire.MAX_PER_QUERY
FETCH_TIMEOUT_S = 1.0
LOCKSTEP_QUERIES = 2          # window queries the lockstep thread answers per step
WATCH_TICK_S = 0.02          # control-plane tick while queries come in (and the shortest)
FAILURE_SEND_S = 0.1          # a failed agent's last batch: time to leave before the close
IDLE_TICK_S = 0.1            # the longest: progress, stalls, departures; nudges when due


class NeighbourLost(RuntimeError):
    pass


class StartTimeout(RuntimeError):
    pass


class ConflictingValues(NeighbourLost):
    pass


class DiskFailure(RuntimeError):
    """The run directory cannot be written (full, read-only, I/O error) while checkpoints
    are needed for restarts: the run stops, naming it (a restart would fail the same way)."""


@dataclass(frozen=True)
class AgentOptions:
    run_id: str
    record: bool                 # an observer takes part: wait for it at start and end
    start_timeout: float = 30.0
    stall_timeout: float = 30.0  # longest wait for one stage value once running
    end_timeout: float = 30.0
    progress_interval: float = 0.5
    drop_fraction: float = 0.0   # testing only: discard this share of received stage values
    publish_pause: float = 0.0   # testing only: hold every 16th own stage value this long
    pace: float = 0.0            # at most this many simulated s per wall s (0: unpaced)
    run_dir: str | None = None   # checkpoints go to <run_dir>/agent-<id>/; None: none
    resume: bool = False         # start from the newest valid checkpoint there
    tolerate_departures: bool = False   # restart policy on: a neighbour may leave and return


class Agent:
    def __init__(self, topo: Topology, agent_id: str, opts: AgentOptions,
                 net: NetworkOptions) -> None:
        self.topo, self.id, self.opts, self.net = topo, agent_id, opts, net
        self.node: AgentNode = build_node(topo, agent_id)
        self.in_nbrs = self.node.neighbours
        self.out_nbrs = topo.graph.out_neighbours(agent_id)
        spill = (checkpoint.agent_dir(opts.run_dir, agent_id) / "telemetry.spill"
                 if opts.run_dir else None)
        self.history = BatchHistory(lambda k: wire.batch_key(opts.run_id, agent_id, k),
                                    spill=spill, on_spill_error=self._spill_failed)
        self.recovered = 0               # stage values fetched from a sender's window
        self.recovered_by_nudge = 0      # ... of those, by a nudge (the value was late)
        self.recovered_needlessly = 0    # ... by a nudge, and then also arrived as sent
        self._nudge_fetched: set[tuple[str, int]] = set()
        self._failure: BaseException | None = None
        self._recover_due = False
        self._discard = faults.Discarder(opts.drop_fraction, agent_id)
        self._checkpoints: queue.SimpleQueue = queue.SimpleQueue()
        self._catching_up: set[str] = set()   # resumed: in-neighbours still to catch up on
        self.resumed_from: int | None = None
        self._next_beat = 0.0
        self.caught_up_wall: float | None = None   # when a resumed agent was back in step
        self.lockstep_cpu = 0.0          # CPU time of the lockstep thread (s)
        self.peers_at_start: int | None = None
        self.pacer = Pacer(topo.settings.dt, opts.pace) if opts.pace > 0 else None

    # -- Zenoh plumbing (entities live in an ExitStack: undeclared before the close) -------
    def _open(self, stack: contextlib.ExitStack) -> None:
        run, me = self.opts.run_id, self.id
        self.session = open_session(self.net)
        stack.callback(self.session.close)
        declared = []
        self._rings = {}
        for j in self.in_nbrs:
            self._rings[j] = self.session.declare_subscriber(
                wire.stage_key(run, j), zenoh.handlers.RingChannel(RING_CAPACITY))
            declared.append(self._rings[j])
        self.stage_pub = self.session.declare_publisher(    # express: placement.py
            wire.stage_key(run, me), express=express_stages(),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE)
        # Telemetry never blocks the agent: a full queue drops, the observer asks again.
        self.telemetry_pub = self.session.declare_publisher(
            wire.telemetry_key(run, me), congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE)
        self.window_q = self.session.declare_queryable(
            wire.window_key(run, me) + "/**", zenoh.handlers.RingChannel(64))
        self.history_q = self.session.declare_queryable(
            wire.history_key(run, me) + "/**", zenoh.handlers.RingChannel(64))
        declared += [self.stage_pub, self.telemetry_pub, self.window_q, self.history_q]
        keys = [wire.alive_key(run, j) for j in self.in_nbrs]
        keys += [wire.alive_key(run, j) for j in self.out_nbrs]
        keys += [wire.done_key(run, j) for j in self.out_nbrs]
        if self.opts.record:
            keys += [wire.observer_alive_key(run), wire.recorded_key(run, me)]
        in_alive = {wire.alive_key(run, j): j for j in self.in_nbrs}

        def on_change(key: str, alive: bool) -> None:
            if (not alive and key in in_alive and self._running
                    and not self.opts.tolerate_departures):
                self._abort(NeighbourLost(f"in-neighbour {in_alive[key]!r} left the run"))

        self._running = False
        self.presence = Presence(self.session, keys, on_change)
        tokens = [self.session.liveliness().declare_token(wire.alive_key(run, me))]
        self._tokens = tokens
        stack.callback(lambda: [e.undeclare() for e in reversed(declared + tokens)])
        stack.callback(self.presence.close)

    def _abort(self, error: BaseException) -> None:
        """Stop the lockstep thread (from the control plane)."""
        if self._failure is None:
            self._failure = error
        self._wake_all()

    def _wake_all(self) -> None:
        for j in self.in_nbrs:
            self._wake(j)

    def _wake(self, j: str) -> None:
        self.session.put(wire.stage_key(self.opts.run_id, j), WAKE,
                         allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def _serve(self) -> int:
        answered = serve_queries(self.window_q, self._window_replies)
        answered += serve_queries(self.history_q, self.history.replies)
        now = time.monotonic()
        if now >= self._next_beat:               # the launcher's sign of life, every phase
            self._next_beat = now + self.opts.progress_interval
            emit("progress", id=self.id, step=self.node.step,
                 steps=self.topo.settings.n_steps)
        return answered

    def _window_replies(self, query: zenoh.Query) -> list[tuple[str, bytes]]:
        first, count = wire.window_request(query.parameters)
        base = wire.window_key(self.opts.run_id, self.id)
        out = []
        for tag in range(first, first + count):
            value = self.node.served(tag)
            if value is not None:
                out.append((f"{base}/{tag}", wire.encode_stage(self.id, *value)))
        return out

    # -- phases --------------------------------------------------------------------------
    def _required_at_start(self) -> dict[str, str]:
        run = self.opts.run_id
        need = {wire.alive_key(run, j): f"agent {j}" for j in self.in_nbrs}
        need.update({wire.alive_key(run, j): f"agent {j}" for j in self.out_nbrs})
        if self.opts.record:
            need[wire.observer_alive_key(run)] = "observer"
        return need

    async def _start_barrier(self) -> None:
        need = self._required_at_start()
        ok = await self.presence.wait_until(lambda: need.keys() <= self.presence.present,
                                            self.opts.start_timeout, poll=self._serve)
        if not ok:
            missing = sorted(v for k, v in need.items() if k not in self.presence.present)
            raise StartTimeout(f"agent {self.id}: after {self.opts.start_timeout:g} s still "
                               f"missing: {', '.join(missing)} (run {self.opts.run_id}, "
                               f"connect {list(self.net.connect) or 'from config'})")
        # The Zenoh peers linked to us once everyone we need is there (the full mesh: every
        # process; the sparse mesh above MESH_LIMIT: our graph neighbours and the observer).
        self.peers_at_start = len(self.session.info.peers_zid())

    def _publish_failure(self, reason: str) -> None:
        """The samples since the last batch, with why this agent failed, for the observer:
        the recording then goes up to the failure and marks it. Given a moment to leave
        before the session closes (best effort: the run is failing anyway). Not with
        restarts on: a restarted agent mends the failure and sends the batch whole."""
        if (not self.opts.record or self.opts.tolerate_departures
                or getattr(self, "telemetry_pub", None) is None):
            return
        try:
            self.telemetry_pub.put(wire.encode_telemetry(self.node.failed_batch(reason)))
        except zenoh.ZError:
            return
        time.sleep(FAILURE_SEND_S)

    def _publish_batches(self) -> None:
        for batch in self.node.take_batches():
            payload = wire.encode_telemetry(batch)
            self.history.add(batch.first // self.topo.deployment.telemetry_batch, payload)
            self.telemetry_pub.put(payload)

    def _lockstep(self) -> None:
        """The lockstep thread: drive the node until its last point; its CPU time is
        reported in the result (lockstep_cpu_s)."""
        name_thread("lockstep")          # as tools/cpu_by_thread.py and /proc show it
        pin_lockstep_thread()            # --placement split: onto the lockstep CPUs
        cpu0 = time.thread_time()
        try:
            self._drive()
        finally:
            self.lockstep_cpu = time.thread_time() - cpu0

    def _drive(self) -> None:
        node, me, rings = self.node, self.id, self._rings
        size = len(self.topo.outputs)
        put, encode = self.stage_pub.put, wire.stage_encoder(size)
        decode = wire.decode_stage
        if self.opts.publish_pause > 0:
            put = faults.Holder(put, self.opts.publish_pause)
        nudge_fetched = self._nudge_fetched
        outgoing, missing, advance = node.outgoing, node.missing, node.advance
        discard = self._discard if self.opts.drop_fraction > 0 else None
        every = STAGES * self.topo.deployment.checkpoint_every if self.opts.run_dir else 0
        gap_fetched, final = -1, node.final
        n_steps, coupling = self.topo.settings.n_steps, self.topo.settings.coupling
        pacer = self.pacer

        def stopping() -> bool:
            return self._failure is not None

        # A neighbour's window query (a nudge, a catch-up) is answered here too, a few per
        # step, instead of waiting for the control plane's next tick (up to 100 ms while
        # the lockstep runs); a flood stays the control plane's, bounded per tick.
        window_q, window_replies = self.window_q, self._window_replies
        while node.tag <= final:                 # one point per pass: advance() moves on
            if pacer is not None and node.tag % STAGES == 0:
                if self._catching_up:        # resumed: catch up at full speed, then pace
                    pacer.restart()
                else:
                    pacer.wait_for(node.step, stopping)
            value = outgoing()
            if value is not None:
                put(encode(me, *value))
            j = missing()
            while j is not None:
                if j in self._catching_up:
                    # Resumed from a checkpoint: take the values we need from each sender's
                    # window in chunks of tags until a chunk comes back short of the values
                    # its tags hold (the sender's frontier; under hold coupling a chunk of
                    # 64 tags holds 16 values).
                    tag = node.tag
                    if self._fetch(j, tag) < exchanges_among(tag, wire.MAX_PER_QUERY,
                                                             n_steps, coupling):
                        self._catching_up.discard(j)
                        if not self._catching_up:
                            self.caught_up_wall = time.time()
                    j = missing()
                    continue
                payload = rings[j].recv().payload.to_bytes()
                if self._failure is not None:
                    raise self._failure
                if payload == WAKE:
                    if self._recover_due:
                        self._recover_due = False
                        self._fetch(j, node.tag, NUDGE_FETCH, nudge=True)
                elif discard is None or not discard(payload):
                    try:
                        value = decode(payload, j, size)
                    except wire.WireError as exc:
                        node.refuse(exc.reason)
                    else:
                        reason = node.deliver(j, value)
                        if reason is not None:          # a conflict is always a drop too
                            if node.conflict is not None:
                                raise ConflictingValues(self._conflict_text())
                            if nudge_fetched and reason == "stale tag":
                                self._note_twin(j, tag_of(value[0], value[1]))
                        if (tag_of(value[0], value[1]) > node.tag
                                and gap_fetched != node.tag and node.waits_after_gap(j)):
                            gap_fetched = node.tag          # once per awaited tag: a flood
                            self._fetch(j, node.tag)        # of future tags costs one query
                j = missing()
            if advance():
                self._publish_batches()
            if node.tag % STAGES == 0:
                serve_queries(window_q, window_replies, LOCKSTEP_QUERIES)
            if every and node.tag % every == 0 and node.tag <= final:
                self._checkpoints.put((node.step, node.snapshot()))

    def _note_twin(self, j: str, tag: int) -> None:
        """A stale value arrived as sent: needless if a nudge had already fetched it."""
        if (j, tag) in self._nudge_fetched:
            self._nudge_fetched.discard((j, tag))
            self.recovered_needlessly += 1

    def _fetch(self, j: str, tag: int, count: int = wire.MAX_PER_QUERY,
               nudge: bool = False) -> int:
        """Ask in-neighbour j's served window for `count` values from `tag` on (lockstep
        thread); returns how many were new. A nudge's fetches are remembered (bounded) so
        that their twins arriving later are recognised (patience.py)."""
        got = 0
        replies = self.session.get(
            f"{wire.window_key(self.opts.run_id, j)}/**?{wire.window_parameters(tag, count)}",
            consolidation=zenoh.ConsolidationMode.NONE, timeout=FETCH_TIMEOUT_S)
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                value = wire.decode_stage(reply.ok.payload.to_bytes(), j,
                                          len(self.topo.outputs))
            except wire.WireError as exc:
                self.node.refuse(exc.reason)
                continue
            if self.node.deliver(j, value) is None:
                self.recovered += 1
                got += 1
                if nudge:
                    self.recovered_by_nudge += 1
                    if len(self._nudge_fetched) >= NUDGE_MEMORY:
                        self._nudge_fetched.clear()
                    self._nudge_fetched.add((j, tag_of(value[0], value[1])))
            if self.node.conflict is not None:
                raise ConflictingValues(self._conflict_text())
        return got

    def _write_checkpoints(self) -> None:
        """Checkpoint writer (its own thread): snapshots from the lockstep, to disk. A write
        that fails (a full disk) ends checkpointing, said once: with restarts on, the run
        stops (a restarted agent would need checkpoints it does not have); without, it goes
        on without them."""
        directory = checkpoint.agent_dir(self.opts.run_dir, self.id)
        failed = False
        while (item := self._checkpoints.get()) is not None:
            if failed:
                continue
            step, snapshot = item
            try:
                checkpoint.write(directory, step, snapshot)
            except OSError as exc:
                failed = True
                self._disk_failed("checkpoints", directory, exc)

    def _disk_failed(self, what: str, where: object, exc: OSError) -> None:
        """Reported as an event, which the launcher names once for all its agents."""
        why = exc.strerror or str(exc)
        needed = self.opts.tolerate_departures
        emit("disk", id=self.id, text=f"cannot write {what} in {self.opts.run_dir} ({why})",
             fatal=needed, then="the run stops (restarts need checkpoints)" if needed
             else f"the run goes on without {what}")
        if needed:
            self._abort(DiskFailure(f"cannot write {what} in {where} ({why})"))

    def _spill_failed(self, why: str) -> None:
        """The telemetry spill file could not be written: memory keeps the newest batches
        (an event, which the launcher names once for all its agents)."""
        emit("disk", id=self.id, text=f"cannot write the telemetry spill in "
             f"{self.opts.run_dir} ({why.rsplit(': ', 1)[-1]})", fatal=False,
             then="the observer is served from memory (the newest batches)")

    def _resume(self) -> None:
        directory = checkpoint.agent_dir(self.opts.run_dir, self.id)
        snapshot, refused = checkpoint.latest(directory)
        for line in refused:
            say(f"agent {self.id}: checkpoint refused: {line}")
        if snapshot is None and refused:
            # Its neighbours serve only the last checkpoint interval of stage values: from
            # t = 0 it would wait for values nobody has any more (and so would a restart).
            emit("disk", id=self.id, text=f"no usable checkpoint in {self.opts.run_dir} "
                 f"(every one of {len(refused)} is corrupt)", fatal=True,
                 then="the agent cannot resume; start the run again")
            raise DiskFailure(f"every checkpoint in {directory} is corrupt")
        if snapshot is None:
            say(f"agent {self.id}: no usable checkpoint in {directory}; starting from t = 0")
        else:
            self.node.restore(snapshot)
            self.resumed_from = self.node.step
        self._catching_up = set(self.in_nbrs)
        emit("resumed", id=self.id, step=self.resumed_from or 0)

    def _conflict_text(self) -> str:
        c = self.node.conflict
        return (f"two different stage values from {c.sender!r} for step {c.step} stage "
                f"{c.stage}: a second publisher on its key (or a non-deterministic agent)")

    async def _watch(self) -> None:
        """Progress, recovery nudges and the stall watchdog, while the lockstep runs."""
        loop = asyncio.get_running_loop()
        node, opts = self.node, self.opts
        last_tag, since, nudged = -1, loop.time(), loop.time()
        delay = WATCH_TICK_S
        patience = Patience(RECOVERY_AFTER_S, RECOVERY_MAX_S, RECOVERY_HALF_LIFE_S)
        while True:
            await asyncio.sleep(delay)
            answered = self._serve()
            self.presence.poll()                 # a departed in-neighbour aborts the run
            now = loop.time()
            wait_s = patience.update(self.recovered_needlessly, now)
            tag = node.tag
            waiting = tag == last_tag
            if not waiting:
                last_tag, since, nudged = tag, now, now
            elif now - since > opts.stall_timeout:
                step, stage = divmod(tag, STAGES)
                self._abort(NeighbourLost(
                    f"no stage value from {node.missing()!r} for step {step} stage "
                    f"{stage} within {opts.stall_timeout:g} s"))
                return
            elif now - nudged > wait_s and (j := node.missing()) is not None:
                nudged = now
                self._recover_due = True
                self._wake(j)
            # The next tick: soon while queries come in; while the lockstep waits, when the
            # next nudge is due (not every 20 ms: 64 waiting agents on 2 CPUs spent a third
            # of a CPU ticking); else the slow tick.
            if answered:
                delay = WATCH_TICK_S
            elif waiting:
                delay = min(IDLE_TICK_S, max(WATCH_TICK_S, nudged + wait_s - now))
            else:
                delay = IDLE_TICK_S

    async def _integrate(self) -> None:
        self._running = True
        try:
            async with asyncio.TaskGroup() as tg:
                watch = tg.create_task(self._watch())
                if self.opts.run_dir:
                    tg.create_task(run_thread(self._write_checkpoints, f"checkpoints-{self.id}",
                                              stop=lambda: self._checkpoints.put(None)))
                try:
                    await run_thread(self._lockstep, f"lockstep-{self.id}",
                                     stop=lambda: self._abort(NeighbourLost("stopped")))
                finally:
                    watch.cancel()
                    self._checkpoints.put(None)
        except BaseExceptionGroup as group:
            raise group.exceptions[0] from None
        finally:
            self._running = False

    async def _finish(self) -> bool:
        run = self.opts.run_id
        self._tokens.append(self.session.liveliness().declare_token(wire.done_key(run, self.id)))
        p = self.presence

        def released() -> bool:
            for j in self.out_nbrs:
                if wire.done_key(run, j) not in p.present and wire.alive_key(run, j) in p.present:
                    return False
            # A recorded run waits for the observer's confirmation even while the observer
            # is away (paused, reconnecting, restarting), up to end_timeout.
            return not self.opts.record or wire.recorded_key(run, self.id) in p.present

        return await p.wait_until(released, self.opts.end_timeout, poll=self._serve)

    async def run(self) -> int:
        t0, cpu0 = time.perf_counter(), time.process_time()
        with contextlib.ExitStack() as stack:
            stack.callback(self.history.close)
            if self.opts.resume:
                try:
                    self._resume()
                except DiskFailure:
                    return EXIT_DISK         # the launcher names it (the `disk` event)
            self._open(stack)
            try:
                await self._start_barrier()
                t_start, cpu_start = time.perf_counter(), time.process_time()
                # `at`: this host's monotonic clock, which the launcher shares; it may
                # read this line late (at N = 64, seconds late while still spawning).
                emit("started", id=self.id, barrier_s=t_start - t0, at=time.monotonic())
                await self._integrate()
                t_run = time.perf_counter() - t_start
                run_cpu = time.process_time() - cpu_start
                released = await self._finish()
            except StartTimeout as exc:
                say(str(exc))
                return EXIT_START_TIMEOUT
            except NeighbourLost as exc:
                say(f"agent {self.id}: run failed: {exc}")
                self._publish_failure(f"run failed: {exc}")
                return EXIT_RUN_FAILED
            except DiskFailure as exc:
                self._publish_failure(f"run failed: {exc}")
                return EXIT_DISK             # the launcher names it (the `disk` event)
            except NonFiniteState as exc:
                say(f"agent {self.id}: {exc}")
                emit("non_finite", id=self.id, step=exc.step, t=exc.t, what=exc.what)
                self._publish_failure(str(exc))
                return EXIT_RUN_FAILED
        if not released:
            say(f"agent {self.id}: end not confirmed within {self.opts.end_timeout:g} s "
                "(out-neighbours not done or observer did not confirm)")
        elif self.opts.run_dir:              # finished and recorded: nothing to resume
            shutil.rmtree(checkpoint.agent_dir(self.opts.run_dir, self.id), ignore_errors=True)
        node = self.node
        emit("result", id=self.id, state=node.state, steps=node.integrator.step,
             dropped=node.dropped, drop_reasons=node.drop_reasons,
             recovered=self.recovered, recovered_by_nudge=self.recovered_by_nudge,
             recovered_needlessly=self.recovered_needlessly,
             discarded=self._discard.count,
             resumed_from=self.resumed_from, caught_up_wall=self.caught_up_wall,
             pace_reanchored=self.pacer.reanchored if self.pacer else None,
             run_s=t_run, run_cpu_s=run_cpu, lockstep_cpu_s=self.lockstep_cpu,
             peers_at_start=self.peers_at_start,
             cpu_s=time.process_time() - cpu0,
             rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
        return EXIT_OK if released else EXIT_END_TIMEOUT


def main(topo: Topology, agent_id: str, opts: AgentOptions, net: NetworkOptions) -> int:
    return run_process(lambda: Agent(topo, agent_id, opts, net).run(),
                       f"agent {agent_id}: stopped by signal")
