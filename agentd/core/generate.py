"""Generated topologies for scaling studies and benchmarks: the paper's four agent types
repeated over larger strongly connected digraphs. Pure: returns topology-file data (dicts),
which agentd.formats.topology.parse validates like any file and `to_toml` writes out.
"""

from __future__ import annotations

import random

# The paper's section 5 agents (b_i, theta_i, phi_i for case 1 and case 2), used cyclically.
PAPER_PLANTS = [
    (1.0, 1.0, "sin(x)", "sin(x)*cos(v)"),
    (-2.0, 1.0, "cos(x**2)", "v*cos(x**2)"),
    (2.0, -1.0, "0.5*x**2 + 1", "1 + 0.5*x*v"),
    (-1.5, 2.0, "x*sin(x)", "sin(x + v)"),
]


def _agents(n: int, order: int, rng: random.Random) -> list[dict]:
    agents = []
    for k in range(n):
        b, theta, phi1, phi2 = PAPER_PLANTS[k % 4]
        agent = {"id": str(k), "x0": round(rng.uniform(-1.0, 4.0), 3),
                 "plant": {"b": b, "theta": [theta], "phi": [phi1 if order == 1 else phi2]}}
        if order == 2:
            agent["v0"] = 0.0
        agents.append(agent)
    return agents


def _document(name: str, n: int, order: int, dt: float, t_end: float, edges: list[dict],
              rng: random.Random) -> dict:
    defaults = {"rho": 0.1, "nu": 0.1, "gamma": 0.1}
    if order == 2:
        defaults["lambda"] = 1.5
    return {"name": name, "run": {"order": order, "dt": dt, "t_end": t_end},
            "defaults": defaults, "agents": _agents(n, order, rng), "edges": edges}


def ring_with_chords(n: int, order: int = 1, chords: int = 1, dt: float = 0.01,
                     t_end: float = 10.0, seed: int = 0) -> dict:
    """Directed ring k -> k+1 plus `chords` random extra out-edges per agent."""
    rng = random.Random(seed)
    pairs = {(k, (k + 1) % n) for k in range(n)}
    for k in range(n):
        for _ in range(chords):
            j = rng.randrange(n)
            if j != k:
                pairs.add((k, j))
    edges = [{"from": str(a), "to": str(b), "weight": round(rng.uniform(0.5, 2.0), 2)}
             for a, b in sorted(pairs)]
    return _document(f"ring{n}-chords{chords}-order{order}", n, order, dt, t_end, edges, rng)


def random_strongly_connected(n: int, order: int = 1, degree: int = 2, dt: float = 0.01,
                              t_end: float = 10.0, seed: int = 0) -> dict:
    """A random Hamiltonian cycle (strong connectivity) plus random edges up to an average
    in-degree of `degree`."""
    rng = random.Random(seed)
    perm = list(range(n))
    rng.shuffle(perm)
    pairs = {(perm[k], perm[(k + 1) % n]) for k in range(n)}
    while len(pairs) < degree * n:
        a, b = rng.randrange(n), rng.randrange(n)
        if a != b:
            pairs.add((a, b))
    edges = [{"from": str(a), "to": str(b), "weight": round(rng.uniform(0.5, 2.0), 2)}
             for a, b in sorted(pairs)]
    return _document(f"random{n}-degree{degree}-order{order}", n, order, dt, t_end, edges,
                     rng)
