"""Every validation error names the file, the agent or edge, and the field; exit code 2."""

import copy
import time

import pytest

from agentd.formats.topology import TopologyError, load
from agentd.runtime import cli

from conftest import FIRST, SECOND, in_process, shipped

BASE = shipped(FIRST)
BASE2 = shipped(SECOND)


def mutate(base: dict, fn) -> dict:
    data = copy.deepcopy(base)
    fn(data)
    return data


def set_in(path: list, value):
    def fn(data):
        target = data
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return fn


def delete(path: list):
    def fn(data):
        target = data
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]
    return fn


CASES = {
    "not strongly connected": (lambda d: d["edges"].pop(4),
                               ["edges", "not strongly connected"]),
    "self-loop": (set_in(["edges", 0, "from"], "1"), ["edges[0]", "self-loop"]),
    "zero weight": (set_in(["edges", 1, "weight"], 0.0), ["edges[1]", "weight", "> 0"]),
    "negative weight": (set_in(["edges", 1, "weight"], -2.0), ["edges[1]", "weight", "> 0"]),
    "unknown id in edge": (set_in(["edges", 2, "to"], "9"),
                           ["edges[2]", "to", "unknown agent id '9'"]),
    "duplicate ids": (set_in(["agents", 1, "id"], "1"),
                      ["agents[1] (id '1')", "id", "duplicate"]),
    "b = 0": (set_in(["agents", 2, "plant", "b"], 0.0),
              ["agents[2] (id '3')", "plant.b", "nonzero"]),
    "theta/phi length": (set_in(["agents", 0, "plant", "theta"], [1.0, 2.0]),
                         ["agents[0] (id '1')", "plant.theta", "2 entries", "phi has 1"]),
    "missing x0": (delete(["agents", 3, "x0"]), ["agents[3] (id '4')", "x0", "missing"]),
    "missing plant": (delete(["agents", 0, "plant"]), ["agents[0] (id '1')", "plant",
                                                        "missing"]),
    "missing run.dt": (delete(["run", "dt"]), ["[run]", "run.dt", "missing"]),
    "missing edges": (delete(["edges"]), ["edges", "non-empty"]),
    "wrong type x0": (set_in(["agents", 1, "x0"], "two"),
                      ["agents[1] (id '2')", "x0", "must be a number", "str"]),
    "wrong type weight": (set_in(["edges", 0, "weight"], True),
                          ["edges[0]", "weight", "must be a number"]),
    "wrong type order": (set_in(["run", "order"], 3), ["run.order", "1 or 2"]),
    "non-finite b": (set_in(["agents", 0, "plant", "b"], float("inf")),
                     ["agents[0] (id '1')", "plant.b", "finite"]),
    "non-finite x0": (set_in(["agents", 0, "x0"], float("nan")),
                      ["agents[0] (id '1')", "x0", "finite"]),
    "non-finite theta": (set_in(["agents", 0, "plant", "theta"], [float("nan")]),
                         ["agents[0] (id '1')", "plant.theta[0]", "finite"]),
    "bad expression": (set_in(["agents", 3, "plant", "phi"], ["__import__('os')"]),
                       ["agents[3] (id '4')", "plant.phi[0]", "not allowed"]),
    "v in a first-order regressor": (set_in(["agents", 3, "plant", "phi"], ["x*v"]),
                                     ["agents[3] (id '4')", "plant.phi[0]", "unknown name 'v'"]),
    "unknown field": (set_in(["agents", 0, "plant", "B"], 1.0),
                      ["agents[0] (id '1')", "plant.B", "unknown field"]),
    "negative gain": (set_in(["defaults", "rho"], -0.1), ["defaults.rho", "> 0"]),
    "t_end off the grid": (set_in(["run", "t_end"], 1.005), ["run.t_end", "whole number"]),
    "bad coupling": (set_in(["run", "coupling"], "fast"), ["run.coupling", "must be one of"]),
    "bad id": (set_in(["agents", 0, "id"], "a/b"), ["agents[0]", "id"]),
    "restart without checkpoints": (
        lambda d: d["run"].update(restart="on-failure", checkpoint_every=0),
        ["[run]", "run.checkpoint_every", ">= 1 with restart = on-failure"]),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_each_validation_error_is_named(name, write_topology, capsys):
    fn, expected = CASES[name]
    path = write_topology(mutate(BASE, fn))
    assert cli.main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: "), err
    for part in expected:
        assert part in err, (part, err)


def test_all_problems_are_reported_at_once(write_topology):
    data = mutate(BASE, set_in(["agents", 0, "plant", "b"], 0.0))
    data["agents"][2]["x0"] = "x"
    with pytest.raises(TopologyError) as exc:
        load(write_topology(data))
    assert len(exc.value.problems) == 2
    data["name"] = 1                               # checked with the rest, not after it
    with pytest.raises(TopologyError) as exc:
        load(write_topology(data))
    assert len(exc.value.problems) == 3
    assert any("name: must be" in p for p in exc.value.problems), exc.value.problems


def test_second_order_requires_lambda(write_topology, capsys):
    path = write_topology(mutate(BASE2, delete(["defaults", "lambda"])))
    assert cli.main(["check", str(path)]) == 2
    assert "controller.lambda: missing" in capsys.readouterr().err


def test_not_toml_and_missing_file(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\norder = 1")
    assert cli.main(["check", str(bad)]) == 2
    assert f"{bad}: not valid TOML" in capsys.readouterr().err
    assert cli.main(["check", str(tmp_path / "nope.toml")]) == 2
    assert "file not found" in capsys.readouterr().err


def test_xbar_defaults_to_x0_and_gains_to_defaults(write_topology):
    data = mutate(BASE, delete(["agents", 0, "controller"]))
    data["agents"][1]["controller"] = {"xbar": 2.0, "rho": 0.5}
    topo = load(write_topology(data))
    a1, a2 = topo.agent("1"), topo.agent("2")
    assert a1.law.xbar == a1.state0[0] == 1.0
    assert a1.law.gains.rho == 0.1 and a2.law.gains.rho == 0.5


def test_controller_spec_carries_no_hidden_plant_parameters():
    topo = load(FIRST)
    law = topo.agent("2").law
    fields = set(vars(law)) | set(law.values) | set(law.interface.public)
    assert not fields & {"b", "theta"}
    assert "plant" not in fields
    assert law.xbar == 2.0 and law.n_params == 1
    assert topo.agent("2").plant.b == -2.0


@pytest.mark.parametrize("args, expected", [
    (["--dt", "abc"], "--dt: not a number"),
    (["--t-end", "-1"], "--t_end: must be > 0"),
    (["--t-end", "1.005"], "run.t_end: must be a whole number"),
    (["--record", "/nonexistent-dir/run.rrd"], "--record: directory /nonexistent-dir"),
    (["--zenoh-config", "/nonexistent.json5"], "--zenoh-config: file not found"),
    (["--run-id", "a/b"], "--run-id"),
    (["--connect", "not-an-endpoint"], "--connect"),
    (["--restart", "on-failure", "--checkpoint-every", "0"],
     "--checkpoint-every: must be >= 1 with restart = on-failure"),
    (["--checkpoint-every", "100001"], "--checkpoint-every: must be an integer in 0..100000"),
])
def test_bad_command_line_exits_2_before_any_process_starts(args, expected):
    t0 = time.perf_counter()
    result = in_process("launch", FIRST, *args)
    assert result.returncode == 2, result.stderr
    assert expected in result.stderr, result.stderr
    assert "[agent" not in result.stderr and "[observer" not in result.stderr
    assert result.stdout == ""
    assert time.perf_counter() - t0 < 20


def test_bad_topology_through_launch_exits_2(write_topology):
    path = write_topology(mutate(BASE, set_in(["agents", 2, "plant", "b"], 0)))
    result = in_process("launch", path, "--record", path.with_suffix(".rrd"))
    assert result.returncode == 2
    assert "plant.b: must be nonzero" in result.stderr
    assert not path.with_suffix(".rrd").exists()
