"""Children forked from the launcher's zygote (`launch --spawn fork`, the default) against
children started with exec: the same processes as far as anyone can tell (the launcher's
own children, `python -m agentd.runtime.child ROLE NAME SPEC` command lines), the same
results bit for bit, and a run that does not depend on the zygote once its children are
started."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from agentd.core.reference import simulate
from agentd.formats.topology import load, with_overrides
from agentd.runtime.child import ChildSpec, decode
from agentd.runtime.exit_codes import ExitCode

from conftest import FIRST, launch, processes

pytestmark = pytest.mark.process


def test_spawn_fork_and_exec_give_the_same_bits_and_the_same_results_as_the_reference(
        tmp_path):
    topo = with_overrides(load(FIRST), t_end=3.0)
    reference = simulate(topo)
    finals = {}
    for spawn in ("fork", "exec"):
        (tmp_path / spawn).mkdir()
        result, data = launch(FIRST, tmp_path / spawn, "--t-end", "3", "--spawn", spawn)
        assert result.returncode == 1, result.stderr          # not at consensus at t = 3
        assert "Traceback" not in result.stderr
        finals[spawn] = {a: data["agents"][a]["state"] for a in data["agents"]}
    assert finals["fork"] == finals["exec"]
    assert finals["fork"] == {a.id: reference.final_state[a.id] for a in topo.agents}


def test_forked_children_are_the_launchers_own_and_outlive_a_killed_zygote(tmp_path):
    run_id = f"zygote-{os.getpid()}"
    out = tmp_path / "result.json"
    proc = subprocess.Popen([sys.executable, "-m", "agentd", "launch", str(FIRST),
                             "--t-end", "10", "--run-id", run_id, "--json", str(out),
                             "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 60
        while len(processes(run_id, proc.pid)) < 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        agents = processes(run_id, proc.pid)
        zygotes = processes("agentd.runtime.zygote", proc.pid)
        assert len(agents) == 4 and len(zygotes) == 1
        for pid in agents:                      # what ps shows: the child's own command
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().rstrip(b"\0").split(b"\0")
            assert argv[1:4] == [b"-m", b"agentd.runtime.child", b"agent"], argv
            assert decode(argv[5].decode()).agent_id == argv[4].decode()
        os.kill(zygotes[0], signal.SIGKILL)     # the children do not depend on it
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, err          # not yet at consensus at t = 10, as always
    assert "Traceback" not in err
    data = json.loads(out.read_text())
    reference = simulate(with_overrides(load(FIRST), t_end=10.0))
    for a, final in reference.final_state.items():
        assert data["agents"][a]["state"] == final, a


def test_the_zygote_forks_a_child_with_its_spec_env_and_pipes_and_says_when_it_is_gone(
        monkeypatch, tmp_path):
    from agentd.runtime import zygote_client as zygote_module
    from agentd.runtime.zygote_client import Zygote
    monkeypatch.setattr(zygote_module, "SPAWN_TIMEOUT_S", 1.0)
    # An agent alone: it runs (its own session on loopback) and gives up at its start
    # barrier after 0.5 s, naming the neighbours it missed, on the pipes it was given.
    alone = ChildSpec("agent", str(FIRST), f"zygote-alone-{os.getpid()}", agent_id="1",
                      start_timeout=0.5)
    missing = replace(alone, topology=str(tmp_path / "missing.toml"))

    async def scenario() -> None:
        env = {**os.environ, "AGENTD_PARENT_PID": str(os.getpid()), "AGENTD_MARK": "zyg"}
        zygote = await Zygote.start(env)
        assert zygote is not None
        try:
            child = await zygote.spawn(alone, env)
            environ = Path(f"/proc/{child.pid}/environ").read_bytes()
            out, err = await asyncio.gather(child.stdout.read(), child.stderr.read())
            assert await child.wait() == ExitCode.START_TIMEOUT, err
            assert b"AGENTD_MARK=zyg" in environ
            assert b"still missing: agent 2, agent 4" in err, err
            assert b'"event"' in out, out                     # its JSON lines, on its pipe
            bad = await zygote.spawn(missing, env)
            _, err = await asyncio.gather(bad.stdout.read(), bad.stderr.read())
            assert await bad.wait() == 2 and b"missing.toml: file not found" in err
            os.kill(zygote._proc.pid, signal.SIGSTOP)       # a zygote that never answers
            with pytest.raises(OSError, match="no answer"):
                await zygote.spawn(alone, env)
            assert zygote._proc.returncode is not None      # killed, so it cannot fork late
            with pytest.raises(OSError):                     # and it is gone for good
                await zygote.spawn(alone, env)
        finally:
            await zygote.close()

    asyncio.run(scenario())
