"""Shared helpers: paths of the shipped topologies, topology files written on the fly, and
running the real `agentd` command line in a subprocess."""

from __future__ import annotations

import inspect
import json
import os
import struct
import subprocess
import sys
import time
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


# What starts an agentd process (or any child), or opens a real Zenoh session, from a test
# or a fixture it uses: `plot` and `export` read a recording in a child process.
_STARTS_PROCESSES = ("agentd(", "launch(", "run_cli(", "subprocess.", "Popen(",
                     "launch_alongside(", 'cli.main(["launch"', '["plot"', '["export"',
                     "read_isolated(", "open_session(")


def _starts_processes(fn: object) -> bool:
    try:
        source = inspect.getsource(fn)
    except (OSError, TypeError):
        return False
    return any(mark in source for mark in _STARTS_PROCESSES)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark `process` every test that starts a process, itself or through a fixture it
    uses, so that `pytest -m "not process"` is the in-process tier whatever a test file
    remembered to mark."""
    for item in items:
        fixtures = getattr(item, "_fixtureinfo", None)
        defs = fixtures.name2fixturedefs if fixtures else {}
        funcs = [getattr(item, "function", None)] + [d[-1].func for d in defs.values() if d]
        if any(_starts_processes(fn) for fn in funcs if fn is not None):
            item.add_marker(pytest.mark.process)


@pytest.fixture(autouse=True, scope="session")
def _working_directory_outside_the_tree(tmp_path_factory):
    """Launches without --run-dir keep their checkpoints in runs/<run id>/ under the working
    directory: run every test (and so every process it starts) from a temporary one."""
    before = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("cwd"))
    yield
    os.chdir(before)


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


def stage_record(ver: int = 3, stage: int = 0, step: int = 0, x: float = 0.0, v: float = 0.0,
                 sender: bytes = b"1", size: int = 2) -> bytes:
    """A stage message of a plant with output (x, v) (size 1: (x,)), laid out as README
    "Wire format" documents it (version 3), written independently of agentd.formats.wire
    so that the tests check the layout too."""
    if size == 1:
        return struct.pack("<BBqd", ver, stage, step, x) + sender
    return struct.pack("<BBqdd", ver, stage, step, x, v) + sender


def in_process(*args: object) -> subprocess.CompletedProcess:
    """The command line run in this process (`cli.main`), for what ends before any process
    or Zenoh session would start (a refusal, `check`, `simulate`): the exit code and what it
    printed, as `agentd(...)` gives them, without an interpreter start. Starting a process
    or opening a session from here fails the test (it belongs in the process tier)."""
    import contextlib
    import io

    import zenoh

    from agentd.runtime import cli

    def refuse(*_args, **_kw):
        raise AssertionError(f"in_process({', '.join(map(str, args))}) started a process "
                             "or a Zenoh session: run it with agentd(...)")

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
            pytest.MonkeyPatch.context() as patch:
        patch.setattr(subprocess, "Popen", refuse)
        patch.setattr(zenoh, "open", refuse)
        try:
            code = cli.main([str(a) for a in args])
        except SystemExit as exc:                  # argparse: a bad option, exit 2
            code = exc.code if isinstance(exc.code, int) else 2
    return subprocess.CompletedProcess(["agentd", *map(str, args)], int(code),
                                       out.getvalue(), err.getvalue())


def agentd(*args: str, timeout: float = 600, **kw) -> subprocess.CompletedProcess:
    """Run the real command line, as a user would."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **kw.pop("env", {})}
    return subprocess.run([sys.executable, "-m", "agentd", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, env=env, **kw)


def launch(topology: Path, tmp_path: Path, *args: str, timeout: float = 400, **kw):
    """`agentd launch ... --json --quiet`: the completed process and the JSON it wrote."""
    out = tmp_path / "result.json"
    result = agentd("launch", topology, "--json", out, "--quiet", *args, timeout=timeout,
                    **kw)
    data = json.loads(out.read_text()) if out.exists() else None
    return result, data


def processes(text: str, parent: int | None = None) -> list[int]:
    """Running (not zombie, not stopped) processes whose command line contains `text`
    (NUL-separated arguments), optionally only the children of `parent`."""
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if text in cmdline and stat[0] not in "ZT" and (parent is None
                                                        or int(stat[1]) == parent):
            found.append(int(pid))
    return found


def stopped(text: str = "", parent: int | None = None) -> list[int]:
    """Stopped processes (state T) whose command line contains `text`, optionally only the
    children of `parent` (conftest.processes leaves them out)."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if stat[0] == "T" and text in cmdline and (parent is None or int(stat[1]) == parent):
            found.append(int(pid))
    return found


def continue_after(proc: subprocess.Popen, marker: str, pause_s: float,
                   timeout: float = 300) -> str:
    """A launch whose child `marker` stops itself (--test-signal ...=STOP): wait for it to
    stop, continue it `pause_s` later, and return the launcher's stderr once it ends
    (killed if anything goes wrong)."""
    import signal
    try:
        paused, deadline = None, time.monotonic() + 60
        while paused is None and time.monotonic() < deadline and proc.poll() is None:
            paused = next(iter(stopped(marker, proc.pid)), None)
            time.sleep(0.01)
        assert paused, f"{marker!r} did not stop itself"
        time.sleep(pause_s)
        os.kill(paused, signal.SIGCONT)
        return proc.communicate(timeout=timeout)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def wait_until_alive(session, key: str, stop=None, timeout: float = 60) -> None:
    """Poll a liveliness token until it is present (a test's own Zenoh session)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not (stop and stop.is_set()):
        if any(r.ok for r in session.liveliness().get(key, timeout=0.5)):
            return
        time.sleep(0.05)


def assert_every_step_recorded(recording, topo) -> None:
    import numpy as np

    from agentd.formats.recording import signal_paths
    steps = np.arange(topo.settings.n_steps + 1)
    for agent in topo.agents:
        for entity in signal_paths(topo, agent.id):
            assert np.array_equal(recording.steps(entity), steps), entity


def two_hosts(listen: str) -> str:
    """A [hosts] table for the paper's 4 agents: alpha (1, 2, records, listens) and beta."""
    return f"""
[hosts.alpha]
agents = ["1", "2"]
record = true
listen = "{listen}"

[hosts.beta]
agents = ["3", "4"]
"""


def launch_alongside(body, stop, tmp_path: Path, t_end: str, run_id: str, endpoint: str,
                     *extra: str):
    """Paper case 1 in LAN mode on a loopback endpoint (so `--insecure`) while `body` (a
    rogue or a querier with its own Zenoh session) runs in a thread; the thread is stopped
    after."""
    import threading
    worker = threading.Thread(target=body)
    worker.start()
    try:
        return launch(FIRST, tmp_path, "--t-end", t_end, "--run-id", run_id,
                      "--listen", endpoint, "--insecure", *extra)
    finally:
        stop.set()
        worker.join(timeout=120)
