"""Laws and plants as plug-ins (agentd.core.model, agentd.formats.plugins): the built-ins
reach their predicted points, a planar run is recorded, exported and plotted, and a plug-in
package built here, installed through the real entry-point mechanism, runs as processes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from agentd.core import reference
from agentd.formats import rrd
from agentd.formats.topology import TopologyError, load, parse, to_toml, with_overrides

from conftest import FIRST, ROOT, SECOND, agentd, in_process, launch, shipped

LINEAR = ROOT / "topologies" / "linear-consensus.toml"
PLANAR = ROOT / "topologies" / "rendezvous-2d.toml"
PLUGIN = Path(__file__).parent / "data" / "plugin"


def with_nussbaum(path: Path, name: str) -> dict:
    data = shipped(path)
    for agent in data["agents"]:
        agent.setdefault("controller", {})["nussbaum"] = name
    return data


@pytest.mark.slow
@pytest.mark.parametrize("path", [FIRST, SECOND], ids=["case1", "case2"])
def test_psillakis_with_k2sin_reaches_8_3(path):
    topo = parse(with_nussbaum(path, "k2sin"), str(path))
    traj = reference.simulate(topo)
    finals = [traj.final_state[a.id][0] for a in topo.agents]
    assert topo.predicted_consensus() == pytest.approx(8 / 3)
    assert max(abs(x - 8 / 3) for x in finals) <= topo.settings.tolerance


@pytest.mark.parametrize("path", [FIRST, SECOND], ids=["case1", "case2"])
def test_psillakis_with_expcos_reaches_8_3_or_stops_non_finite(path, write_topology):
    """exp(k^2) cos(pi k/2) overflows where zeta grows: the run either reaches the point or
    stops with the non-finite error, never an OverflowError's traceback."""
    file = write_topology(with_nussbaum(path, "expcos"))
    done = agentd("simulate", file, "--t-end", "20", timeout=300)
    assert "Traceback" not in done.stderr and "OverflowError" not in done.stderr
    if done.returncode == 0:
        assert "consensus REACHED" in done.stdout
    else:
        assert done.returncode in (1, 4), done.stderr
        assert done.returncode == 1 or "state became non-finite" in done.stderr


def test_an_unknown_nussbaum_function_is_named(write_topology):
    done = in_process("check", write_topology(with_nussbaum(FIRST, "k3cos")))
    assert done.returncode == 2
    assert "controller.nussbaum: must be one of 'k2cos', 'k2sin', 'expcos'" in done.stderr


def test_linear_consensus_reaches_omega_x0_to_1e_9():
    topo = load(LINEAR)
    traj = reference.simulate(topo)
    point = topo.predicted_consensus()
    assert point == pytest.approx(8 / 3, abs=1e-15)          # omega = (1/9)[2, 2, 2, 3]
    assert max(abs(traj.final_state[a.id][0] - point) for a in topo.agents) <= 1e-9


def test_laws_are_refused_on_plants_they_cannot_act_on(write_topology):
    data = shipped(FIRST)
    data["agents"][0]["controller"] = {"law": "linear-consensus", "xbar": 1.0}
    done = in_process("check", write_topology(data))      # psillakis's fields are not its own
    assert done.returncode == 2
    assert "agents[0] (id '1'): controller.xbar: unknown field" in done.stderr
    data = shipped(LINEAR)
    data["agents"][1]["plant"]["order"] = 2
    data["agents"][1]["v0"] = 0.0
    done = in_process("check", write_topology(data))
    assert done.returncode == 2, done.stderr
    assert "linear-consensus needs as many inputs as outputs" in done.stderr


def test_an_unknown_law_or_plant_is_one_line_with_the_installed_names(write_topology):
    data = shipped(LINEAR)
    data["agents"][2]["controller"]["law"] = "nope"
    data["agents"][3]["plant"]["model"] = "nada"
    done = in_process("check", write_topology(data))
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert any("agents[2] (id '3'): controller.law: unknown law 'nope' (installed: "
               "linear-consensus, psillakis" in line for line in lines), lines
    assert any("agents[3] (id '4'): plant.model: unknown plant 'nada' (installed: "
               "integrator, nonlinear" in line for line in lines), lines


def test_a_vector_x0_must_match_the_plants_dim(write_topology):
    data = shipped(PLANAR)
    data["agents"][0]["x0"] = [1.0, 2.0, 3.0]
    with pytest.raises(TopologyError) as info:
        parse(data, "p.toml")
    assert "agents[0] (id '1'): x0: has 3 entries, the plant's dim is 2" in str(info.value)


def test_the_vectorised_solver_refuses_another_law_clearly():
    done = in_process("simulate", LINEAR, "--solver", "vectorised")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "the vectorised solver runs law psillakis on plant nonlinear only" in done.stderr


@pytest.mark.process
def test_a_planar_rendezvous_is_recorded_exported_and_plotted(tmp_path):
    rec_path = tmp_path / "planar.rrd"
    done, data = launch(PLANAR, tmp_path, "--record", rec_path, "--t-end", "20",
                        "--tolerance", "1e-4")
    assert done.returncode == 0, done.stderr
    assert data["status"] == "reached"
    assert data["run"]["laws"][0]["name"] == "linear-consensus"
    topo = with_overrides(load(PLANAR), t_end=20.0)
    want = reference.simulate(topo)
    rec = rrd.read(str(rec_path))
    for a in topo.agents:
        for k in (0, 1):
            assert np.array_equal(rec.values(f"x/{a.id}/{k}"),
                                  np.asarray(want.samples[a.id].columns[f"x_{k}"]))
    csv = tmp_path / "planar.csv"
    assert agentd("export", rec_path, "--format", "csv", "-o", csv).returncode == 0
    header = csv.read_text().splitlines()[0]
    assert header == '"agent","step","t","x_0","x_1","u_0","u_1","dropped"'
    plots = tmp_path / "plots"
    done = agentd("plot", rec_path, "-o", plots, timeout=120)
    assert done.returncode == 0, done.stderr
    assert (plots / "plane.png").stat().st_size > 10_000


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory) -> Path:
    """The example plug-in package, installed with pip into a directory of its own (its
    entry points are found through PYTHONPATH, as for any installed distribution)."""
    site = tmp_path_factory.mktemp("site")
    source = tmp_path_factory.mktemp("build") / "plugin"     # pip builds in the tree
    shutil.copytree(PLUGIN, source)
    done = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                           "--no-build-isolation", "--no-index", "--target", str(site),
                           str(source)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert list(site.glob("agentd_example_plugin-1.2.3.dist-info"))
    return site


def plugin_env(site: Path) -> dict:
    return {"PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}


def plugin_topology(tmp_path: Path, law: str = "saturated", plant: str = "cubic") -> Path:
    data = shipped(LINEAR)
    data["name"] = "cubic-saturated"
    data["run"].update(t_end=20.0, tolerance=1e-6)
    data["defaults"] = {"c": 2.0}
    for k, agent in enumerate(data["agents"]):
        agent["plant"] = {"model": plant, "b": [1.0, 0.5, 2.0, 1.5][k]}
        agent["controller"] = {"law": law}
    path = tmp_path / f"{law}-{plant}.toml"
    path.write_text(to_toml(data))
    return path


@pytest.mark.process
def test_an_out_of_tree_plugin_runs_as_processes_and_is_named_in_the_recording(
        plugin_site, tmp_path):
    topo_path = plugin_topology(tmp_path)
    rec_path = tmp_path / "plugin.rrd"
    done, data = launch(topo_path, tmp_path, "--record", rec_path, env=plugin_env(plugin_site))
    assert done.returncode == 0, done.stderr           # agreement: the law predicts no point
    assert data["status"] == "reached" and data["summary"]["predicted"] is None
    assert data["run"]["laws"] == [{"name": "saturated", "distribution":
                                    "agentd-example-plugin", "version": "1.2.3"}]
    assert data["run"]["plants"][0]["version"] == "1.2.3"
    done = agentd("export", rec_path, "--format", "csv", "-o", tmp_path / "p.csv",
                  env=plugin_env(plugin_site))
    assert done.returncode == 0, done.stderr
    rec = rrd.read(str(rec_path))
    assert rec.run["laws"] == ["saturated (agentd-example-plugin 1.2.3)"]
    assert "law = \"saturated\"" in rec.run["topology"]
    effort = rec.values("effort/3")
    assert effort[0] == 0.0 and np.all(np.diff(effort) >= 0) and effort[-1] > 0
    xs = [rec.values(f"x/{i}")[-1] for i in "1234"]
    assert max(xs) - min(xs) <= 1e-6


@pytest.mark.parametrize("law, reason", [
    ("bad-raises", "derivative() raised RuntimeError: this law is broken"),
    ("bad-nan", "the control law is not finite at the initial state"),
    ("bad-length", "u has 2 values, expected 1"),
    ("bad-missing", "does not define derivative()"),
    ("bad-import", "does not load: ImportError: this plug-in is never to be imported"),
])
def test_a_bad_plugin_is_named_with_why_never_a_hang(plugin_site, tmp_path, law, reason):
    done = agentd("check", plugin_topology(tmp_path, law), env=plugin_env(plugin_site),
                  timeout=60)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert f"'{law}'" in done.stderr and "agentd-example-plugin 1.2.3" in done.stderr
    assert reason in done.stderr, done.stderr


def test_a_plant_whose_output_has_the_wrong_length_is_named(plugin_site, tmp_path):
    done = agentd("check", plugin_topology(tmp_path, plant="bad-output"),
                  env=plugin_env(plugin_site))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert ("plant: plant 'bad-output' (agentd-example-plugin 1.2.3): output() gave 2 values, "
            "it declares 1") in done.stderr, done.stderr


@pytest.mark.process
def test_a_plugin_that_raises_mid_run_stops_the_run_naming_it(plugin_site, tmp_path):
    path = plugin_topology(tmp_path, "bad-late")
    done = agentd("simulate", path, env=plugin_env(plugin_site))
    assert done.returncode == 4 and "Traceback" not in done.stderr, done.stderr
    # raised at step 49, stage 3 (t = 0.49 s + dt)
    assert "the law or plant raised KeyError: 'broken after a while' at step 49" in done.stderr
    done, data = launch(path, tmp_path, env=plugin_env(plugin_site))
    assert done.returncode == 3 and "Traceback" not in done.stderr, done.stderr
    assert data["status"] == "failed"
    assert any("the law or plant raised KeyError" in r for r in data["reasons"]), data


def test_an_installed_plugin_is_not_imported_unless_named(plugin_site, tmp_path):
    """mybroken raises on import: a run that names other laws never imports it."""
    done = agentd("check", plugin_topology(tmp_path), env=plugin_env(plugin_site))
    assert done.returncode == 0, done.stderr


def test_the_json_and_recording_name_the_builtins_with_their_version(tmp_path):
    out = tmp_path / "r.json"
    done = agentd("simulate", FIRST, "--t-end", "1", "--json", out, "--record",
                  tmp_path / "r.rrd")
    assert done.returncode in (0, 1), done.stderr
    run = json.loads(out.read_text())["run"]
    assert run["laws"][0]["name"] == "psillakis" and run["laws"][0]["distribution"] == "agentd"
    rec = rrd.read(str(tmp_path / "r.rrd"))
    assert rec.run["laws"][0].startswith("psillakis (agentd ")
    assert 'dt = 0.01' in rec.run["topology"] and "t_end = 1.0" in rec.run["topology"]


def test_set_overrides_any_field_validated_as_the_file_is(tmp_path):
    sets = ["--set", "defaults.gamma=0.2", "--set", "agents.3.x0=1.5",
            "--set", "agents.2.controller.nussbaum=k2sin"]
    out = tmp_path / "r.json"
    done = agentd("simulate", FIRST, "--t-end", "2", *sets, "--json", out)
    assert done.returncode in (0, 1), done.stderr
    effective = json.loads(out.read_text())["effective_topology"]
    topo = parse(tomllib.loads(effective), "effective")
    assert topo.agent("3").state0 == (1.5,) and topo.agent("1").law.gains.gamma == 0.2
    assert topo.agent("2").law.values["nussbaum"] == "k2sin"
    assert topo.agent("1").law.values["nussbaum"] == "k2cos"
    assert topo.settings.t_end == 2.0                      # the [run] flags too
    done = agentd("check", FIRST, "--set", "agents.9.x0=1", "--set", "edges.7.weight=2",
                  "--set", "agents.2.controller.nussbaum=k9", "--set", "nonsense")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 3, lines                          # the paths first, one line each
    assert "--set agents.9.x0=1: no entry '9' in agents" in lines[0]
    assert "--set edges.7.weight=2: no entry '7' in edges" in lines[1]
    assert "--set nonsense: must be PATH=VALUE" in lines[2]
    done = agentd("check", FIRST, "--set", "agents.2.controller.nussbaum=k9")
    assert done.returncode == 2
    assert "agents[1] (id '2'): controller.nussbaum: must be one of" in done.stderr


@pytest.mark.process
def test_set_reaches_every_process_of_a_launch(tmp_path):
    """The agents and the observer apply the same --set: the distributed run equals the
    reference solver of the overridden topology bit for bit, and records its topology."""
    sets = ["--set", "agents.2.controller.nussbaum=k2sin", "--set", "defaults.nu=0.2"]
    rec_path = tmp_path / "set.rrd"
    done, data = launch(FIRST, tmp_path, "--t-end", "3", *sets, "--record", rec_path)
    assert done.returncode in (0, 1), done.stderr
    topo = load(FIRST, overrides=[s for s in sets if s != "--set"])
    want = reference.simulate(with_overrides(topo, t_end=3.0))
    for a in topo.agents:
        assert data["agents"][a.id]["state"] == want.final_state[a.id]
    assert 'nussbaum = "k2sin"' in rrd.read(str(rec_path)).run["topology"]


def test_the_readme_plugin_is_the_tested_one():
    readme = (ROOT / "README.md").read_text()
    code = (PLUGIN / "mylaws.py").read_text()
    start = code.index("from agentd.core.model import")
    end = code.index("class RaisingLaw")
    assert code[start:end].strip() in readme
