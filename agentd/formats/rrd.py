"""Read an agentd recording back (tests, benchmarks, users' own analysis).

Uses rerun.chunk.RrdReader, which also reads what was flushed by a writer that was killed.
A recording is one file, or, while its run is unfinished (or its observer was killed), the
segments `<path>.part<k>` that the observer merges into `<path>` at the end; `read` takes
whichever is there.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rerun.chunk import RrdReader


class RecordingError(ValueError):
    """A file that is not a readable agentd recording; the message names it and says why."""


# The run facts a plot or an export needs, with their types (static `/run`).
FACTS = {"name": str, "order": int, "dt": float, "t_end": float, "agents": list,
         "predicted": float, "omega": list, "series": list, "columns": list}
LIST_FACTS = ("agents", "omega", "series", "columns", "predicted_outputs", "predicted_start",
              "outputs", "laws", "plants", "notes")
"""Run facts that are lists even when they hold one entry."""


@dataclass
class Recording:
    series: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    """entity path (no leading '/') -> (step indices, values), sorted by step."""
    static: dict[str, dict[str, list]] = field(default_factory=dict)
    """entity path -> column name -> values, for static data such as the graph."""
    times: dict[str, np.ndarray] = field(default_factory=dict)
    """entity path -> sim_time in seconds (recorded as whole nanoseconds), by step."""
    digests: dict[str, dict[int, tuple[str, int]]] = field(default_factory=dict)
    """agent id -> first step of a batch -> (its digest, its number of steps)."""
    failures: list[tuple[str, float, str]] = field(default_factory=list)
    """(agent id, sim_time in seconds, text) of every agent that failed, by time."""

    @property
    def run(self) -> dict:
        """The run's facts (name, order, dt, t_end, coupling, agents, predicted, omega)."""
        out = {}
        for k, v in self.static.get("run", {}).items():
            if v and isinstance(v[0], list) and v[0]:
                out[k] = v[0][0] if len(v[0]) == 1 and k not in LIST_FACTS else v[0]
            elif k in LIST_FACTS and v and isinstance(v[0], list):
                out[k] = []
        return out

    def agent_series(self, agent: str) -> list[str]:
        """The recorded per-step entities of one agent, in its sample order (the run
        facts' `series`)."""
        return [e for e in self.run.get("series", [])
                if isinstance(e, str) and e.split("/")[1:2] == [agent]]

    def agent_columns(self, agent: str) -> list[tuple[str, str]]:
        """(export column, entity) of one agent's recorded series, in sample order."""
        facts = self.run
        pairs = zip(facts.get("columns", []), facts.get("series", []), strict=False)
        return [(k, e) for k, e in pairs
                if isinstance(e, str) and e.split("/")[1:2] == [agent]]

    def theta_entities(self, agent: str) -> list[str]:
        """The recorded estimate series of one agent: `theta_hat/<id>`, or
        `theta_hat/<id>/<k>` in k's order for vector estimates."""
        return [e for e in self.agent_series(agent) if e.startswith("theta_hat/")]

    def steps(self, path: str) -> np.ndarray:
        return self.series[path][0]

    def values(self, path: str) -> np.ndarray:
        return self.series[path][1]


def segments(path: str) -> list[Path]:
    """The unmerged segments of a recording, in order."""
    found = Path(path).parent.glob(Path(path).name + ".part*")
    return sorted((p for p in found if p.suffix[5:].isdigit()), key=lambda p: int(p.suffix[5:]))


# A writer killed mid-frame leaves a last message cut short; Rerun then reads none of the
# file, while `rerun rrd optimize --continue-on-error` (compact) keeps the frames before it.
_CUT_SHORT = re.compile(r"Message payload \(start (\d+), length \d+\) exceeds file size")
MESSAGE_HEADER = 16       # an RRD message's header before its payload: kind, length (u64)


def cut_to_whole_frames(path: Path, why: str) -> bool:
    """Truncate a segment whose last message is cut short (`why`: Rerun's error) to the
    frames before it, which the merge keeps as well; False if `why` is another error."""
    m = _CUT_SHORT.search(why)
    if m is None or int(m.group(1)) < MESSAGE_HEADER:
        return False
    os.truncate(path, int(m.group(1)) - MESSAGE_HEADER)
    return True


def compact(parts: list[Path], target: str, timeout: float = 120.0) -> str | None:
    """Merge and compact recording files into `target` with the Rerun CLI (`rerun rrd
    optimize`), atomically; returns None on success, else why it failed (inputs kept)."""
    native = Path(sys.executable).with_name("rerun")      # the CLI rerun-sdk installs
    cli = [str(native)] if native.exists() else [sys.executable, "-m", "rerun"]
    tmp = f"{target}.merging"
    cmd = [*cli, "rrd", "optimize", "--continue-on-error", *map(str, parts), "-o", tmp]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc)
    if done.returncode != 0 or not os.path.exists(tmp):
        return done.stderr.strip()[-300:] or f"exit {done.returncode}"
    os.replace(tmp, target)
    for part in parts:
        if str(part) != target:
            part.unlink(missing_ok=True)
    return None


def sources(path: str) -> list[Path]:
    return [Path(path)] if Path(path).exists() else segments(path)


def read(path: str, verify: bool = True) -> Recording:
    """The recording at `path` (or its segments); RecordingError if it cannot be read (not
    an RRD file, cut short or damaged beyond its whole frames, a directory) or, with
    `verify`, if what it holds differs from its digests (the observer reads its own
    segments, cut wherever its writer was killed, without)."""
    files = sources(path)
    if not files:
        raise FileNotFoundError(path)
    try:
        rec = _read(files)
    except (RuntimeError, OSError, ValueError, KeyError, TypeError, IndexError) as exc:
        why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if _CUT_SHORT.search(why):
            why += ("; its whole frames are recovered by `rerun rrd optimize "
                    "--continue-on-error FILE -o NEW.rrd`")
        raise RecordingError(f"{path}: not a readable recording ({why})") from None
    whole = files == [Path(path)] and not Path(path).suffix[5:].isdigit()   # not a .part<k>
    damaged = _damaged_batch(rec, whole) if verify else None
    if damaged is not None:
        raise RecordingError(f"{path}: damaged: {damaged} does not match the recording's "
                             "digests")
    return rec


def _damaged_batch(rec: Recording, whole: bool) -> str | None:
    """What of the recording differs from its digests ("agent 3, steps 500-599"), or None.
    Every series must be one of the run's agents' (no renamed entity), each step once at
    its time n dt, and covered by a digest (or by a failed agent's last samples). A whole
    recording (`whole`: one merged file) must hold every batch it has a digest of
    completely, in every signal of its agent; the segments of an unfinished run may end
    anywhere, so there a batch whose rows are not all in is not checked: what is missing
    is missing, never misread. A recording from before digests is not checked."""
    from agentd.core.telemetry_check import digest, facts_digest
    facts = rec.run
    recorded = rec.static.get("digest/run", {}).get("blake2b")
    if not recorded:
        return "the run facts' digest" if rec.digests else None
    if [facts_digest(facts)] != recorded[0]:
        return "the run facts"
    order, dt, agents = facts.get("order"), facts.get("dt"), facts.get("agents")
    if (not isinstance(order, int) or isinstance(order, bool) or not isinstance(dt, float)
            or not isinstance(agents, list)):
        return "the run facts"
    contents = rec.static.get("digest/contents", {})
    counts = dict(zip(*(contents.get(k, [[]])[0] for k in ("agents", "batches")),
                      strict=False))
    if whole and not counts:
        return "the list of its batches"
    owned: set[str] = set()
    for agent in map(str, agents):
        entities = rec.agent_series(agent)
        owned.update(entities, [f"dropped/{agent}"])
        batches = rec.digests.get(agent, {})
        if whole and len(batches) < counts.get(agent, 0):
            return f"agent {agent}'s batches ({len(batches)} of {counts.get(agent, 0)})"
        ranges = [np.arange(f, f + n) for f, (_, n) in batches.items()]
        end = max((f + n for f, (_, n) in batches.items()), default=0)
        for who, t, _ in rec.failures:    # a failed agent's last samples: no digest
            if who == agent:
                ranges.append(np.arange(end, round(t / dt)))
        covered = np.concatenate(ranges) if ranges else np.zeros(0, dtype=np.int64)
        for entity in [*entities, f"dropped/{agent}"]:
            if entity not in rec.series:
                if whole and batches:
                    return f"agent {agent}'s series {entity} is missing:"
                continue
            steps = rec.series[entity][0]
            if (len(np.unique(steps)) != len(steps) or not np.isin(steps, covered).all()
                    or not np.array_equal(np.rint(rec.times[entity] * 1e9),
                                          np.rint(steps * dt * 1e9))):
                return f"agent {agent}'s steps or times ({entity})"
        for first, (expected, count) in sorted(batches.items()):
            columns, rows = [], []
            for entity in entities:
                steps, values = rec.series.get(entity, (np.zeros(0, dtype=np.int64), None))
                lo, hi = np.searchsorted(steps, [first, first + count])
                rows.append(hi - lo)
                if hi - lo == count:
                    columns.append(np.ascontiguousarray(values[lo:hi]).tobytes())
            if all(n == count for n in rows):
                if digest(columns).hex() != expected:
                    return f"agent {agent}, steps {first}-{first + count - 1},"
            elif whole and any(rows):        # none at all: its rows never came
                return f"agent {agent}, steps {first}-{first + count - 1} (incomplete),"
    unknown = sorted(set(rec.series) - owned)
    if unknown:
        return f"series {unknown[0]!r} (of no agent of the run)"
    return None


def checked(path: str, rec: Recording) -> Recording:
    """`rec` if it holds an agentd run's facts of the right types, else RecordingError (a
    Rerun file of something else, or damage that left the facts unreadable)."""
    facts = rec.run
    if not facts:
        raise RecordingError(f"{path}: not an agentd recording (no /run facts)")
    for name, kind in FACTS.items():
        value = facts.get(name)
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            continue
        if not isinstance(value, kind) or isinstance(value, bool):
            raise RecordingError(f"{path}: not an agentd recording (run fact {name!r} "
                                 "missing or damaged)")
    if (any(not isinstance(a, str) for a in facts["agents"])
            or len(facts["omega"]) != len(facts["agents"])
            or len(facts["series"]) != len(facts["columns"])):
        raise RecordingError(f"{path}: not an agentd recording (run facts damaged)")
    return rec


def _read(files: list[Path]) -> Recording:
    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    out = Recording()
    with warnings.catch_warnings():     # a segment of a killed writer has no footer: expected
        warnings.simplefilter("ignore")
        readers = [RrdReader(str(f)) for f in files]
    chunks = (c for r in readers for c in r.stream().to_chunks())
    for chunk in chunks:
        entity = chunk.entity_path.lstrip("/")
        batch = chunk.to_record_batch()
        if chunk.is_static:
            for name in batch.schema.names:
                if not name.startswith("rerun."):
                    out.static.setdefault(entity, {})[name] = batch.column(name).to_pylist()
            continue
        if entity.startswith("failure/") and "TextLog:text" in batch.schema.names:
            nanos = batch.column("sim_time").cast("int64").to_pylist()
            texts = batch.column("TextLog:text").to_pylist()
            out.failures += [(entity[len("failure/"):], n / 1e9, str(t[0]))
                             for n, t in zip(nanos, texts, strict=True)]
            continue
        if "blake2b" in batch.schema.names and entity.startswith("digest/"):
            _take_digests(out, entity[len("digest/"):], batch)
            continue
        if "Scalars:scalars" not in batch.schema.names:
            continue
        steps = np.asarray(batch.column("step").to_numpy(zero_copy_only=False), dtype=np.int64)
        values = batch.column("Scalars:scalars").flatten().to_numpy(zero_copy_only=False)
        nanos = batch.column("sim_time").cast("int64").to_numpy(zero_copy_only=False)
        parts.setdefault(entity, []).append((steps, np.asarray(values, dtype=np.float64),
                                             np.asarray(nanos, dtype=np.int64)))
    out.failures = sorted(set(out.failures), key=lambda f: (f[1], f[0]))
    for entity, chunks in parts.items():
        steps = np.concatenate([c[0] for c in chunks])
        values = np.concatenate([c[1] for c in chunks])
        nanos = np.concatenate([c[2] for c in chunks])
        order = np.argsort(steps, kind="stable")
        out.series[entity] = (steps[order], values[order])
        out.times[entity] = nanos[order] / 1e9
    return out


def _take_digests(out: Recording, agent: str, batch) -> None:
    """The digests of one chunk of `/digest/<agent>`; one first step with two different
    digests is damage (ValueError)."""
    steps = batch.column("step").to_pylist()
    hexes = batch.column("blake2b").to_pylist()
    counts = batch.column("count").to_pylist()
    known = out.digests.setdefault(agent, {})
    for step, hexed, count in zip(steps, hexes, counts, strict=True):
        entry = (str(hexed[0]), int(count[0]))
        if known.setdefault(int(step), entry) != entry:
            raise ValueError(f"two digests for agent {agent}'s batch at step {step}")


def read_isolated(path: str, timeout: float = 1800.0) -> Recording:
    """`read` in a child process, for files of unknown origin: Rerun's decoder aborts the
    whole process (a Rust panic) on some damaged files, which here is a RecordingError."""
    import msgpack
    env = {**os.environ, "RUST_BACKTRACE": "0"}
    try:
        done = subprocess.run([sys.executable, "-m", "agentd.formats.rrd", path],
                              capture_output=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        raise RecordingError(f"{path}: not read within {timeout:g} s") from None
    if done.returncode == 2:
        lines = done.stderr.decode(errors="replace").strip().splitlines()
        raise RecordingError(lines[-1] if lines else f"{path}: not a readable recording")
    if done.returncode != 0:
        raise RecordingError(f"{path}: not a readable recording (Rerun's decoder stopped on "
                             "it: the file is damaged)")
    data = msgpack.unpackb(done.stdout, raw=False)
    out = Recording(static=data["static"], failures=[tuple(f) for f in data["failures"]],
                    digests={a: {int(k): tuple(v) for k, v in d}
                             for a, d in data["digests"].items()})
    for entity, (steps, values, times) in data["series"].items():
        out.series[entity] = (np.frombuffer(steps, dtype=np.int64),
                              np.frombuffer(values, dtype=np.float64))
        out.times[entity] = np.frombuffer(times, dtype=np.float64)
    return out


def _serve_read(path: str) -> int:
    """The child of read_isolated: the recording as msgpack on stdout (plain data only)."""
    import msgpack
    try:
        rec = read(path)
    except RecordingError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    data = {"static": rec.static, "failures": rec.failures,
            "digests": {a: list(d.items()) for a, d in rec.digests.items()},
            "series": {e: (np.ascontiguousarray(s, dtype=np.int64).tobytes(),
                           np.ascontiguousarray(v, dtype=np.float64).tobytes(),
                           np.ascontiguousarray(rec.times[e], dtype=np.float64).tobytes())
                       for e, (s, v) in rec.series.items()}}
    sys.stdout.buffer.write(msgpack.packb(data, use_bin_type=True))
    return 0


if __name__ == "__main__":
    sys.exit(_serve_read(sys.argv[1]))
