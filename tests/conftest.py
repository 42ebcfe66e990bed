"""Shared helpers: paths of the shipped topologies, topology files written on the fly, and
running the real `agentd` command line in a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FIRST = ROOT / "topologies" / "psillakis-first-order.toml"
SECOND = ROOT / "topologies" / "psillakis-second-order.toml"


def pytest_configure(config: pytest.Config) -> None:
    # The Rerun CLI would otherwise try to send usage analytics.
    subprocess.run([sys.executable, "-m", "rerun", "analytics", "disable"],
                   capture_output=True, check=False)


def shipped(path: Path) -> dict:
    with open(path, "rb") as fh:
        return tomllib.load(fh)


def to_toml(data: dict) -> str:
    """A tiny TOML writer for the shapes topology files use (tables, arrays of tables)."""

    def value(v: object) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, float):
            return repr(v) if v == v and abs(v) != float("inf") else \
                ("nan" if v != v else ("inf" if v > 0 else "-inf"))
        if isinstance(v, int):
            return str(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        raise TypeError(type(v))

    lines: list[str] = []
    for k, v in data.items():
        if not isinstance(v, dict | list) or (isinstance(v, list) and not
                                               all(isinstance(x, dict) for x in v)) or v == []:
            lines.append(f"{k} = {value(v)}")
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            lines += [f"{kk} = {value(vv)}" for kk, vv in v.items()]
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                lines.append(f"[[{k}]]")
                lines += [f"{kk} = {value(vv)}" for kk, vv in item.items()]
    return "\n".join(lines) + "\n"


@pytest.fixture
def write_topology(tmp_path: Path):
    def write(data: dict, name: str = "topo.toml") -> Path:
        path = tmp_path / name
        path.write_text(to_toml(data))
        return path
    return write


def agentd(*args: str, timeout: float = 600, **kw) -> subprocess.CompletedProcess:
    """Run the real command line, as a user would."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, "-m", "agentd", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, env=env, **kw)
