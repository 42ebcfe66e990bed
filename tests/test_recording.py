"""Telemetry batches written together (one send_columns per entity, as the observer does per
drain) give the same recording as batches written one by one, rows already present left out."""

from __future__ import annotations

import random

import numpy as np
import pytest

from agentd.core.memory_network import MemoryNetwork
from agentd.core.node import build_node
from agentd.formats import recording, rrd
from agentd.formats.topology import load, with_overrides

from conftest import FIRST, SECOND


def batches_of(topo) -> list:
    nodes = {a.id: build_node(topo, a.id) for a in topo.agents}
    MemoryNetwork(nodes).run()
    return [b for node in nodes.values() for b in node.take_batches()]


def written(path, topo, groups, present=None) -> tuple[rrd.Recording, int]:
    rec = recording.open_recording(str(path), topo, "test")
    scalars = sum(recording.log_batches(rec, topo, group, present) for group in groups)
    counts: dict[str, int] = {}
    for group in groups:
        for b in group:
            counts[b.agent] = counts.get(b.agent, 0) + 1
    recording.log_contents(rec, counts)        # as the observer does last
    rec.flush()
    rec.disconnect()
    # Rows left out (`present`: in an earlier segment) make this a segment, not a whole
    # recording, which its digests would refuse as incomplete.
    return rrd.read(str(path), verify=present is None), scalars


def same(a: rrd.Recording, b: rrd.Recording) -> None:
    assert a.series.keys() == b.series.keys()
    for path, (steps, values) in a.series.items():
        other_steps, other_values = b.series[path]
        assert np.array_equal(steps, other_steps), path
        assert values.tobytes() == other_values.tobytes(), path
        assert np.array_equal(a.times[path], b.times[path]), path


def test_batches_written_together_equal_batches_written_one_by_one(tmp_path):
    topo = with_overrides(load(SECOND), t_end=3.5)            # 351 samples: 4 batches each
    batches = batches_of(topo)
    assert len(batches) == 4 * 4
    shuffled = batches[:]
    random.Random(3).shuffle(shuffled)                        # arrival order is not step order
    one_by_one, n1 = written(tmp_path / "a.rrd", topo, [[b] for b in shuffled])
    together, n2 = written(tmp_path / "b.rrd", topo, [shuffled[:7], shuffled[7:]])
    assert n1 == n2 == sum(b.count for b in batches) * len(recording.batch_series(
        topo, batches[0]))
    same(one_by_one, together)
    assert len(one_by_one.series["x/1"][0]) == topo.settings.n_steps + 1


def test_rows_already_present_are_left_out_of_batches_written_together(tmp_path):
    topo = with_overrides(load(SECOND), t_end=3.5)
    batches = batches_of(topo)
    full, _ = written(tmp_path / "full.rrd", topo, [batches])
    present = {"x/1": set(range(0, 150)), "u/2": set(range(351))}  # u/2 entirely present
    partial, scalars = written(tmp_path / "part.rrd", topo, [batches], present)
    assert scalars == sum(len(full.series[p][0]) for p in full.series) - 150 - 351
    assert "u/2" not in partial.series
    steps, values = partial.series["x/1"]
    assert steps.tolist() == list(range(150, 351))
    assert values.tobytes() == full.series["x/1"][1][150:].tobytes()


def test_a_segment_cut_short_mid_frame_is_cut_back_to_its_whole_frames(tmp_path):
    """A writer killed mid-frame (host B of test_lan's resume test): Rerun reads none of
    the file; cut back to its whole frames it reads, and holds what the merge keeps (a
    resumed observer then records exactly the rows it lacks, never a row twice)."""
    import os
    import subprocess
    import sys

    from agentd.formats import rrd
    whole = tmp_path / "whole.rrd"
    done = subprocess.run([sys.executable, "-m", "agentd", "simulate", str(FIRST),
                           "--t-end", "5", "--record", str(whole)], capture_output=True)
    assert done.returncode in (0, 1), done.stderr
    full = rrd.read(str(whole))
    seg = tmp_path / "r.rrd.part0"
    seg.write_bytes(whole.read_bytes()[: int(whole.stat().st_size * 0.6)])
    try:
        rrd.read(str(seg))
        pytest.fail("a file cut at 60 % read whole")     # not mid-frame: pick another cut
    except rrd.RecordingError as exc:
        assert rrd.cut_to_whole_frames(seg, str(exc))
    assert not rrd.cut_to_whole_frames(seg, "some other error")
    kept = rrd.read(str(seg))
    assert 0 < sum(len(s) for s, _ in kept.series.values()) < sum(
        len(s) for s, _ in full.series.values())
    for entity, (steps, _) in kept.series.items():   # a prefix of what was written
        assert set(steps.tolist()) <= set(full.series[entity][0].tolist())
    assert os.path.getsize(seg) < int(whole.stat().st_size * 0.6)
