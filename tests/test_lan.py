"""Agents across "hosts" of a LAN built from network namespaces joined by veth pairs and a
bridge. Addresses 10.200.<s>.0/24 exist only inside these namespaces; every namespace is
deleted afterwards, also when a test fails. Needs root and iproute2 (CI runs as root)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agentd.core.reference import simulate
from agentd.formats import rrd
from agentd.formats.topology import load, with_overrides

from conftest import FIRST, ROOT, SECOND, assert_every_step_recorded, two_hosts

pytestmark = pytest.mark.process
# Plain-TCP LAN runs need --insecure (secure by default on a LAN); the secure runs are below.
LAUNCH = ("launch", "--insecure")


def _netns_usable() -> str | None:
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if shutil.which("ip") is None:
        return "needs iproute2 (`ip`)"
    name = f"agentd-probe-{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


REASON = _netns_usable()
if REASON:
    pytestmark = [pytestmark, pytest.mark.skip(reason=REASON)]


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


class Lan:
    """Hosts h0..h{n-1}, each a namespace with one veth into a bridge namespace."""

    def __init__(self, n: int) -> None:
        tag = f"{os.getpid() % 100000}"
        self.subnet = 200 + os.getpid() % 50          # 10.200-249.x: test-local only
        self.switch = f"agd{tag}sw"
        self.hosts = [f"agd{tag}h{k}" for k in range(n)]
        self.addresses = [f"10.{self.subnet}.0.{k + 1}" for k in range(n)]
        self.created: list[str] = []
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def _build(self) -> None:
        ip("netns", "add", self.switch)
        self.created.append(self.switch)
        ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        ip("-n", self.switch, "link", "set", "br0", "up")
        for k, (host, addr) in enumerate(zip(self.hosts, self.addresses, strict=True)):
            ip("netns", "add", host)
            self.created.append(host)
            ip("-n", host, "link", "set", "lo", "up")
            ip("-n", host, "link", "add", "eth0", "type", "veth", "peer", "name", f"port{k}",
               "netns", self.switch)
            ip("-n", self.switch, "link", "set", f"port{k}", "master", "br0", "up")
            ip("-n", host, "addr", "add", f"{addr}/24", "dev", "eth0")
            ip("-n", host, "link", "set", "eth0", "up")
            ip("-n", host, "route", "add", "224.0.0.0/4", "dev", "eth0")

    def run(self, k: int, *args: str, log: Path) -> subprocess.Popen:
        """`agentd <args>` inside host k, output to log files."""
        out = open(log.with_suffix(".out"), "w")
        err = open(log.with_suffix(".err"), "w")
        return subprocess.Popen(["ip", "netns", "exec", self.hosts[k], sys.executable, "-m",
                                 "agentd", *args], stdout=out, stderr=err, text=True,
                                cwd=os.getcwd())   # a temporary directory (conftest)

    def python(self, k: int, *args: str) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", self.hosts[k], sys.executable, *args],
                                stdout=subprocess.PIPE, text=True)

    def close(self) -> None:
        for name in reversed(self.created):
            pids = subprocess.run(["ip", "netns", "pids", name], capture_output=True,
                                  text=True).stdout.split()
            for pid in pids:
                subprocess.run(["kill", "-9", pid], capture_output=True)
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
        self.created.clear()


@pytest.fixture
def lan(request):
    made: list[Lan] = []

    def make(n: int) -> Lan:
        made.append(Lan(n))
        return made[-1]
    yield make
    for net in made:
        net.close()


def finish(procs: list[subprocess.Popen], timeout: float = 400) -> list[int]:
    deadline = time.monotonic() + timeout
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=max(1.0, deadline - time.monotonic())))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
    return codes


def text(path: Path) -> str:
    return path.read_text() if path.exists() else ""


def assert_matches_reference(result: dict, topo, local_full: dict) -> None:
    reference = simulate(topo)
    for a in topo.agents:
        want = reference.final_state[a.id]
        got = result["final_state"][a.id]
        x, v = got["x"], got["v"]
        assert x == want[0], a.id
        if topo.settings.order == 2:
            assert v == want[1], a.id
    for agent_id, state in local_full.items():
        assert state == reference.final_state[agent_id]


def test_two_hosts_explicit_endpoints_bit_identical_and_recorded(lan, tmp_path):
    net = lan(2)
    run_id = f"lan2-{os.getpid()}"
    t_end = "3"
    topo = with_overrides(load(SECOND), t_end=float(t_end))
    first = net.run(0, *LAUNCH, str(SECOND), "--t-end", t_end, "--agents", "1,2",
                    "--run-id", run_id, "--listen", f"tcp/{net.addresses[0]}:7447",
                    "--expect-observer", "--quiet", "--json", str(tmp_path / "a.json"),
                    log=tmp_path / "a")
    rec = tmp_path / "lan.rrd"
    second = net.run(1, *LAUNCH, str(SECOND), "--t-end", t_end, "--agents", "3,4",
                     "--run-id", run_id, "--connect", f"tcp/{net.addresses[0]}:7447",
                     "--record", str(rec), "--quiet", "--json", str(tmp_path / "b.json"),
                     log=tmp_path / "b")
    codes = finish([first, second])
    assert codes == [0, 1], (text(tmp_path / "a.err"), text(tmp_path / "b.err"))
    a = json.loads((tmp_path / "a.json").read_text())
    b = json.loads((tmp_path / "b.json").read_text())
    assert a["summary"] is None and set(a["agents"]) == {"1", "2"}
    assert b["summary"] is not None and set(b["final_state"]) == {"1", "2", "3", "4"}
    assert "consensus NOT reached" in text(tmp_path / "b.out")
    assert "warning: --insecure: tcp/10." in text(tmp_path / "a.err")
    assert_matches_reference(b, topo, {i: r["state"] for i, r in
                                       {**a["agents"], **b["agents"]}.items()})
    assert_every_step_recorded(rrd.read(str(rec)), topo)


def test_three_hosts_through_a_delaying_relay(lan, tmp_path):
    net = lan(3)
    run_id = f"lan3-{os.getpid()}"
    t_end = "0.4"                       # 40 steps, 161 stage exchanges
    topo = with_overrides(load(FIRST), t_end=float(t_end))
    relay_at = f"{net.addresses[0]}:17447"
    relay = net.python(0, str(ROOT / "tools" / "delay_relay.py"), "--listen", relay_at,
                       "--to", "127.0.0.1:7447", "--delay", "5", "--jitter", "2")
    try:
        assert relay.stdout.readline().strip() == "ready"
        common = [*LAUNCH, str(FIRST), "--t-end", t_end, "--run-id", run_id, "--quiet"]
        t0 = time.monotonic()
        procs = [
            net.run(0, *common, "--agents", "1", "--listen", "tcp/127.0.0.1:7447",
                    "--expect-observer", log=tmp_path / "h0"),
            net.run(1, *common, "--agents", "2,3", "--connect", f"tcp/{relay_at}",
                    "--expect-observer", log=tmp_path / "h1"),
            net.run(2, *common, "--agents", "4", "--connect", f"tcp/{relay_at}",
                    "--record", str(tmp_path / "r.rrd"), "--json", str(tmp_path / "c.json"),
                    log=tmp_path / "h2"),
        ]
        codes = finish(procs)
        wall = time.monotonic() - t0
    finally:
        relay.kill()
        relay.wait()
    assert codes == [0, 0, 1], [text(tmp_path / f"h{k}.err") for k in range(3)]
    result = json.loads((tmp_path / "c.json").read_text())
    assert_matches_reference(result, topo, {"4": result["agents"]["4"]["state"]})
    # Every stage exchange crosses the relay at least once (>= 3 ms each way), so lockstep
    # makes the run at least that slow; the result is still bit-identical.
    exchanges = topo.settings.n_steps * 4 + 1
    assert result["agents"]["4"]["run_s"] >= exchanges * 0.003, result["agents"]["4"]
    print(f"three hosts, 5 +- 2 ms relay: {exchanges} exchanges, run "
          f"{result['agents']['4']['run_s']:.2f} s, wall {wall:.2f} s")


def test_multicast_scouting_discovery(lan, tmp_path):
    net = lan(2)
    run_id = f"mcast-{os.getpid()}"
    t_end = "1"
    topo = with_overrides(load(FIRST), t_end=float(t_end))
    procs = [
        net.run(k, *LAUNCH, str(FIRST), "--t-end", t_end, "--run-id", run_id, "--multicast",
                "--listen", f"tcp/{net.addresses[k]}:7447", "--agents", agents, "--quiet",
                *extra, log=tmp_path / f"m{k}")
        for k, agents, extra in [(0, "1,3", ["--expect-observer"]),
                                 (1, "2,4", ["--record", str(tmp_path / "m.rrd"), "--json",
                                             str(tmp_path / "m.json")])]]
    codes = finish(procs)
    assert codes == [0, 1], [text(tmp_path / f"m{k}.err") for k in range(2)]
    result = json.loads((tmp_path / "m.json").read_text())
    assert_matches_reference(result, topo, {})


def test_a_host_that_never_comes_up_gives_a_clear_error(lan, tmp_path):
    net = lan(2)
    t0 = time.monotonic()
    proc = net.run(0, *LAUNCH, str(FIRST), "--t-end", "1", "--agents", "1,2", "--run-id",
                   f"lonely-{os.getpid()}", "--listen", f"tcp/{net.addresses[0]}:7447",
                   "--start-timeout", "3", "--quiet", log=tmp_path / "l")
    (code,) = finish([proc], timeout=60)
    err = text(tmp_path / "l.err")
    assert code == 3, err
    # Each agent names the neighbours it did not see (an agent of this host that has already
    # given up may be listed too).
    assert re.search(r"agent 1: after 3 s still missing: [^(]*agent 4", err), err
    assert re.search(r"agent 2: after 3 s still missing: [^(]*agent 3", err), err
    assert f"tcp/{net.addresses[0]}:7447" in err          # where it looked
    assert time.monotonic() - t0 < 45


def test_observer_alone_on_a_host_with_a_users_zenoh_config(lan, tmp_path):
    net = lan(2)
    run_id = f"obs-{os.getpid()}"
    t_end = "1"
    topo = with_overrides(load(FIRST), t_end=float(t_end))
    config = tmp_path / "zenoh.json5"
    config.write_text(f"""{{
  // a user's own Zenoh config: explicit peer, no scouting
  mode: "router",
  connect: {{ endpoints: ["tcp/{net.addresses[0]}:7447"] }},
  listen: {{ endpoints: [] }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
}}
""")
    procs = [
        net.run(0, *LAUNCH, str(FIRST), "--t-end", t_end, "--run-id", run_id, "--agents",
                "1,2,3,4", "--listen", f"tcp/{net.addresses[0]}:7447", "--expect-observer",
                "--quiet", log=tmp_path / "o0"),
        net.run(1, *LAUNCH, str(FIRST), "--t-end", t_end, "--run-id", run_id, "--agents",
                "none", "--zenoh-config", str(config), "--record", str(tmp_path / "o.rrd"),
                "--json", str(tmp_path / "o.json"), "--quiet", log=tmp_path / "o1"),
    ]
    codes = finish(procs)
    # Both hosts know every final state, so both judge consensus: not reached after 1 s.
    assert codes == [1, 1], [text(tmp_path / f"o{k}.err") for k in range(2)]
    result = json.loads((tmp_path / "o.json").read_text())
    assert result["agents"] == {}                             # no agent ran on this host
    assert_matches_reference(result, topo, {})
    recording = rrd.read(str(tmp_path / "o.rrd"))
    for agent in topo.agents:
        assert len(recording.steps(f"x/{agent.id}")) == topo.settings.n_steps + 1


def test_a_host_that_died_resumes_from_its_checkpoints(lan, tmp_path):
    """Host B (agents 3, 4 and the observer) loses every process mid-run; `--resume` on
    host B rejoins the rest of the run, which ends bit-identical and completely recorded."""
    net = lan(2)
    run_id = f"resume-{os.getpid()}"
    t_end = "30"
    topo = with_overrides(load(FIRST), t_end=float(t_end))
    listen = f"tcp/{net.addresses[0]}:7447"
    common = [*LAUNCH, str(FIRST), "--t-end", t_end, "--run-id", run_id, "--restart",
              "on-failure", "--checkpoint-every", "200", "--quiet"]
    first = net.run(0, *common, "--agents", "1,2", "--listen", listen, "--expect-observer",
                    "--run-dir", str(tmp_path / "run-a"), "--json", str(tmp_path / "a.json"),
                    log=tmp_path / "a")
    rec = tmp_path / "lan.rrd"
    host_b = [*common, "--agents", "3,4", "--connect", listen, "--record", str(rec),
              "--run-dir", str(tmp_path / "run-b"), "--json", str(tmp_path / "b.json")]
    second = net.run(1, *host_b, log=tmp_path / "b")
    deadline = time.monotonic() + 60
    while not list((tmp_path / "run-b").glob("agent-3/ckpt-*.ckpt")):
        assert time.monotonic() < deadline, text(tmp_path / "b.err")
        time.sleep(0.05)
    time.sleep(1.0)
    for pid in subprocess.run(["ip", "netns", "pids", net.hosts[1]], capture_output=True,
                              text=True).stdout.split():
        subprocess.run(["kill", "-9", pid], capture_output=True)       # host B is gone
    second.wait(timeout=30)
    assert second.returncode == -9
    resumed = net.run(1, *host_b, "--resume", "--force", log=tmp_path / "c")
    codes = finish([first, resumed])
    assert codes == [0, 1], (text(tmp_path / "a.err"), text(tmp_path / "c.err"))
    a = json.loads((tmp_path / "a.json").read_text())
    b = json.loads((tmp_path / "b.json").read_text())
    assert_matches_reference(b, topo, {i: r["state"] for i, r in
                                       {**a["agents"], **b["agents"]}.items()})
    assert_every_step_recorded(rrd.read(str(rec)), topo)


PLAIN_TCP_PROBE = """
import socket, sys
s = socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=5)
s.sendall(bytes(range(64)) * 4)          # not a TLS ClientHello
s.settimeout(3)
try:
    got = s.recv(4096)
except (TimeoutError, ConnectionResetError):
    got = b""
print(got[:1].hex())                     # '' (nothing) or '15' (a TLS alert record)
"""


def test_secure_hosts_refuse_strangers_and_deny_impersonation(lan, tmp_path):
    """Two hosts in secure mode (mutual TLS, access control from [hosts]); a third host
    tries, during the run: without a certificate (refused at the handshake), plain TCP to
    the TLS port (gets nothing), and with host beta's valid certificate posing as alpha's
    agents 1 and 2 and as the observer (stage values, telemetry with x = 99, liveliness
    tokens, a forged served window): denied. The run is bit-identical and the recording
    equals the centralised solution."""
    import numpy as np

    from agentd.runtime import keys
    net = lan(3)
    run_id = f"secure-{os.getpid()}"
    t_end = "5"
    listen = f"tls/{net.addresses[0]}:7447"
    path = tmp_path / "two-hosts.toml"
    path.write_text(FIRST.read_text() + two_hosts(listen))
    topo = with_overrides(load(path), t_end=float(t_end))
    kd = tmp_path / "keys"
    keys.init(str(kd))
    for host in ("alpha", "beta"):
        keys.issue(str(kd), host, addresses=(net.addresses[["alpha", "beta"].index(host)],))
    rec = tmp_path / "secure.rrd"
    common = ["launch", str(path), "--t-end", t_end, "--run-id", run_id, "--keys", str(kd),
              "--quiet"]
    alpha = net.run(0, *common, "--host", "alpha", "--record", str(rec), "--json",
                    str(tmp_path / "a.json"), log=tmp_path / "a")
    rogue = [str(ROOT / "tests" / "rogue_host.py"), "--connect", listen, "--ca",
             str(kd / "ca.pem"), "--run-id", run_id, "--connect-timeout", "10"]
    posing = net.python(2, *rogue, "--cert", str(kd / "beta.pem"), "--key",
                        str(kd / "beta.key"), "--agents", "1,2", "--observer",
                        "--seconds", "15", "--count", "20000")
    try:
        first = json.loads(posing.stdout.readline())
        assert first["connected"], first                 # the handshake itself succeeds
        beta = net.run(1, *common, "--host", "beta", "--json", str(tmp_path / "b.json"),
                       log=tmp_path / "b")
        stranger = net.python(2, *rogue, "--agents", "1", "--seconds", "2")
        refused = json.loads(stranger.communicate(timeout=60)[0].splitlines()[0])
        plain = net.python(2, "-c", PLAIN_TCP_PROBE, net.addresses[0], "7447")
        answer = plain.communicate(timeout=60)[0].strip()
        codes = finish([alpha, beta])
        last = json.loads(posing.communicate(timeout=60)[0].splitlines()[-1])
    finally:
        posing.kill()
    assert refused["connected"] is False, refused
    assert answer in ("", "15"), answer                 # no Zenoh byte, at most a TLS alert
    assert last["sent"] > 1000, last
    assert codes == [1, 0], (text(tmp_path / "a.err"), text(tmp_path / "b.err"))
    a = json.loads((tmp_path / "a.json").read_text())
    b = json.loads((tmp_path / "b.json").read_text())
    assert_matches_reference(a, topo, {i: r["state"] for i, r in
                                       {**a["agents"], **b["agents"]}.items()})
    recording = rrd.read(str(rec))
    assert_every_step_recorded(recording, topo)
    reference = simulate(topo)
    for agent in topo.agents:
        assert np.array_equal(recording.values(f"x/{agent.id}"),
                              np.array(reference.samples[agent.id].columns["x"]))
    assert "warning" not in text(tmp_path / "a.err") + text(tmp_path / "b.err")
