"""Zenoh session configuration. Safe by default: peer mode, listen on 127.0.0.1 only,
multicast scouting off; peers find each other through an explicit rendezvous endpoint (the
launcher's) and gossip. A user's JSON5 file replaces the defaults (LAN use is opt-in).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import zenoh

LOOPBACK_LISTEN = "tcp/127.0.0.1:0"


class ZenohConfigError(ValueError):
    pass


@dataclass(frozen=True)
class NetworkOptions:
    connect: tuple[str, ...] = ()        # rendezvous endpoints to connect to
    listen: tuple[str, ...] = ()         # empty: 127.0.0.1 on a free port (or the file's own)
    config_file: str | None = None       # user JSON5; agentd then sets only endpoints given

    def to_args(self) -> list[str]:
        """The same options as command-line flags, for child processes."""
        args: list[str] = []
        for endpoint in self.connect:
            args += ["--connect", endpoint]
        for endpoint in self.listen:
            args += ["--listen", endpoint]
        if self.config_file:
            args += ["--zenoh-config", self.config_file]
        return args


def build(options: NetworkOptions) -> zenoh.Config:
    if options.config_file:
        try:
            config = zenoh.Config.from_file(options.config_file)
        except Exception as exc:
            raise ZenohConfigError(f"{options.config_file}: not a usable Zenoh config: {exc}")\
                from None
    else:
        config = zenoh.Config()
        _insert(config, "mode", "peer")
        _insert(config, "scouting/multicast/enabled", False)
        _insert(config, "scouting/gossip/enabled", True)
        _insert(config, "scouting/delay", 0)
        _insert(config, "connect/retry", {"period_init_ms": 20, "period_max_ms": 500,
                                          "period_increase_factor": 2})
    if options.listen:
        _insert(config, "listen/endpoints", list(options.listen))
    elif not options.config_file:
        _insert(config, "listen/endpoints", [LOOPBACK_LISTEN])
    if options.connect:
        _insert(config, "connect/endpoints", list(options.connect))
    return config


def _insert(config: zenoh.Config, key: str, value: object) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except Exception as exc:
        raise ZenohConfigError(f"zenoh config {key}={value!r}: {exc}") from None


def open_session(options: NetworkOptions) -> zenoh.Session:
    return zenoh.open(build(options))
