"""agentd: a peer-to-peer runtime for multi-agent control, one process per agent over Zenoh,
recorded in Rerun. First controller: Psillakis' PI consensus error transformation with
Nussbaum gains (see README).

The Python API (each imports what it needs when called, so that an agent process that
imports this package pays nothing for it):

    topo = agentd.load("topologies/psillakis-first-order.toml", t_end=50.0,
                       overrides=["defaults.gamma=0.2"])
    traj = agentd.simulate(topo)              # the same floats as `agentd launch`
    traj.samples["1"].columns["x"]            # every recorded series, per agent
    rec = agentd.read_recording("run.rrd")    # a recording back as numpy arrays
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from agentd.core.reference import Trajectory
    from agentd.core.spec import Topology
    from agentd.formats.rrd import Recording

__version__ = "0.2.0"


def load(path: str | Path, *, overrides: list[str] | tuple[str, ...] = (),
         **run: Any) -> Topology:
    """A topology file, validated (TopologyError lists every problem), with `overrides`
    ("PATH=VALUE", as `--set`) and [run] settings (`dt`, `t_end`, `tolerance`, `coupling`,
    ...) applied as the command line applies them."""
    from agentd.formats.topology import load as load_file
    from agentd.formats.topology import with_overrides
    return with_overrides(load_file(path, overrides=overrides), **run)


def simulate(topology: Topology | str | Path, **run: Any) -> Trajectory:
    """The whole closed loop in one process (the centralised reference solver): every
    agent's samples and final state, bit for bit those of a distributed exact or hold run.
    `topology` is a Topology or a file (then `run` settings as in `load`). Raises
    agentd.core.closed_loop.NonFiniteState if a state becomes inf or nan."""
    from agentd.core.reference import simulate as solve
    topo = load(topology, **run) if isinstance(topology, str | Path) else topology
    return solve(topo)


def read_recording(path: str | Path) -> Recording:
    """An agentd recording (.rrd, or an unfinished run's segments) as numpy arrays, checked
    against its digests (agentd.formats.rrd.RecordingError if it is damaged or not one):
    `series[entity] = (steps, values)`, `times[entity]`, `run` (the run facts)."""
    from agentd.formats import rrd
    return rrd.checked(str(path), rrd.read(str(path)))
