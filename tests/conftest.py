"""Shared helpers: paths of the shipped topologies, topology files written on the fly, and
running the real `agentd` command line in a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from agentd.formats.topology import to_toml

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
