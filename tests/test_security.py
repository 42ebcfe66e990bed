"""Secure mode: keys, the access-control policy (a pure function of the topology, then
enforced by a real Zenoh hub on loopback TLS), and the command line's refusals. The
multi-host runs with rogue hosts are in test_lan.py (network namespaces)."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import zenoh

from agentd.core.spec import HostSpec
from agentd.formats import wire
from agentd.formats.access_policy import access_control
from agentd.formats.topology import load, parse
from agentd.runtime import keys
from agentd.runtime.launcher import free_loopback_endpoint
from agentd.runtime.zenoh_config import NetworkOptions, open_session

from conftest import FIRST, ROOT, agentd, in_process, shipped, two_hosts

ROGUE = ROOT / "tests" / "rogue_host.py"
TWO_HOSTS = two_hosts("tls/127.0.0.1:7447")


def two_host_topology(tmp_path: Path, extra: str = TWO_HOSTS) -> Path:
    path = tmp_path / "two-hosts.toml"
    path.write_text(FIRST.read_text() + extra)
    return path


@pytest.fixture(scope="module")
def keydir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("keys") / "run-keys"
    keys.init(str(d))
    for host in ("alpha", "beta"):
        keys.issue(str(d), host)
    return d


# -- keys --------------------------------------------------------------------------------

def test_keys_are_owner_only_and_verified(keydir):
    assert stat.S_IMODE(os.stat(keydir).st_mode) == 0o700
    for f in keydir.iterdir():
        assert stat.S_IMODE(os.stat(f).st_mode) == 0o600, f
    files = keys.for_host(str(keydir), "alpha")
    assert files.certificate.endswith("alpha.pem") and files.key.endswith("alpha.key")


def test_keys_cli_and_refusals(tmp_path):
    d = tmp_path / "k"
    assert in_process("keys", "init", str(d)).returncode == 0
    again = in_process("keys", "init", str(d))
    assert again.returncode == 2 and "exists (use --force" in again.stderr
    assert in_process("keys", "issue", str(d), "--host", "alpha", "--address", "10.1.2.3"
                  ).returncode == 0
    bad = in_process("keys", "issue", str(d), "--host", "../x")
    assert bad.returncode == 2 and "not a host name" in bad.stderr
    nothing = in_process("keys", "issue", str(tmp_path / "none"), "--host", "a")
    assert nothing.returncode == 2 and "no CA here" in nothing.stderr

    os.chmod(d / "alpha.key", 0o644)
    with pytest.raises(keys.KeysError, match="readable by others"):
        keys.for_host(str(d), "alpha")
    os.chmod(d / "alpha.key", 0o600)
    (d / "beta.pem").write_bytes((d / "alpha.pem").read_bytes())      # a renamed cert
    (d / "beta.key").write_bytes((d / "alpha.key").read_bytes())
    os.chmod(d / "beta.key", 0o600)
    with pytest.raises(keys.KeysError, match="certificate is for"):
        keys.for_host(str(d), "beta")
    other = tmp_path / "other"                       # a certificate of another CA
    keys.init(str(other))
    keys.issue(str(other), "alpha")
    (d / "alpha.pem").write_bytes((other / "alpha.pem").read_bytes())
    with pytest.raises(keys.KeysError, match="not signed by"):
        keys.for_host(str(d), "alpha")
    with pytest.raises(keys.KeysError, match="not found"):
        keys.for_host(str(d), "gamma")


# -- the policy as data --------------------------------------------------------------------

def rules_for(policy: dict, subject: str) -> list[dict]:
    names = {r for p in policy["policies"] if subject in p["subjects"] for r in p["rules"]}
    return [r for r in policy["rules"] if r["id"] in names]


def allowed(policy: dict, subject: str, message: str, key: str, flow: str = "ingress"
            ) -> bool:
    """Does `subject` get `message` on the concrete `key` past the policy (exact keys or
    a trailing /** in the rules, as agentd writes them)?"""
    def covers(pattern: str) -> bool:
        if pattern.endswith("/**"):
            return key == pattern[:-3] or key.startswith(pattern[:-2])
        return key == pattern
    return any(message in r["messages"] and flow in r["flows"]
               and any(covers(k) for k in r["key_exprs"])
               for r in rules_for(policy, subject) + rules_for(policy, "every link"))


def test_the_policy_is_a_pure_function_of_the_hosts(tmp_path):
    topo = load(two_host_topology(tmp_path))
    a = access_control(topo, "run1", "alpha")
    assert a == access_control(topo, "run1", "alpha")
    assert a["default_permission"] == "deny" and a["enabled"] is True
    b = access_control(topo, "run1", "beta")
    assert a["rules"] == b["rules"]                     # same rules, other local subject
    local = "this host's processes"
    for policy, here, there, mine, theirs in ((a, "alpha", "beta", "1", "3"),
                                              (b, "beta", "alpha", "3", "1")):
        for who in (local, f"host {here}"):
            assert allowed(policy, who, "put", wire.stage_key("run1", mine))
            assert not allowed(policy, who, "put", wire.stage_key("run1", theirs))
        assert allowed(policy, f"host {there}", "put", wire.telemetry_key("run1", theirs))
        assert not allowed(policy, f"host {there}", "put", wire.telemetry_key("run1", mine))
        assert not allowed(policy, f"host {there}", "liveliness_token",
                           wire.alive_key("run1", mine))
        assert not allowed(policy, f"host {there}", "reply",
                           wire.window_key("run1", mine) + "/17")
        assert allowed(policy, f"host {there}", "reply",
                       wire.history_key("run1", theirs) + "/3")
        assert allowed(policy, f"host {there}", "declare_subscriber",
                       wire.telemetry_wildcard("run1"))
        assert not allowed(policy, f"host {there}", "put", wire.stage_key("run2", theirs))
    # Only the recording host (alpha) may declare the observer's tokens.
    for key in (wire.observer_alive_key("run1"), wire.recorded_key("run1", "3")):
        assert allowed(a, "host alpha", "liveliness_token", key)
        assert not allowed(a, "host beta", "liveliness_token", key)
        assert not allowed(b, local, "liveliness_token", key)


def test_a_topology_without_hosts_is_one_host_and_bad_hosts_are_refused(tmp_path):
    topo = load(FIRST)
    p = access_control(topo, "r", "solo")
    assert allowed(p, "this host's processes", "liveliness_token", wire.recorded_key("r", "4"))
    assert not allowed(p, "host other", "put", wire.stage_key("r", "1"))
    with pytest.raises(ValueError):
        access_control(load(two_host_topology(tmp_path)), "r", "gamma")
    data = shipped(FIRST)
    data["hosts"] = {"a": {"agents": ["1", "2", "9"], "record": True},
                     "b": {"agents": ["2"], "record": True, "listen": "tcp/1.2.3.4:5"},
                     "bad/name": {"agents": []}}
    with pytest.raises(Exception) as err:
        parse(data, "t.toml")
    text = str(err.value)
    for needle in ("no agent '9'", "already on host 'a'", "agents on no host: 3, 4",
                   "more than one recording host", 'TLS endpoint "tls/ADDRESS:PORT"',
                   "'bad/name'"):
        assert needle in text, text
    ok = load(two_host_topology(tmp_path))
    assert ok.host("beta") == HostSpec("beta", ("3", "4"), False, None)
    assert ok.host_of("2").name == "alpha"


# -- the policy enforced by a real hub (loopback TLS, Unix socket) ---------------------------

def rogue(endpoint: str, keydir: Path, host: str | None, run: str, *args: str
          ) -> dict:
    cmd = [sys.executable, str(ROGUE), "--connect", endpoint, "--ca", str(keydir / "ca.pem"),
           "--run-id", run, "--seconds", "3", "--count", "400", *args]
    if host:
        cmd += ["--cert", str(keydir / f"{host}.pem"), "--key", str(keydir / f"{host}.key")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert "Traceback" not in out.stderr, out.stderr
    lines = [json.loads(x) for x in out.stdout.splitlines()]
    return {k: v for line in lines for k, v in line.items()}


def test_the_hub_enforces_the_policy(keydir, tmp_path):
    """Host alpha's hub (agents 1, 2, records) with its generated policy; a local child on
    the Unix socket listens to the whole run. A rogue holding beta's valid certificate gets
    nothing of alpha's through; beta's own keys do pass (so the link itself works)."""
    topo = load(two_host_topology(tmp_path))
    run = f"acl-{os.getpid()}"
    tls_endpoint = free_loopback_endpoint().replace("tcp/", "tls/")
    with tempfile.TemporaryDirectory(prefix="agentd-") as private:
        local = f"unixsock-stream/{private}/hub.sock"
        hub = open_session(NetworkOptions(
            listen=(tls_endpoint,), mode="router", gossip=False, extra_listen=(local,),
            tls=keys.for_host(str(keydir), "alpha"),
            access=json.dumps(access_control(topo, run, "alpha"))))
        child = open_session(NetworkOptions(connect=(local,), mode="client"))
        seen: list[str] = []
        subs = [child.declare_subscriber(f"agentd/{run}/**", zenoh.handlers.RingChannel(4096)),
                child.liveliness().declare_subscriber(f"agentd/{run}/**",
                                                      zenoh.handlers.RingChannel(4096))]

        def drain() -> set[str]:
            for s in subs:
                while (sample := s.try_recv()) is not None:
                    seen.append(str(sample.key_expr))
            return set(seen)
        try:
            time.sleep(0.5)
            posing = rogue(tls_endpoint, keydir, "beta", run, "--agents", "1,2", "--observer")
            assert posing["connected"] and posing["sent"] > 100, posing
            time.sleep(0.5)
            assert drain() == set(), sorted(seen)[:10]
            own = rogue(tls_endpoint, keydir, "beta", run, "--agents", "3")
            assert own["connected"], own
            time.sleep(0.5)
            got = drain()
            assert {wire.stage_key(run, "3"), wire.telemetry_key(run, "3"),
                    wire.alive_key(run, "3")} <= got, got
            assert not any("/1/" in k or k.endswith("/1") for k in got), got
            refused = rogue(tls_endpoint, keydir, None, run, "--agents", "3")
            assert refused["connected"] is False, refused
        finally:
            for s in subs:
                s.undeclare()
            child.close()
            hub.close()


# -- command line --------------------------------------------------------------------------

@pytest.mark.parametrize("args, needle", [
    (["--listen", "tcp/10.11.12.13:7447"], "reaches beyond this machine without auth"),
    (["--connect", "tcp/10.11.12.13:7447"], "give --keys DIR --host NAME"),
    (["--multicast"], "--multicast: reaches beyond"),
    (["--keys", "K"], "--keys: needs --host NAME"),
    (["--host", "gamma", "--run-id", "r"], "no host 'gamma' in [hosts]"),
    (["--host", "beta"], "needs the same --run-id on every host"),
    (["--host", "beta", "--run-id", "r", "--agents", "3"], "--agents: not with --host"),
    (["--host", "beta", "--run-id", "r", "--record", "x.rrd"], "does not record this run"),
    (["--host", "alpha", "--run-id", "r"], "records this run"),
    (["--host", "beta", "--run-id", "r", "--keys", "K", "--connect", "tcp/127.0.0.1:9"],
     "secure mode links hosts over TLS only"),
    (["--host", "beta", "--run-id", "r", "--keys", "NOKEYS"], "--keys: not found"),
])
def test_launch_refuses_insecure_or_inconsistent_options(args, needle, keydir, tmp_path):
    path = two_host_topology(tmp_path)
    args = [str(keydir) if a == "K" else str(tmp_path / "nokeys") if a == "NOKEYS" else a
            for a in args]
    result = agentd("launch", str(path), "--t-end", "0.1", *args, cwd=tmp_path, timeout=60)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert needle in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_a_secure_run_on_one_host_is_bit_identical(keydir, tmp_path):
    """No [hosts] table: --keys --host runs everything here over the hub's Unix socket,
    under the access control; same result as the centralised solver, fully recorded. The
    private directory of a launcher that was SIGKILLed earlier is removed, a live
    launcher's is kept, and this launcher leaves none behind."""
    from agentd.core.reference import simulate
    from agentd.formats import rrd
    from agentd.formats.topology import with_overrides

    from conftest import assert_every_step_recorded
    topo = with_overrides(load(FIRST), t_end=1.0)
    rec = tmp_path / "secure.rrd"
    out = tmp_path / "secure.json"
    # A short $TMPDIR (the launcher falls back to /tmp where socket paths would be too
    # long, and then would not look here).
    tmp = Path(tempfile.mkdtemp(prefix="s", dir="/tmp"))
    gone = subprocess.Popen(["true"])             # a launcher pid that no longer exists
    gone.wait()
    stale = tmp / f"agentd-{gone.pid}-k1lled00"
    live = tmp / f"agentd-{os.getpid()}-running0"
    for d in (stale, live):
        d.mkdir(parents=True, mode=0o700)
    result = agentd("launch", str(FIRST), "--t-end", "1", "--keys", str(keydir), "--host",
                    "alpha", "--record", str(rec), "--json", str(out), "--quiet",
                    cwd=tmp_path, timeout=120, env={"TMPDIR": str(tmp)})
    assert result.returncode == 1, result.stderr          # 1 s: consensus not reached yet
    assert sorted(p.name for p in tmp.iterdir()) == [live.name]
    shutil.rmtree(tmp)
    data = json.loads(out.read_text())
    reference = simulate(topo)
    for a in topo.agents:
        assert data["agents"][a.id]["state"] == reference.final_state[a.id]
    assert_every_step_recorded(rrd.read(str(rec)), topo)


OTHER_USER_PROBE = """
import json, os, socket, sys
import zenoh                                    # loaded first, then the identity is dropped
path, uid = sys.argv[1], int(sys.argv[2])
os.setgroups([]); os.setgid(uid); os.setuid(uid)
out = {"uid": os.getuid()}
try:
    with socket.socket(socket.AF_UNIX) as s:
        s.connect(path)
    out["socket"] = "connected"
except OSError as exc:
    out["socket"] = type(exc).__name__
c = zenoh.Config()
for k, v in (("mode", "client"), ("scouting/multicast/enabled", False),
             ("connect/endpoints", ["unixsock-stream/" + path]), ("connect/timeout_ms", 2000)):
    c.insert_json5(k, json.dumps(v))
try:
    zenoh.open(c).close()
    out["zenoh"] = "joined"
except Exception as exc:
    out["zenoh"] = "refused"
print(json.dumps(out))
"""


def _other_user() -> tuple[int, str | None]:
    """A fresh system user (removed afterwards), or an unused uid where useradd is missing."""
    name = f"agentd-other-{os.getpid() % 100000}"
    made = subprocess.run(["useradd", "--system", "--no-create-home", "--shell",
                           "/usr/sbin/nologin", name], capture_output=True, text=True)
    if made.returncode == 0:
        import pwd
        return pwd.getpwnam(name).pw_uid, name
    return 54321, None


def _tcp_listeners(pids: list[int]) -> list[str]:
    inodes = set()
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:          # LISTEN
                found.append(f[1])
    return found


@pytest.mark.process
@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to act as another user")
@pytest.mark.parametrize("mode", ["secure", "default"])
def test_another_local_user_cannot_join_a_local_run(mode, keydir, tmp_path):
    """Secure mode and the default alike: the run's links are Unix sockets in a 0700
    directory; another user can neither open the hub's socket nor join over Zenoh, and no
    process of the run listens on TCP."""
    from conftest import processes
    t0 = time.time()
    out = tmp_path / "r.json"
    secure = ["--keys", str(keydir), "--host", "alpha"] if mode == "secure" else []
    proc = subprocess.Popen([sys.executable, "-m", "agentd", "launch", str(FIRST), "--t-end",
                             "20", *secure, "--json", str(out),
                             "--quiet"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    uid, name = _other_user()
    try:
        sock = None
        deadline = time.monotonic() + 30
        while sock is None and time.monotonic() < deadline:
            found = [p for p in Path(tempfile.gettempdir()).glob("agentd-*/hub.sock")
                     if p.stat().st_ctime >= t0 - 1]
            sock = found[0] if found else None
            time.sleep(0.05)
        assert sock is not None, "no hub socket"
        assert stat.S_IMODE(os.stat(sock.parent).st_mode) == 0o700
        while len(processes("agentd", parent=proc.pid)) < 4:  # every agent has started
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.05)
        time.sleep(1.0)                                   # the run is under way
        tree = [proc.pid, *processes("agentd", parent=proc.pid)]
        assert _tcp_listeners(tree) == []                 # nothing to reach over TCP
        probe = subprocess.run([sys.executable, "-c", OTHER_USER_PROBE, str(sock), str(uid)],
                               capture_output=True, text=True, timeout=60)
        seen = json.loads(probe.stdout)
        _, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
        if name:
            subprocess.run(["userdel", name], capture_output=True)
    assert seen == {"uid": uid, "socket": "PermissionError", "zenoh": "refused"}, seen
    assert proc.returncode in (0, 1), err
    data = json.loads(out.read_text())
    from agentd.core.reference import simulate
    from agentd.formats.topology import with_overrides
    topo = with_overrides(load(FIRST), t_end=20.0)
    reference = simulate(topo)
    for a in topo.agents:
        assert data["agents"][a.id]["state"] == reference.final_state[a.id]
