"""The benchmark tools run, and the harness's verdicts follow from its figures (the figures
themselves are for BENCHMARKS.md, not checked here)."""

import importlib
import json
import subprocess
import sys
import time

import pytest

from conftest import ROOT

pytestmark = pytest.mark.process


def _tool(name: str):
    """A module of tools/ (not a package), imported by name."""
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.pop(0)


def test_floor_ring_exchanges_in_lockstep():
    floor = _tool("floor")
    result = floor.ring(3, 300)
    assert result["agents"] == 3 and result["rounds"] == 300
    assert result["agent_stages_per_s"] > 0 and result["cpu_us_per_agent_stage"] > 0


def test_the_floor_on_a_topology_listens_to_every_in_neighbour():
    floor = _tool("floor")
    paper = ROOT / "topologies" / "psillakis-first-order.toml"
    opts = floor.parser().parse_args(["--graph", str(paper)])
    result = floor.ring(99, 200, opts=opts)        # the file's 4 agents, not 99
    assert result["agents"] == 4 and result["graph"] == str(paper)
    # Agent 1 has two in-neighbours (2 and 4), the others one: 5 records per round, every
    # one of them received (the ring alone would be 4 per round).
    assert result["received"] == 200 * 5
    assert floor.ring(4, 200)["received"] == 200 * 4


def test_the_floor_as_a_sparse_mesh_links_only_along_the_graph():
    floor = _tool("floor")
    paper = ROOT / "topologies" / "psillakis-first-order.toml"
    opts = floor.parser().parse_args(["--graph", str(paper), "--sparse"])
    result = floor.ring(4, 200, opts=opts)
    assert result["sparse"] and result["received"] == 200 * 5
    with pytest.raises(SystemExit):          # one way of linking at a time
        floor.parser().parse_args(["--sparse", "--hub-routed"])


def test_the_floor_is_timed_from_its_last_member_up_to_its_last_one_done():
    floor = _tool("floor")
    # Member 0 was up 3 s before member 2 and waited for it: the ring ran 100.5 -> 102.
    members = [{"started": 97.5, "ended": 101.9}, {"started": 99.0, "ended": 102.0},
               {"started": 100.5, "ended": 101.95}]
    assert floor.lockstep_wall(members) == 102.0 - 100.5
    result = floor.ring(3, 300)
    assert 0 < result["wall_s"] < 60


def test_a_floor_ring_that_does_not_finish_is_reported_not_waited_for():
    floor = _tool("floor")
    opts = floor.parser().parse_args(["--timeout", "0.01"])
    t0 = time.monotonic()
    with pytest.raises(SystemExit, match="did not finish in time"):
        floor.ring(3, 300, opts=opts)
    assert time.monotonic() - t0 < 30


def test_bench_help():
    out = subprocess.run([sys.executable, str(ROOT / "tools" / "bench.py"), "--help"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "--quick" in out.stdout


def test_versus_passes_what_follows_the_double_dash_to_both_launches():
    versus = _tool("versus")
    a = versus.parse(["ee31db3", "--reps", "2", "--t-end", "60", "--", "--record", "r.rrd",
                      "--coupling", "hold"])
    assert (a.commit, a.reps, a.t_end) == ("ee31db3", 2, "60")
    assert a.args == ["--record", "r.rrd", "--coupling", "hold"]
    assert versus.parse(["HEAD"]).args == []
    with pytest.raises(SystemExit):
        versus.parse(["HEAD", "--record", "r.rrd"])       # not after --: refused


@pytest.mark.slow
@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="needs the git repository")
def test_versus_runs_both_trees_and_removes_its_worktree():
    worktrees = subprocess.run(["git", "-C", str(ROOT), "worktree", "list"],
                               capture_output=True, text=True).stdout
    out = subprocess.run([sys.executable, str(ROOT / "tools" / "versus.py"), "HEAD",
                          "--reps", "1", "--t-end", "1",
                          "--this-args", "--local-links tcp --insecure"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert sum(line.startswith(("old ", "new ")) for line in lines) == 2, out.stdout
    assert "median of back-to-back ratios" in lines[-1], out.stdout
    assert subprocess.run(["git", "-C", str(ROOT), "worktree", "list"],
                          capture_output=True, text=True).stdout == worktrees


def test_bench_targets_give_each_verdict_from_the_measured_figures():
    """tools/bench.py's `targets` list ({name, measured, target, met}) from a results dict
    shaped as --quick writes it: the N = 4 pair median, the lever ratio, the mathematics."""
    bench = _tool("bench")
    config, best = bench.LEVERS[0][0], bench.LEVERS[1][0]
    results = {
        "floor": {"4": [{"agent_stages_per_s": 1e4}]},
        "lockstep": [],
        "paired": {"pairs": [{"ratio": 0.8}, {"failed": ["floor"]}, {"ratio": 0.6},
                             {"ratio": 0.75}]},
        "levers": [{"lever": config, "reps": [{"cpu_us_per_agent_stage": 104.0}]},
                   {"lever": best, "reps": [{"cpu_us_per_agent_stage": 100.0},
                                            {"failed": ["timeout"]}]}],
        "mathematics": {"traced_us": [10.0, 8.0, 8.5], "generated_us": [20.0, 20.0, 20.0],
                        "closures_us": [30.0, 30.0, 10.0]},
    }
    got = {t["name"].split(" (")[0].split(",")[0]: t for t in bench.targets(results)}
    assert all(set(t) == {"name", "measured", "target", "met"} for t in got.values())
    pairs = got["exact lockstep / floor"]
    assert (pairs["measured"], pairs["target"], pairs["met"]) == (0.75, ">= 0.7", True)
    lever = got["floor CPU per agent-stage: agentd's configuration / the best lever measured"]
    assert (lever["measured"], lever["met"]) == (1.04, True)
    maths = got["mathematics per agent-stage"]
    assert (maths["measured"], maths["target"], maths["met"]) == (8.5, "< 9", True)
    share = got["mathematics per agent-stage / the closures'"]
    assert (share["measured"], share["met"]) == (0.3333, True)       # median of 1/3, 0.27, 0.85
    results["paired"]["pairs"] = [{"ratio": 0.69}]
    results["mathematics"]["traced_us"] = [9.0, 9.0, 9.0]
    got = {t["name"]: t["met"] for t in bench.targets(results)}
    assert [met for name, met in got.items() if "N = 4" in name or "[us]" in name] == [
        False, False]


def test_cold_cache_times_every_part_of_the_point_at_every_size():
    """tools/cold_cache.py: each part of the lockstep's point, warm and with memory written
    between points; the CLI prints the same as JSON and refuses a negative size."""
    cold = _tool("cold_cache")
    result = cold.measure([0, 1], points=40, reps=1)
    assert set(result["us_per_point"]) == set(cold.PARTS)
    for row in result["us_per_point"].values():
        assert set(row) == {"0", "1"}
        assert all(0 < us < 1e6 for us in row.values()), row
    with pytest.raises(ValueError, match="unknown part"):
        cold.per_point("everything", 0, 4)
    tool = [sys.executable, str(ROOT / "tools" / "cold_cache.py")]
    out = subprocess.run([*tool, "--points", "20", "--reps", "1", "--evict-mb", "0", "1",
                          "--json"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["evict_mb"] == [0, 1]
    bad = subprocess.run([*tool, "--evict-mb", "-1"], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "--evict-mb" in bad.stderr


def test_bench_writes_the_cold_cache_table_with_the_lockstep_in_a_run():
    """Table 9b of BENCHMARKS.md from a results dict: a row per part, a column per size,
    and the lockstep thread's CPU per agent-stage of section 2's paper case 1 (exact)."""
    bench = _tool("bench")
    results = {"cold_cache": {"reps": 3, "points": 1000, "evict_mb": [0, 2],
                              "us_per_point": {p: {"0": 10.0, "2": 30.0}
                                               for p in ("codec", "point")}},
               "lockstep": [{"shape": "paper", "order": 1, "coupling": "hold", "reps": [
                                 {"lockstep_us_per_agent_stage": 1.0}]},
                            {"shape": "paper", "order": 1, "coupling": "exact", "reps": [
                                 {"lockstep_us_per_agent_stage": v} for v in (80, 95, 90)]}]}
    text = "\n".join(bench.cold_cache_table(results))
    assert "| part | 0 MB | 2 MB |" in text
    assert "| the whole point (codec and node) | 10 | 30 |" in text
    assert "| the wire codec (2 records decoded, 1 encoded) | 10 | 30 |" in text
    assert "used 90 [80, 95] us of CPU per agent-stage" in text


def test_bench_judges_n64_against_the_faster_of_its_two_ring_floors():
    """The ring floor at N = 64 is measured in section 1 and again in 1b; a slow sample of
    one must not meet the N = 64 targets: the verdict uses the faster."""
    bench = _tool("bench")
    ring = [{"agent_stages_per_s": 1.2e4}, {"agent_stages_per_s": 1.1e4}]
    results = {
        "floor": {"4": [{"agent_stages_per_s": 1e4}], "64": [{"agent_stages_per_s": 2e4}]},
        "floor_on_graph": [{"shape": "ring", "agents": 64,
                            "reps": [{"agent_stages_per_s": 3e4}, {"failed": ["timeout"]}]}],
        "lockstep": [{"shape": "ring", "agents": 64, "order": 1, "coupling": "exact",
                      "reps": [{**x, "rss_mb": 38.0, "startup_s": 7.0} for x in ring]}],
        "levers": [], "mathematics": {"traced_us": [5.0], "generated_us": [9.0],
                                      "closures_us": [20.0]},
    }
    got = {t["name"]: t for t in bench.targets(results)}
    ring64 = next(t for name, t in got.items() if "N = 64 (ring: " in name)
    assert (ring64["measured"], ring64["met"]) == (0.3833, False)   # 1.15e4 / 3e4
    results["floor_on_graph"] = []                                  # section 1 alone
    got = {t["name"]: t for t in bench.targets(results)}
    ring64 = next(t for name, t in got.items() if "N = 64 (ring: " in name)
    assert (ring64["measured"], ring64["met"]) == (0.575, True)     # 1.15e4 / 2e4


def test_latency_targets_and_table_come_from_the_back_to_back_pairs():
    """tools/bench.py's latency verdicts: the speed-up is the median over rounds of the
    lockstep's ms per step over the window's in the same round; messages and iterations
    per window are reported for every W."""
    bench, latency = _tool("bench"), _tool("latency")
    relay = []
    for k, (lock_1ms, win_1ms) in enumerate([(8.0, 1.0), (9.0, 3.0), (10.0, 1.25)]):
        for delay, lock, win in ((1.0, lock_1ms, win_1ms), (0.0, 3.0, 1.5)):
            relay.append({"delay_ms": delay, "window": None, "round": k, "ms_per_step": lock,
                          "messages_per_step": 4.001, "iterations_per_window": None,
                          "exact": True})
            for w in latency.WINDOWS:
                relay.append({"delay_ms": delay, "window": w, "round": k, "exact": True,
                              "ms_per_step": win if w == latency.DEFAULT_WINDOW else 2 * win,
                              "messages_per_step": 20 / w, "iterations_per_window": 20.0,
                              "iterations_max": 25})
    one = [{"window": None, "round": 0, "ms_per_step": 0.6, "exact": True,
            "messages_per_step": 4.001, "iterations_per_window": None},
           {"window": latency.DEFAULT_WINDOW, "round": 0, "ms_per_step": 1.2, "exact": True,
            "messages_per_step": 0.4, "iterations_per_window": 20.0, "iterations_max": 25}]
    lat = {"relay": relay, "one_launcher": one}
    assert latency.speedups([r for r in relay if r["delay_ms"] == 1.0], 50) == [8.0, 3.0, 8.0]
    results = {"floor": {"4": [{"agent_stages_per_s": 1e4}]}, "lockstep": [], "levers": [],
               "mathematics": {"traced_us": [8.0], "generated_us": [9.0], "closures_us": [30.0]},
               "latency": lat}
    got = {t["name"]: t for t in bench.targets(results)}
    at_1ms = next(t for n, t in got.items() if "relay at 1 ms" in n)
    assert (at_1ms["measured"], at_1ms["met"]) == (8.0, True)
    at_0ms = next(t for n, t in got.items() if "relay at 0 ms" in n)
    assert (at_0ms["measured"], at_0ms["met"]) == (2.0, True)
    assert not any("one launcher" in n for n in got)     # a row of the table, no verdict
    messages = {n: t["measured"] for n, t in got.items() if n.startswith("messages per")}
    assert sorted(messages.values()) == [0.1, 0.4, 2.0]
    table = "\n".join(latency.table(lat))
    assert "| one launcher | window, W = 50 | 1.20 | 0.5x |" in table
    assert "| 1 ms (relay) | window, W = 50 | 1.25 | 7.2x | 0.400 | 20.0 (25) | True |" in table


@pytest.mark.process
def test_a_window_run_through_the_delay_relay_is_the_reference_bit_for_bit(tmp_path):
    """tools/latency.py's split run, for real: two launchers joined through the delay
    relay (0.25 ms one-way), the window exchange, the reference's final states."""
    latency = _tool("latency")
    from agentd.core.reference import simulate
    from agentd.formats.topology import load, with_overrides
    reference = simulate(with_overrides(load(latency.CASE1), t_end=1.0)).final_state
    run = latency.split_launch(tmp_path, 0.25, 10, 1.0, reference)
    assert run["exact"] and run["window"] == 10
    assert 0 < run["messages_per_step"] < 4 and run["iterations_per_window"] >= 2
