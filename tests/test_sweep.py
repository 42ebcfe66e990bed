"""`agentd sweep`: the grid, the metrics of a run, and the files a sweep writes."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from agentd.core.metrics import run_metrics, settling_time, trajectory_metrics
from agentd.core.reference import simulate
from agentd.formats.sweep import GridError, grid, split_values
from agentd.formats.topology import load

from conftest import FIRST, ROOT, agentd, in_process

LINEAR = ROOT / "topologies" / "linear-consensus.toml"


def test_a_grid_is_every_combination_in_the_order_given():
    paths, points = grid(["network.delay=0.02,0.05", "defaults.c=1,2,3"])
    assert paths == ["network.delay", "defaults.c"]
    assert points == [(d, c) for d in ("0.02", "0.05") for c in ("1", "2", "3")]
    assert split_values('[1, 2],"a,b", 3') == ["[1, 2]", '"a,b"', "3"]
    for bad, needle in ((["nonsense"], "PATH=V1,V2"), (["a=1,", "b=2"], "empty value"),
                        (["a=1,2", "a=3,4"], "swept twice"), ([], "at least one")):
        with pytest.raises(GridError, match=needle):
            grid(bad)


def test_the_metrics_of_a_run_are_its_error_settling_and_effort():
    t = np.arange(5) * 0.5
    error = np.array([3.0, 1.0, 0.5, 0.01, 0.001])
    assert settling_time(t, error, 0.1) == 1.5 and settling_time(t, error, 5.0) == 0.0
    assert settling_time(t, np.array([1.0, 0.0, 0.0, 0.0, 2.0]), 0.5) is None
    outputs = [np.array([[1.0], [2.0]]), np.array([[3.0], [2.5]])]
    inputs = [np.array([[1.0], [0.0]]), np.array([[-2.0], [0.0]])]
    m = run_metrics(np.array([0.0, 0.1]), outputs, inputs, None, 0.6, 0.1)
    assert m["final_error"] == 0.5 and m["settling_time"] == 0.1
    assert m["effort"] == pytest.approx((1.0 + 4.0) * 0.1) and m["max_u"] == 2.0
    topo = load(LINEAR, overrides=["run.t_end=30.0"])
    got = trajectory_metrics(topo, {i: log.columns for i, log in simulate(topo).samples.items()})
    assert got["final_error"] < 1e-6 and 0 < got["settling_time"] < 30 and got["effort"] > 0


def test_a_bad_grid_value_is_refused_before_any_point_runs(tmp_path):
    done = in_process("sweep", LINEAR, "--set", "run.execution=realtime", "--set",
                      "network.loss=0.1,1.5", "-o", tmp_path / "out")
    assert done.returncode == 2, done.stderr
    assert done.stderr.splitlines() == [
        f"error: {LINEAR}: [network]: network.loss: must be in [0, 1), got 1.5 (grid point "
        "network.loss=1.5)"]
    assert not (tmp_path / "out").exists()


def test_a_sweep_of_delay_and_loss_writes_the_table_and_the_plots(tmp_path):
    """Paper case 1 as sampled agents to t = 5, 5 delays x 3 loss rates (the README's
    grid, shorter) in two workers: one row per point with its metrics and losses, the same
    numbers in the Parquet file, a plot per metric and a heat map per metric."""
    out = tmp_path / "sweep"
    delays, losses = ["0.01", "0.02", "0.05", "0.1", "0.2"], ["0", "0.1", "0.3"]
    done = agentd("sweep", FIRST, "--set", "run.execution=realtime", "--set", "run.t_end=5",
                  "--set", f"network.delay={','.join(delays)}",
                  "--set", f"network.loss={','.join(losses)}", "-o", out, "-j", "2",
                  timeout=300)
    assert done.returncode == 0, done.stderr
    with open(out / "sweep.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["network.delay"], r["network.loss"]) for r in rows] == [
        (d, loss) for d in delays for loss in losses]
    assert {r["status"] for r in rows} <= {"reached", "not-reached"}
    assert [int(r["lost"]) > 0 for r in rows] == [loss != "0" for _ in delays
                                                   for loss in losses]
    by_loss = {loss: [int(r["lost"]) for r in rows if r["network.loss"] == loss]
               for loss in losses}
    assert all(len(set(v)) == 1 for v in by_loss.values())   # the same draws at every delay
    for r in rows:
        assert float(r["final_error"]) >= 0 and float(r["effort"]) > 0
    import pyarrow.parquet as pq
    table = pq.read_table(out / "sweep.parquet").to_pydict()
    assert table["final_error"] == [float(r["final_error"]) for r in rows]
    pictures = {p.name for p in out.glob("*.png")}
    assert {"final_error.png", "final_spread.png", "settling_time.png", "effort.png",
            "max_u.png", "lost.png", "final_error_map.png", "effort_map.png"} <= pictures
    again = agentd("sweep", FIRST, "--set", "network.delay=0.02,0.1", "-o", out)
    assert again.returncode == 2 and "exists (use --force" in again.stderr


def test_a_sweep_with_launch_runs_each_point_as_agent_processes(tmp_path):
    """--launch: two realtime points of case 1 as agent processes, one after the other;
    their rows count the samples the links lost, as the launches reported them."""
    out = tmp_path / "launched"
    done = agentd("sweep", FIRST, "--set", "run.execution=realtime", "--set", "run.t_end=1",
                  "--set", "network.loss=0,0.3", "--launch", "-o", out, "--no-plots",
                  timeout=300)
    assert done.returncode == 0, done.stderr
    with open(out / "sweep.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["network.loss"] for r in rows] == ["0", "0.3"]
    assert int(rows[0]["lost"]) == 0 < int(rows[1]["lost"])
    assert all(r["status"] == "not-reached" and float(r["effort"]) > 0 for r in rows)
    assert not list(out.glob("agentd-sweep-*"))              # its work files are gone
    assert not list(out.glob("*.png"))                        # --no-plots


def test_a_sweep_on_a_local_dask_cluster_gives_the_pools_rows(tmp_path, monkeypatch):
    """--dask ADDRESS: the points on a Dask distributed cluster (here two worker processes
    on 127.0.0.1, no dashboard), the same rows as the local pool computes."""
    distributed = pytest.importorskip("distributed")
    grid_sets = ["run.execution=realtime", "run.t_end=2", "network.delay=0.02,0.1"]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        on_dask = agentd("sweep", FIRST, *(a for s in grid_sets for a in ("--set", s)),
                         "--dask", cluster.scheduler_address, "-o", tmp_path / "dask",
                         "--no-plots", timeout=300)
    assert on_dask.returncode == 0, on_dask.stderr
    local = agentd("sweep", FIRST, *(a for s in grid_sets for a in ("--set", s)),
                   "-o", tmp_path / "local", "--no-plots", timeout=300)
    assert local.returncode == 0, local.stderr
    assert (tmp_path / "dask" / "sweep.csv").read_text() == \
        (tmp_path / "local" / "sweep.csv").read_text()
    from agentd.runtime import sweep
    monkeypatch.setattr(sweep, "DASK_CONNECT_S", 1.0)
    nobody = in_process("sweep", FIRST, "--set", "network.delay=0.02,0.1", "--set",
                        "run.execution=realtime", "--dask", "tcp://127.0.0.1:9", "-o",
                        tmp_path / "none")
    assert nobody.returncode == 2 and "--dask tcp://127.0.0.1:9: no scheduler" in nobody.stderr
