"""The network, host and key options of a launch, checked before any process starts (one
line per problem, exit 2): endpoints that must be bindable, what reaches beyond this machine
(refused without --keys unless --insecure), a host's part of a [hosts] table, and secure
mode's TLS files and access control."""

from __future__ import annotations

import argparse
import errno
import ipaddress
import json
import os
import socket
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

from agentd.core.spec import Topology
from agentd.formats.topology import HOST_PATTERN
from agentd.runtime.errors import InputError
from agentd.runtime.placement import RUNTIME_ENV
from agentd.runtime.zenoh_config import NetworkOptions, ZenohConfigError, bad_runtime, build


def network(args: argparse.Namespace, launch: bool = False) -> NetworkOptions:
    """The Zenoh options of the command line, checked (and, for a launch, refused if they
    reach beyond this machine without --keys or --insecure)."""
    if args.zenoh_config and not Path(args.zenoh_config).is_file():
        raise InputError(f"{args.zenoh_config}: --zenoh-config: file not found")
    net = NetworkOptions(tuple(args.connect), tuple(args.listen), args.zenoh_config,
                         multicast=args.multicast, mode=args.zenoh_mode,
                         gossip=args.zenoh_gossip != "off")
    try:
        build(net)
    except ZenohConfigError as exc:
        raise InputError(f"--zenoh-config/--connect/--listen: {exc}") from None
    if launch:
        insecure_check(args, net)
        runtime_check()
    for endpoint in net.listen:
        check_listen(endpoint)
    return net


# Two sessions with agentd's defaults (multicast off), one listening on a free 127.0.0.1
# port, the other linked to it, so that every Zenoh runtime starts; in a child process: a
# bad ZENOH_RUNTIME makes Zenoh panic there, with its backtrace, not here.
RUNTIME_PROBE = """
import sys, time
from agentd.runtime.launcher import free_loopback_endpoint
from agentd.runtime.zenoh_config import NetworkOptions, open_session
endpoint = free_loopback_endpoint()
a = open_session(NetworkOptions(listen=(endpoint,)))
b = open_session(NetworkOptions(connect=(endpoint,)))
deadline = time.monotonic() + 10
while not list(b.info.peers_zid()) and time.monotonic() < deadline:
    time.sleep(0.01)
linked = bool(list(b.info.peers_zid()))
b.close()
a.close()
sys.exit(0 if linked else 3)
"""


def runtime_check() -> None:
    """A user's ZENOH_RUNTIME (passed to every child) must be one Zenoh can start with."""
    value = os.environ.get(RUNTIME_ENV)
    if value is None:
        return
    try:
        probe = subprocess.run([sys.executable, "-c", RUNTIME_PROBE], capture_output=True,
                               text=True, timeout=30, env={**os.environ,
                                                            "RUST_BACKTRACE": "0"})
    except subprocess.TimeoutExpired:
        raise InputError(f"ZENOH_RUNTIME={value!r}: a Zenoh session did not open with it "
                         "within 30 s") from None
    panicked = "panicked at" in probe.stderr      # a Zenoh thread's panic ends no process
    if probe.returncode == 3 and not panicked:
        raise InputError(f"ZENOH_RUNTIME={value!r}: two Zenoh sessions did not link with it "
                         "within 10 s")
    if probe.returncode != 0 or panicked:
        lines = probe.stderr.splitlines()
        after = [lines[k + 1] for k, line in enumerate(lines[:-1]) if "panicked at" in line]
        why = (after or lines[-1:] or ["no message"])[0].strip()
        raise InputError(bad_runtime(value, why))


def check_listen(endpoint: str) -> None:
    """A tcp/udp --listen endpoint must be bindable here: not in use, an address of this
    host (checked by binding it for a moment, on the address given only). TCP is bound with
    SO_REUSEADDR, as Zenoh binds its listeners: a connection of an earlier run still in
    TIME_WAIT on the port does not count, only a live listener does."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "udp", "tls", "quic"):
        return
    host, _, port = rest.split("#", 1)[0].rpartition(":")
    host = host.strip("[]")
    if not port.isdigit() or int(port) == 0:
        return
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    kind = socket.SOCK_DGRAM if proto in ("udp", "quic") else socket.SOCK_STREAM
    with socket.socket(family, kind) as sock:
        if kind == socket.SOCK_STREAM:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, int(port)))
        except OSError as exc:
            why = {errno.EADDRINUSE: "port in use",
                   errno.EADDRNOTAVAIL: "not an address of this host"}.get(exc.errno,
                                                                           exc.strerror)
            raise InputError(f"--listen: {endpoint}: {why}") from None


LOOPBACK_NAMES = ("localhost",)


def beyond_loopback(endpoint: str) -> bool:
    """An IP endpoint whose address is not loopback (Unix sockets never are)."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "udp", "tls", "quic", "ws"):
        return False
    host = rest.split("#", 1)[0].rpartition(":")[0].strip("[]")
    if host in LOOPBACK_NAMES:
        return False
    try:
        return not ipaddress.ip_address(host).is_loopback
    except ValueError:
        return True                     # a host name: may resolve anywhere


def host_part(args: argparse.Namespace, topo: Topology) -> argparse.Namespace:
    """--host NAME: the command line with this host's agents, recording role and endpoints
    from the [hosts] table (a copy; `args` is left as given)."""
    if args.host is None:
        if args.keys:
            raise InputError("--keys: needs --host NAME (the certificate to use)")
        return args
    if not HOST_PATTERN.match(args.host):
        raise InputError(f"--host: {args.host!r}: not a host name")
    if not topo.hosts:
        if args.agents is not None or args.expect_observer:
            raise InputError("--host: the file has no [hosts] table; without one, --host runs "
                             "every agent here")
        return args
    spec = topo.host(args.host)
    if spec is None:
        raise InputError(f"{args.topology}: --host: no host {args.host!r} in [hosts] "
                         f"(hosts: {', '.join(h.name for h in topo.hosts)})")
    if args.agents is not None:
        raise InputError("--agents: not with --host (the [hosts] table says which agents run "
                         "here)")
    if not args.run_id and len(topo.hosts) > 1:
        raise InputError("--host: a run split across hosts needs the same --run-id on every "
                         "host")
    recorder = next((h.name for h in topo.hosts if h.records), None)
    if args.record and recorder != args.host:
        raise InputError(f"--record: host {args.host!r} does not record this run"
                         + (f" ({recorder!r} does)" if recorder else
                            " (no host has record = true)"))
    if recorder == args.host and not args.record:
        raise InputError(f"--record: host {args.host!r} records this run ([hosts.{args.host}] "
                         f"record = true): give --record FILE")
    if args.expect_observer:
        raise InputError("--expect-observer: not with --host (the [hosts] table says who "
                         "records)")
    listen = args.listen or ([spec.listen] if spec.listen else [])
    # Hubs link directly, each to every host before it in the table (a full mesh: the
    # access control trusts a link for its own host's keys only, so nothing is relayed).
    connect = list(args.connect)
    for other in topo.hosts[:topo.hosts.index(spec)]:
        if other.listen and other.listen not in connect:
            connect.append(other.listen)
    return argparse.Namespace(**{**vars(args), "agents": ",".join(spec.agents) or "none",
                                 "expect_observer": recorder is not None
                                 and recorder != args.host,
                                 "listen": listen, "connect": connect})


def secure_network(args: argparse.Namespace, topo: Topology, net: NetworkOptions,
                    run_id: str) -> NetworkOptions:
    """--keys: the same network, over mutual TLS, with the hub's access control."""
    from agentd.formats.access_policy import access_control
    from agentd.runtime.keys import KeysError, for_host
    if args.zenoh_config:
        raise InputError("--keys: not with --zenoh-config (agentd configures TLS and the "
                         "access control itself)")
    for flag, endpoints in (("--listen", net.listen), ("--connect", net.connect)):
        for endpoint in endpoints:
            if not endpoint.startswith("tls/"):
                raise InputError(f"{flag}: {endpoint}: secure mode links hosts over TLS "
                                 f"only: use tls/ADDRESS:PORT")
    try:
        tls = for_host(args.keys, args.host)
    except KeysError as exc:
        raise InputError(str(exc)) from None
    access = json.dumps(access_control(topo, run_id, args.host))
    secure = replace(net, tls=tls, access=access)
    try:
        build(secure)
    except ZenohConfigError as exc:
        raise InputError(f"--keys: {exc}") from None
    return secure


def insecure_check(args: argparse.Namespace, net: NetworkOptions) -> None:
    """Refuse what lets others into the run without --keys, unless --insecure (then warn):
    endpoints beyond this machine, multicast, a Zenoh config of the user's; and TCP
    listeners on loopback (`--listen tcp/127.0.0.1:P`, `--local-links tcp`), which every
    local user can connect to (the default Unix sockets are in a 0700 directory)."""
    if args.keys:
        return
    beyond = [e for e in net.listen + net.connect if beyond_loopback(e)]
    reasons = beyond + (["--multicast"] if net.multicast else []) \
        + ([f"--zenoh-config {net.config_file}"] if net.config_file else [])
    local = [e for e in net.listen if e not in beyond and _ip_endpoint(e)]
    local += ["--local-links tcp"] if getattr(args, "local_links", "unix") == "tcp" else []
    if not reasons and not local:
        return
    if not args.insecure:
        if reasons:
            raise InputError(f"{', '.join(reasons)}: reaches beyond this machine without "
                             f"authentication; give --keys DIR --host NAME (README, "
                             f"\"Security\"), or --insecure to allow anyone on the network "
                             "in")
        raise InputError(f"{', '.join(local)}: a TCP listener on loopback lets every local "
                         "user join this run; give --keys DIR --host NAME (README, "
                         "\"Security\"), or --insecure to allow them in")
    if reasons:
        print(f"warning: --insecure: {', '.join(reasons)}: any host that reaches these "
              f"endpoints can join, read and steer this run", file=sys.stderr)
    if local:
        print(f"warning: --insecure: {', '.join(local)}: any local user can join, read and "
              "steer this run", file=sys.stderr)


def _ip_endpoint(endpoint: str) -> bool:
    return endpoint.partition("/")[0] in ("tcp", "udp", "tls", "quic", "ws")
