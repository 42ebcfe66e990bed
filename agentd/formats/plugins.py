"""The registry of laws and plants: Python entry points in the groups `agentd.laws` and
`agentd.plants` (agentd's own are registered the same way, in pyproject.toml). Only what a
topology names is imported; a topology never names code by path.
"""

from __future__ import annotations

from importlib import metadata

from agentd.core.model import Law, Plant
from agentd.core.spec import ModelName

GROUPS = {"law": "agentd.laws", "plant": "agentd.plants"}
BASES = {"law": Law, "plant": Plant}


class PluginError(ValueError):
    """A named law or plant that is not installed, or does not load as one."""


def installed(kind: str) -> dict[str, metadata.EntryPoint]:
    """Name -> entry point of every installed plug-in of this kind ("law" or "plant"),
    without importing any."""
    return {ep.name: ep for ep in metadata.entry_points(group=GROUPS[kind])}


def describe(kind: str, name: str, ep: metadata.EntryPoint | None = None) -> ModelName:
    ep = ep or installed(kind).get(name)
    dist = getattr(ep, "dist", None) if ep else None
    return ModelName(name, dist.name if dist else "", dist.version if dist else "")


_loaded: dict[tuple[str, str], tuple[type, ModelName]] = {}


def load(kind: str, name: str) -> tuple[type, ModelName]:
    """The class registered as `name` and where it comes from; PluginError naming the
    installed ones if there is none, or saying why it is not a usable plug-in."""
    key = (kind, name)
    if key in _loaded:
        return _loaded[key]
    found = installed(kind)
    ep = found.get(name)
    if ep is None:
        names = ", ".join(sorted(found)) or "none"
        raise PluginError(f"unknown {kind} {name!r} (installed: {names})")
    label = describe(kind, name, ep)
    where = f"{kind} {name!r} ({label.distribution} {label.version})"
    try:
        cls = ep.load()
    except Exception as exc:  # a plug-in's import may fail in any way: name it, once
        raise PluginError(f"{where} does not load: {type(exc).__name__}: {exc}") from None
    base = BASES[kind]
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise PluginError(f"{where} is not a subclass of agentd.core.model.{base.__name__}")
    missing = [m for m in ("derivative",) if getattr(cls, m) is getattr(base, m)]
    if missing:
        raise PluginError(f"{where} does not define {', '.join(missing)}()")
    _loaded[key] = (cls, label)
    return cls, label
