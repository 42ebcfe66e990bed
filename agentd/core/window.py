"""One agent's exact run by windowed waveform relaxation, as a pure state machine (sans-I/O):
the node beside the lockstep's (agentd.core.node) for `[run] exchange = "window"`.

The run's steps are cut into windows of W steps. In window w the agent integrates all W
steps from the window's start state, using its in-neighbours' stage values of the whole
window from their previous iteration (Jacobi waveform relaxation); in the first iteration
each neighbour's value at the window's first point (which it sent at the end of the previous
window) is held for the whole window. It sends its own stage values of the window (and of
the next window's first point) in one message per iteration.

The lockstep solution is a fixed point: with the lockstep's values in, every agent computes
the lockstep's values out, the same floats in the same order (agentd.core.closed_loop). And
it is reached in finitely many iterations: a point's value depends only on the neighbours'
values at earlier points, so after iteration k the first k exchange points of the window are
the lockstep's, whatever the guess (usually far sooner: the iteration contracts like
(L T)^k / k!, T = W dt).

When is a window final? Agent k's output of iteration n is *unchanged* if it equals, bit for
bit, its output of iteration n - 1. If every agent is unchanged at one iteration m, the
outputs of m - 1 are a fixed point and stay so, and iteration m, computed from them, is the
lockstep's in every float (its samples and end state too, not only its outputs). So every
message carries, for every agent, the latest streak [first, last] of consecutive unchanged
iterations its sender knows of (reports are facts and merge by their latest `last`); a node
that knows a common iteration m in every agent's streak (max first <= min last) knows the
window is final, and its own iterations >= m are the lockstep's. It starts the next window
at once; its first message there carries m, so a neighbour learns the window is final one
hop later.

A restarted node resumes at a window boundary (its checkpoint) and replays: a neighbour
serves its iteration messages of its current and previous window and the final values of
its last windows; with every neighbour's final values in, one iteration gives the final
output. A message that is never used (stale, too far ahead, a duplicate) is dropped and
counted; two different values for one (window, iteration) of one sender stop the run.
"""

from __future__ import annotations

from array import array
from collections.abc import Sequence
from hashlib import blake2b
from typing import NamedTuple

from agentd.core.closed_loop import NonFiniteState, build_integrator
from agentd.core.node import Conflict, StageValue
from agentd.core.rk4 import STAGE_OFFSETS, STAGES
from agentd.core.samples import SampleLog, TelemetryBatch
from agentd.core.schedule import EXCHANGES, final_tag
from agentd.core.spec import AgentSpec, RunSettings, Topology

_new_tuple = tuple.__new__      # tuple.__new__(StageValue, (...)): StageValue(...) without
                                # its Python-level __new__ (agentd.core.node)

FINAL = 0                  # the iteration number of a message holding a window's final values
DEFAULT_WINDOW = 50        # steps per window (BENCHMARKS.md, "Exact runs across a LAN")
MAX_ITERATIONS = 1024      # own iteration messages a node serves per window (far above the
                           # iterations a window takes: 29 at W = 200, 75 at W = 2000)
KEPT_FINALS = 4            # final values of past windows served besides the checkpoints'
DROP_REASONS = ("stale window", "window too far ahead", "iteration too far ahead",
                "stale iteration", "duplicate", "unknown sender", "conflicting value",
                "bad window message")
SNAPSHOT_VERSION = 1
_NOTHING = 0               # streak bound "nothing known" (iterations count from 1)


class WindowMessage(NamedTuple):
    """An agent's stage values of one window, as computed in one iteration."""

    window: int
    iteration: int          # 1, 2, ...; FINAL: the window's final values
    fixed: int              # FINAL: this window's fixed-point iteration m; iteration 1: the
                            # previous window's (0 for window 0); else 0
    values: bytes           # little-endian f64, the outputs at the window's exchange points
                            # in order (fewer if the sender could not compute further)
    firsts: tuple[int, ...]  # per agent of the topology: its known streak of unchanged
    lasts: tuple[int, ...]   # iterations [first, last] (0, 0: nothing known)


class Window(NamedTuple):
    index: int
    first_step: int
    last_step: int          # exclusive: the next window's first step (n_steps: the run's end)


def windows_of(n_steps: int, size: int) -> int:
    return -(-n_steps // size)


def window_at(index: int, size: int, n_steps: int) -> Window:
    first = index * size
    return Window(index, first, min(first + size, n_steps))


class Computed(NamedTuple):
    """One iteration's computation: what the next one may start from."""

    inputs: list               # the neighbours' values used (bytes, or held tuples)
    values: bytes              # the own values
    steps: list                # per step computed: (integrator snapshot at its start,
                               # own values before it, samples before it)
    samples: list              # (step, y_n, signals) per sample taken
    failure: NonFiniteState | None   # the state went non-finite at the point computed last
    guessed: int | None        # the first exchange index where a neighbour's values ran
                               # short (its computation failed) and its last one was held


class WindowNode:
    def __init__(self, spec: AgentSpec, in_neighbours: Sequence[tuple[str, float]],
                 settings: RunSettings, agents: Sequence[str], *, window: int = DEFAULT_WINDOW,
                 telemetry_batch: int = 100, checkpoint_every: int = 0,
                 traced: bool = True) -> None:
        self.id = spec.id
        self.settings = settings
        self.neighbours = tuple(j for j, _ in in_neighbours)
        self.agents = tuple(agents)
        self._me = self.agents.index(self.id)
        self.integrator = build_integrator(spec, [w for _, w in in_neighbours], settings.dt,
                                           traced)
        self.log = SampleLog(spec.plant.state_size, spec.series)
        self._m = len(spec.plant.outputs)
        self._value_bytes = 8 * self._m
        self.size = window
        self.n_steps = settings.n_steps
        self.n_windows = windows_of(self.n_steps, window)
        self._mask = EXCHANGES[settings.coupling]
        self._final_tag = final_tag(self.n_steps)
        self.checkpoint_every = checkpoint_every
        # An honest in-neighbour is at most one iteration ahead per hop back to this node
        # (its iterations wait for this node's, transitively): a message further ahead is
        # dropped, and asked for again when it is needed (a restarted node replays).
        self._lead = len(self.agents) + 1
        # Windows between checkpoints (a restarted node replays at most that many, and
        # asks its neighbours for their final values of them).
        self._kept_finals = KEPT_FINALS + (-(-checkpoint_every // window)
                                           if checkpoint_every else 0)
        self._batch_size = telemetry_batch
        self._batch_first = 0
        self._batches: list[TelemetryBatch] = []
        self._snapshots: list[tuple[int, dict]] = []
        self._checkpointed = 0               # first step of the newest checkpoint's window
        self.dropped = 0
        self.drop_reasons = dict.fromkeys(DROP_REASONS, 0)
        self.conflict: Conflict | None = None
        self.stuck = False                   # a neighbour failed in this window: wait
        self.iterations: list[int] = []      # per final window: iterations this node ran
        self.fixed_points: list[int] = []    # per final window: its fixed-point iteration m
        self.sent = 0                        # messages handed out
        self.superseded = 0                  # ... received for the window just finished
        self.computed_steps = 0              # RK4 steps integrated, over all iterations
        self._finals: dict[int, WindowMessage] = {}
        self._served_before: dict[int, WindowMessage] = {}   # the previous window's
        # The neighbours' values at the first point of the window (window 0: the own
        # output, the only deterministic guess at hand).
        own0 = tuple(self.integrator.stage_output())
        self._begin(0, 0, {j: own0 for j in self.neighbours})

    # -- a window's state ------------------------------------------------------------------
    def _begin(self, index: int, previous_fixed: int,
               held: dict[str, tuple[float, ...] | None],
               before: dict[str, tuple[float, ...]] | None = None) -> None:
        """Start window `index` from the integrator's current state (its first step).
        `held`: the neighbours' values at its first point; `before`: theirs at the previous
        window's first point (window 2 on), for the first iteration's guess."""
        self.window = window_at(index, self.size, self.n_steps)
        a, b = self.window.first_step, self.window.last_step
        self._tags = [t for t in range(a * STAGES, b * STAGES + 1)
                      if t == b * STAGES or self._mask[t % STAGES]]
        self._heads = [(t // STAGES, t % STAGES) for t in self._tags]
        self._start = self.integrator.snapshot()
        self._held = held
        self._before = before or {}
        self.n = 0                           # the last iteration this node computed
        self._previous_fixed = previous_fixed
        self.fixed_at: int | None = None     # m, once the window is known final
        self._own: dict[int, WindowMessage] = {}
        # Per neighbour, its messages of iterations >= n - 1 (the next iteration's input,
        # and one of the window's fixed point once final), and the digests of the older
        # ones it used (to recognise a replay, and a second publisher's other values).
        self._inbox: dict[str, dict[int, WindowMessage]] = {j: {} for j in self.neighbours}
        self._used: dict[str, dict[int, bytes]] = {j: {} for j in self.neighbours}
        self._next: dict[str, dict[int, WindowMessage]] = {j: {} for j in self.neighbours}
        self._final_in: dict[str, WindowMessage] = {}
        self._seen: dict[str, int] = {}      # per neighbour, its latest iteration seen
        self._firsts = [_NOTHING] * len(self.agents)
        self._lasts = [_NOTHING] * len(self.agents)
        self._computed: Computed | None = None
        self._own_final = False

    @property
    def finished(self) -> bool:
        return self.window.index >= self.n_windows

    @property
    def step(self) -> int:
        """The first step whose values are not final yet (n_steps once finished)."""
        return self.n_steps if self.finished else self.window.first_step

    @property
    def tag(self) -> int:
        return self.step * STAGES

    @property
    def progress(self) -> tuple[int, int]:
        """(window, iteration): changes whenever the node gets on."""
        return self.window.index, self.n

    @property
    def state(self) -> list[float]:
        return list(self.integrator.y)

    @property
    def output_size(self) -> int:
        return self._m

    @property
    def most_points(self) -> int:
        """The most exchange points a window message may carry (a decoder's bound)."""
        return max(len(self._tags), self.size * STAGES + 1)

    @property
    def batches_ready(self) -> bool:
        return bool(self._batches)

    @property
    def held_messages(self) -> int:
        """Neighbour messages of this window held whole: at most N + 3 per neighbour of the
        current window (iterations n - 1 .. n + N + 1) and N + 2 of the next, whatever
        peers send (older iterations are kept as 16-byte digests, MAX_ITERATIONS at most)."""
        return sum(len(box) for box in (*self._inbox.values(), *self._next.values()))

    # -- the exchange ----------------------------------------------------------------------
    def deliver(self, sender: str, msg: WindowMessage) -> str | None:
        """Take an in-neighbour's message; returns the drop reason if it is not used."""
        if sender not in self._inbox:
            return self._drop("unknown sender")
        if (len(msg.firsts) != len(self.agents) or len(msg.lasts) != len(self.agents)
                or len(msg.values) % self._value_bytes or msg.iteration < 0
                or msg.window < 0 or msg.fixed < 0):
            return self._drop("bad window message")
        w = self.window.index
        if msg.window < w or self.finished:
            if msg.window == w - 1 or self.finished:
                self.superseded += 1      # a neighbour still iterating on a window this
                return "superseded"       # node already found final: expected, no drop
            return self._drop("stale window")
        if msg.window > w + 1 or msg.window >= self.n_windows:
            return self._drop("window too far ahead")   # (no window after the last)
        if msg.window == w + 1:
            if msg.iteration > self._lead:
                return self._drop("iteration too far ahead")
            if msg.iteration == 1 and msg.fixed > 0 and self.fixed_at is None:
                self.fixed_at = msg.fixed     # the sender found this window final
            return self._keep(self._next[sender], sender, msg)
        if msg.iteration == FINAL:
            if self.fixed_at is None and msg.fixed > 0:
                self.fixed_at = msg.fixed
            old = self._final_in.get(sender)
            if old is not None:
                return (self._conflict(sender, msg) if old.values != msg.values
                        else self._drop("duplicate"))
            self._final_in[sender] = msg
            return None
        if msg.iteration > self.n + self._lead:
            return self._drop("iteration too far ahead")
        if msg.iteration < self.n - 1:
            used = self._used[sender].get(msg.iteration)
            if used is not None and used != _digest(msg.values):
                return self._conflict(sender, msg)
            return self._drop("duplicate" if used is not None else "stale iteration")
        if msg.iteration > self._seen.get(sender, 0):
            self._seen[sender] = msg.iteration   # later than awaited: a gap (recovery)
        reason = self._keep(self._inbox[sender], sender, msg)
        if reason is None:
            self._merge(msg)
        return reason

    def _keep(self, box: dict[int, WindowMessage], sender: str,
              msg: WindowMessage) -> str | None:
        old = box.get(msg.iteration)
        if old is not None:
            return (self._conflict(sender, msg) if old.values != msg.values
                    else self._drop("duplicate"))
        if len(box) >= MAX_ITERATIONS:
            return self._drop("iteration too far ahead")
        box[msg.iteration] = msg
        return None

    def _merge(self, msg: WindowMessage) -> None:
        """Take the sender's reports of the other agents' streaks (the newest wins)."""
        firsts, lasts, me = self._firsts, self._lasts, self._me
        for k, (f, last) in enumerate(zip(msg.firsts, msg.lasts, strict=True)):
            if k != me and (last > lasts[k] or (last == lasts[k] and f > firsts[k])):
                firsts[k], lasts[k] = f, last
        self._detect()

    def _detect(self) -> None:
        """Every agent unchanged at one common iteration m: the window is final."""
        if self.fixed_at is None and all(self._lasts):
            m = max(self._firsts)
            if m <= min(self._lasts):
                self.fixed_at = m

    def _conflict(self, sender: str, msg: WindowMessage) -> str:
        if self.conflict is None:
            self.conflict = Conflict(sender, msg.window, msg.iteration)
        return self._drop("conflicting value")

    def refuse(self, reason: str) -> None:
        """Count a message the runner could not decode (reason: the runner's fixed set)."""
        self._drop(reason)

    def _drop(self, reason: str) -> str:
        self.dropped += 1
        self.drop_reasons[reason] = self.drop_reasons.get(reason, 0) + 1
        return reason

    # -- what the node waits for -----------------------------------------------------------
    def _input(self, j: str) -> bytes | tuple | None:
        """Neighbour j's values that the next iteration uses, if in: its iteration n, or
        its final values where those equal it (n >= m - 1)."""
        if self.n == 0:
            return self._held.get(j) or self._first_value(j)
        msg = self._inbox[j].get(self.n)
        if msg is not None:
            return msg.values
        final = self._final_in.get(j)
        if final is not None and self.fixed_at is not None and self.n >= self.fixed_at - 1:
            return final.values
        return None

    def _first_value(self, j: str) -> tuple[float, ...] | None:
        """j's value at the window's first point, from any of its messages of the window
        (the same floats in all: computed from the window's exact start state)."""
        for msg in (*self._inbox[j].values(), *([self._final_in[j]]
                                                 if j in self._final_in else [])):
            if msg.values:
                self._held[j] = value = _floats(msg.values[:self._value_bytes])
                return value
        return None

    def _all_final(self) -> bool:
        return len(self._final_in) == len(self.neighbours)

    def _final_now(self) -> bool:
        """The last iteration is final: computed from the neighbours' final values, its
        samples and end state are the lockstep's. (Iteration m - 1's values are final too,
        but were computed from iteration m - 2's: its law states need not be.)"""
        return self.n > 0 and (self._own_final or (
            self.fixed_at is not None and self.n >= self.fixed_at))

    def missing(self) -> tuple[str, int, int] | None:
        """(neighbour, window, iteration) of the first message the node waits for."""
        if self.finished or (self._final_now() and not self.stuck) or self._all_final():
            return None
        w = self.window.index
        for j in self.neighbours:
            if self.stuck:
                if j in self._final_in and not self._final_in[j].values:
                    return j, w, FINAL
                continue
            if self._input(j) is not None:
                continue
            if self.n == 0:
                return j, w, 1
            if self.fixed_at is not None and j in self._final_in:
                # j's iteration n is gone, its final values are in: with every
                # neighbour's final values one iteration gives the final output.
                for k in self.neighbours:
                    if k not in self._final_in:
                        return k, w, FINAL
            return j, w, self.n
        if self.stuck:
            return self.neighbours[0], w, FINAL
        return None

    def waits_after_gap(self, sender: str) -> bool:
        """True if the node waits for `sender` although a later message of it is in (the
        awaited one was lost: an honest sender publishes in order)."""
        want = self.missing()
        if want is None or want[0] != sender or want[2] == FINAL:
            return False
        return (self._seen.get(sender, 0) > want[2] or bool(self._next[sender])
                or sender in self._final_in)

    # -- iterating -------------------------------------------------------------------------
    def poll(self) -> list[WindowMessage]:
        """Iterate and move on as far as the delivered messages allow; the messages to
        publish, in order."""
        out: list[WindowMessage] = []
        while not self.finished and not self.stuck:
            if self._final_now():
                out.extend(self._finish_window())
                continue
            if self._all_final():
                inputs, all_final = [self._final_in[j].values for j in self.neighbours], True
            else:
                inputs = [self._input(j) for j in self.neighbours]
                if None in inputs:
                    break
                all_final = False
            if self.n == 0 and self.checkpoint_every and (
                    self.window.first_step >= self._checkpointed + self.checkpoint_every):
                self._checkpointed = self.window.first_step
                self._snapshots.append((self.window.first_step, self.snapshot()))
            out.append(self._iterate(inputs, all_final))
        self.sent += len(out)
        return out

    def _iterate(self, inputs: list, all_final: bool) -> WindowMessage:
        done = self._compute(inputs)
        n = self.n + 1
        me = self._me
        previous = self._computed
        if previous is not None and previous.values == done.values:   # unchanged at n
            if self._lasts[me] == n - 1 and self._firsts[me] <= n - 1:
                self._lasts[me] = n
            else:
                self._firsts[me], self._lasts[me] = n, n
        else:
            self._firsts[me], self._lasts[me] = n + 1, n               # an empty streak
        self.n, self._computed, self._own_final = n, done, all_final
        self._prune()
        self._detect()
        if all_final:
            # From every neighbour's final values: this node's final values, not its
            # iteration n (which it may not have computed in this order: a restart).
            return WindowMessage(self.window.index, FINAL, self.fixed_at or n, done.values,
                                 tuple(self._firsts), tuple(self._lasts))
        msg = WindowMessage(self.window.index, n, self._previous_fixed if n == 1 else 0,
                            done.values, tuple(self._firsts), tuple(self._lasts))
        self._own[n] = msg
        if len(self._own) > MAX_ITERATIONS:
            del self._own[min(self._own)]
        return msg

    def _prune(self) -> None:
        """Keep the neighbours' iterations >= n - 1 whole, the older ones as digests."""
        for j, box in self._inbox.items():
            old = [k for k in box if k < self.n - 1]
            if old:
                used = self._used[j]
                for k in old:
                    used[k] = _digest(box.pop(k).values)
                while len(used) > MAX_ITERATIONS:
                    del used[min(used)]

    def _compute(self, inputs: list) -> Computed:
        """The window integrated with the neighbours' values `inputs`. The points before
        the first one whose inputs changed since the last iteration compute the same
        floats: the computation resumes from the start of that point's step."""
        vb, tags = self._value_bytes, self._tags
        a, b = self.window.first_step, self.window.last_step
        integ, previous = self.integrator, self._computed
        resume = 0                                       # window-relative step
        if previous is not None and all(isinstance(x, bytes) for x in previous.inputs):
            change = _first_change(previous.inputs, inputs, vb)
            if change is None:
                return previous._replace(inputs=inputs)  # the same inputs: the same result
            resume = min(tags[min(change, len(tags) - 1)] // STAGES - a,
                         len(previous.steps) - 1)
        if resume > 0:
            snap, first_e, kept_samples = previous.steps[resume]
            integ.restore(snap)
            values = array("d")
            values.frombytes(previous.values[:first_e * vb])
            samples, steps = previous.samples[:kept_samples], previous.steps[:resume]
        else:
            integ.restore(self._start)
            values, samples, steps = array("d"), [], []
            first_e = 0
        # The neighbours' stage values at every exchange point from first_e on, as the
        # lists advance() takes (one StageValue per neighbour, in neighbour order).
        columns, guessed = [], None
        for j, x in zip(self.neighbours, inputs, strict=True):
            column, short = self._stage_values(j, x, first_e)
            columns.append(column)
            if short is not None and (guessed is None or short < guessed):
                guessed = short
        at = list(zip(*columns, strict=True)) if columns else [()] * (len(tags) - first_e)
        end_tag, last_window = b * STAGES, b == self.n_steps
        failure, held = None, ()
        mask, final_tag_, m = self._mask, self._final_tag, self._m
        e = 0
        extend, output, advance, snapshot = (values.extend, integ.stage_output, integ.advance,
                                             integ.snapshot)
        for tag in range((a + resume) * STAGES, end_tag + 1):
            stage = tag % STAGES
            if stage == 0 and tag < end_tag:
                steps.append((snapshot(), len(values) // m, len(samples)))
            if tag == end_tag or mask[stage]:
                try:
                    extend(output())
                except NonFiniteState as exc:
                    exc.agent, failure = self.id, exc
                    break
                if tag == end_tag and not last_window:
                    break                           # the next window's first point
                held = at[e]
                e += 1
            try:
                if stage:
                    advance(held)
                else:
                    y_n = integ.y
                    samples.append((tag // STAGES, y_n, advance(held, tag != final_tag_)))
            except NonFiniteState as exc:
                exc.agent, failure = self.id, exc
                break
        self.computed_steps += len(steps) - resume
        return Computed(inputs, values.tobytes(), steps, samples, failure, guessed)

    def _stage_values(self, j: str, x: bytes | tuple, first: int
                      ) -> tuple[list[StageValue], int | None]:
        """Neighbour j's stage values at the exchange points from `first` on, and the first
        exchange index where its values ran short (its last one is held from there), if
        they did. `x`: its values (bytes of a message) or the first iteration's guess."""
        m, heads = self._m, self._heads[first:]
        if isinstance(x, tuple):
            before = self._before.get(j)
            if before is None:                            # the first-point value held
                return [StageValue(step, stage, *x) for step, stage in heads], None
            # The secant through the neighbour's values at this window's and the previous
            # window's first points, extrapolated over the window (the same floats on
            # every node, a restarted one's too: both points are exact values).
            slope = [(c - p) / self.size for c, p in zip(x, before, strict=True)]
            a = self.window.first_step
            return [StageValue(step, stage, *(c + k * ((step - a) + STAGE_OFFSETS[stage])
                                              for c, k in zip(x, slope, strict=True)))
                    for step, stage in heads], None
        floats = array("d")
        floats.frombytes(x)
        count = len(floats) // m
        if m == 1:
            column = [_new_tuple(StageValue, (step, stage, v))
                      for (step, stage), v in zip(heads, floats[first:count], strict=False)]
        elif m == 2:
            column = [_new_tuple(StageValue, (step, stage, p, q)) for (step, stage), p, q in
                      zip(heads, floats[2 * first:2 * count:2],
                          floats[2 * first + 1:2 * count:2], strict=False)]
        else:
            column = [StageValue(step, stage, *floats[e * m:e * m + m])
                      for e, (step, stage) in enumerate(heads[:max(0, count - first)],
                                                        start=first)]
        if count >= len(self._tags):
            return column, None
        last = (tuple(floats[(count - 1) * m:count * m]) if count
                else self._held.get(j) or self._first_value(j))
        column += [StageValue(step, stage, *last) for step, stage in
                   self._heads[max(first, count):]]
        return column, max(first, count)

    def _finish_window(self) -> list[WindowMessage]:
        """The window is final: its samples go to the log (batches cut as the lockstep
        cuts them), and the next window begins from the integrator's state, which the
        last computation left at the window's end."""
        done, w = self._computed, self.window
        m = self.fixed_at if self.fixed_at is not None else self.n
        final = WindowMessage(w.index, FINAL, m, done.values, tuple(self._firsts),
                              tuple(self._lasts))
        self.iterations.append(self.n)
        self.fixed_points.append(m)
        limit = None
        if done.guessed is not None:       # a neighbour failed: samples up to its failure
            limit = self._tags[done.guessed]
        dt, log = self.settings.dt, self.log
        for step, y, signals in done.samples:
            if limit is not None and step * STAGES >= limit:
                break
            log.append(step * dt, y, signals)
            if step + 1 - self._batch_first == self._batch_size or step == self.n_steps:
                self._batches.append(log.cut(self.id, self._batch_first,
                                             step == self.n_steps, self.dropped))
                self._batch_first = step + 1
        if done.failure is not None and (limit is None
                                         or done.failure.step * STAGES < limit):
            raise done.failure             # the lockstep fails here too
        if limit is not None:
            # The lockstep waits here for a neighbour whose state went non-finite (the run
            # is stopped for it): so does this node.
            self.stuck = True
            self._final_in.clear()
            return []
        # The neighbours' values at the next window's first point: the last of their
        # final values (any of their messages of an iteration >= m - 1).
        held: dict[str, tuple[float, ...] | None] = {}
        for j in self.neighbours:
            source = self._final_in.get(j)
            if source is None:
                later = [k for k in self._inbox[j] if k >= m - 1]
                source = self._inbox[j][min(later)] if later else None
            held[j] = (_floats(source.values[-self._value_bytes:])
                       if source is not None and len(source.values) == len(done.values)
                       else None)
        self._finals[w.index] = final
        for k in [k for k in self._finals if k < w.index - self._kept_finals]:
            del self._finals[k]
        self._served_before = self._own
        upcoming = self._next
        before = dict(self._held) if w.index >= 1 else None    # window 0's held: a guess
        self._begin(w.index + 1, m, held, before)
        if self.finished:
            return [final]                 # the last window: say it is final
        for j, box in upcoming.items():
            for msg in box.values():
                self.deliver(j, msg)
        return []

    # -- serving, telemetry, checkpoints ---------------------------------------------------
    def served(self, window: int, iteration: int) -> WindowMessage | None:
        """The node's message for (window, iteration) if it still holds it, else the
        window's final values if it knows them (recovery, and restarted neighbours)."""
        if not self.finished and window == self.window.index:
            if iteration != FINAL and iteration in self._own:
                return self._own[iteration]
            if self._final_now():
                done = self._computed
                return WindowMessage(window, FINAL, self.fixed_at or self.n, done.values,
                                     tuple(self._firsts), tuple(self._lasts))
            return None
        if window == self.window.index - 1 and iteration in self._served_before:
            return self._served_before[iteration]
        return self._finals.get(window)

    def failed_batch(self, reason: str) -> TelemetryBatch:
        return self.log.cut(self.id, self._batch_first, False, self.dropped, reason)

    def take_batches(self) -> list[TelemetryBatch]:
        batches, self._batches = self._batches, []
        return batches

    def take_snapshots(self) -> list[tuple[int, dict]]:
        """Snapshots taken at window boundaries every checkpoint_every steps (step, data)."""
        snaps, self._snapshots = self._snapshots, []
        return snaps

    def snapshot(self) -> dict:
        """The node at the start of its current window, before its first iteration, as
        plain data (restore() gives back the same node there)."""
        if self.n != 0:
            raise RuntimeError("a window node is snapshot at a window's start only")
        return {
            "version": SNAPSHOT_VERSION, "kind": "window", "id": self.id,
            "window": self.window.index, "size": self.size,
            "integrator": self.integrator.snapshot(),
            "held": {j: list(v) for j, v in self._held.items() if v is not None},
            "before": {j: list(v) for j, v in self._before.items()},
            "previous_fixed": self._previous_fixed,
            "finals": [[k, msg.fixed, msg.values.hex()] for k, msg in self._finals.items()],
            "log": {k: list(c) for k, c in self.log.columns.items()},
            "batch_first": self._batch_first, "checkpointed": self._checkpointed,
            "dropped": self.dropped, "drop_reasons": dict(self.drop_reasons),
            "iterations": list(self.iterations), "fixed_points": list(self.fixed_points),
        }

    def restore(self, snap: dict) -> None:
        if (snap.get("version") != SNAPSHOT_VERSION or snap.get("kind") != "window"
                or snap.get("id") != self.id or snap.get("size") != self.size):
            raise ValueError(f"not a window snapshot of agent {self.id!r} with window "
                             f"{self.size} (version {SNAPSHOT_VERSION})")
        self.integrator.restore(snap["integrator"])
        empty = (_NOTHING,) * len(self.agents)
        self._finals = {k: WindowMessage(k, FINAL, fixed, bytes.fromhex(v), empty, empty)
                        for k, fixed, v in snap["finals"]}
        self._served_before = {}
        for k, col in self.log.columns.items():
            del col[:]
            col.extend(snap["log"][k])
        self._batch_first, self._checkpointed = snap["batch_first"], snap["checkpointed"]
        self.dropped = snap["dropped"]
        self.drop_reasons = {**dict.fromkeys(DROP_REASONS, 0), **snap["drop_reasons"]}
        self.iterations, self.fixed_points = snap["iterations"], snap["fixed_points"]
        self._batches, self._snapshots, self.stuck = [], [], False
        self._begin(snap["window"], snap["previous_fixed"],
                    {j: tuple(snap["held"][j]) if j in snap["held"] else None
                     for j in self.neighbours},
                    {j: tuple(v) for j, v in snap["before"].items()})


def _digest(values: bytes) -> bytes:
    return blake2b(values, digest_size=16).digest()


def _floats(raw: bytes) -> tuple[float, ...]:
    floats = array("d")
    floats.frombytes(raw)
    return tuple(floats)


def _first_change(old: list, new: list, value_bytes: int) -> int | None:
    """The first exchange index at which any neighbour's values differ between two
    iterations (bit for bit; a shorter list differs where it ends), None if none does."""
    first = None
    for a, b in zip(old, new, strict=True):
        if not isinstance(b, bytes):
            return 0
        if a == b:
            continue
        n = min(len(a), len(b))
        if a[:n] == b[:n]:
            at = n
        else:
            lo, hi = 0, n                  # a[:lo] == b[:lo], a[:hi] != b[:hi]
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if a[lo:mid] == b[lo:mid]:
                    lo = mid
                else:
                    hi = mid
            at = lo
        index = at // value_bytes
        first = index if first is None else min(first, index)
    return first


def build_window_node(topo: Topology, agent_id: str, *, checkpoints: bool = True,
                      traced: bool = True) -> WindowNode:
    """The window node of one agent of a topology, as every runner builds it
    (`checkpoints` False: no snapshots, for a run without a run directory)."""
    d = topo.deployment
    return WindowNode(topo.agent(agent_id), topo.graph.in_neighbours(agent_id), topo.settings,
                      [a.id for a in topo.agents], window=d.window,
                      telemetry_batch=d.telemetry_batch,
                      checkpoint_every=d.checkpoint_every if checkpoints else 0, traced=traced)
