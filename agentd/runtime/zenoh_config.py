"""Zenoh session configuration. Safe by default: peer mode, listen on 127.0.0.1 only,
multicast scouting off; peers find each other through an explicit rendezvous endpoint (the
launcher's) and gossip. LAN use is opt-in: other listen endpoints, explicit peers to connect
to, multicast scouting, or a user's own JSON5 file (which replaces agentd's defaults).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace

import zenoh

from agentd.runtime.keys import TlsFiles
from agentd.runtime.placement import RUNTIME_ENV

LOOPBACK_LISTEN = "tcp/127.0.0.1:0"


class ZenohConfigError(ValueError):
    pass


MULTICAST_GROUP = "224.0.0.224:7446"   # Zenoh's default scouting group


@dataclass(frozen=True)
class NetworkOptions:
    connect: tuple[str, ...] = ()        # rendezvous endpoints to connect to
    listen: tuple[str, ...] = ()         # empty: 127.0.0.1 on a free port (or the file's own)
    config_file: str | None = None       # user JSON5; agentd then sets only endpoints given
    multicast: bool = False              # multicast scouting (opt-in, LAN only)
    mode: str = "peer"                   # "router": a hub on a LAN; "client": its children
    gossip: bool = True                  # off for a LAN hub (other hosts via its links only)
    extra_listen: tuple[str, ...] = ()   # added to the listeners (the hub's loopback face)
    tls: TlsFiles | None = None          # secure mode: mutual TLS with the run CA
    access: str | None = None            # secure mode: access_control section, as JSON
    tuning: str | None = None            # {config key: value} as JSON, applied last

    @property
    def is_lan(self) -> bool:
        """Anything beyond the loopback default was asked for."""
        return bool(self.connect or self.listen or self.config_file or self.multicast)


def with_lease(options: NetworkOptions, lease_s: float) -> NetworkOptions:
    """The same options with a Zenoh link lease of `lease_s` (Zenoh's default is 10 s, with
    4 keep-alives per lease): a peer silent this long is dropped. Only tests shorten it, so
    that a pause "past the lease" takes seconds, not tens of seconds."""
    tuning = {**json.loads(options.tuning or "{}"),
              "transport/link/tx/lease": round(lease_s * 1000),
              "transport/link/tx/keep_alive": 4}
    return replace(options, tuning=json.dumps(tuning))


def build(options: NetworkOptions) -> zenoh.Config:
    if options.config_file:
        try:
            config = zenoh.Config.from_file(options.config_file)
        except Exception as exc:
            raise ZenohConfigError(f"{options.config_file}: not a usable Zenoh config: {exc}")\
                from None
    else:
        config = zenoh.Config()
        _insert(config, "mode", options.mode)
        _insert(config, "scouting/multicast/enabled", False)
        _insert(config, "scouting/gossip/enabled", options.gossip)
        _insert(config, "scouting/delay", 0)
        _insert(config, "connect/retry", {"period_init_ms": 20, "period_max_ms": 500,
                                          "period_increase_factor": 2})
        # Zenoh would map a 16 MB shared-memory pool into every process that sends a
        # payload > 3 KB to a local peer (telemetry batches): +28 MB RSS per agent, measured.
        _insert(config, "transport/shared_memory/enabled", False)
    if options.config_file and options.mode == "router":
        _insert(config, "mode", "router")
    if options.listen:
        listen = list(options.listen)
    elif options.config_file:
        listen = _file_listeners(config, options.mode)
    else:
        listen = [] if options.extra_listen or options.mode == "client" else [LOOPBACK_LISTEN]
    _insert(config, "listen/endpoints", listen + list(options.extra_listen))
    if options.connect:
        _insert(config, "connect/endpoints", list(options.connect))
    if options.multicast:
        _insert(config, "scouting/multicast/enabled", True)
        _insert(config, "scouting/multicast/address", MULTICAST_GROUP)
        _insert(config, "scouting/multicast/listen", True)
        _insert(config, "scouting/multicast/autoconnect",
                {"router": ["router"], "peer": ["router", "peer"]})
    if options.tls:
        _insert(config, "transport/link/tls", {
            "root_ca_certificate": options.tls.ca, "enable_mtls": True,
            "listen_certificate": options.tls.certificate,
            "listen_private_key": options.tls.key,
            "connect_certificate": options.tls.certificate,
            "connect_private_key": options.tls.key,
            # Peers are identified by the CA and their certificate's CN (the access control
            # keys on it), not by the address they were reached at.
            "verify_name_on_connect": False})
    if options.access:
        _insert(config, "access_control", json.loads(options.access))
    for key, value in json.loads(options.tuning or "{}").items():
        _insert(config, key, value)
    return config


def _file_listeners(config: zenoh.Config, mode: str) -> list[str]:
    raw = json.loads(config.get_json("listen/endpoints"))
    if isinstance(raw, dict):
        raw = raw.get(mode, [])
    return list(raw or [])


def _insert(config: zenoh.Config, key: str, value: object) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except Exception as exc:
        raise ZenohConfigError(f"zenoh config {key}={value!r}: {exc}") from None


def open_session(options: NetworkOptions) -> zenoh.Session:
    config = build(options)
    try:
        return zenoh.open(config)
    except BaseException as exc:       # a Rust panic arrives as pyo3's PanicException
        if type(exc).__name__ != "PanicException":
            raise
        said = str(exc).splitlines()[0] if str(exc) else "no message"
        runtime = os.environ.get(RUNTIME_ENV)
        if runtime is None:
            raise ZenohConfigError(f"Zenoh panicked opening a session: {said}") from None
        raise ZenohConfigError(bad_runtime(runtime, said)) from None


def bad_runtime(value: str, why: str) -> str:
    """The one line for a ZENOH_RUNTIME Zenoh cannot start with."""
    return (f"{RUNTIME_ENV}={value!r}: not a usable Zenoh runtime setting (RON, e.g. "
            f"'(rx: (worker_threads: 2))'): {why}")
