"""Checkpoint files: one agent node's snapshot (agentd.core.node.AgentNode.snapshot) on disk.

Layout of a file: MAGIC, then the SHA-256 of the body, then the body (msgpack of the
snapshot; floats are float64, so a restore is bit-exact). Files are written atomically
(temporary file, fsync, rename, fsync of the directory) as
`<run dir>/agent-<id>/ckpt-<step:012d>.ckpt`; the newest KEEP are kept. A file that is
truncated or altered fails its checksum and the previous one is used.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import msgpack

MAGIC = b"AGENTD-CHECKPOINT-1\n"
DIGEST = 32
KEEP = 3


class CheckpointError(ValueError):
    pass


def encode(snapshot: dict) -> bytes:
    body = msgpack.packb(snapshot, use_bin_type=True)
    return MAGIC + hashlib.sha256(body).digest() + body


def decode(data: bytes) -> dict:
    if not data.startswith(MAGIC):
        raise CheckpointError("not an agentd checkpoint")
    digest, body = data[len(MAGIC):len(MAGIC) + DIGEST], data[len(MAGIC) + DIGEST:]
    if hashlib.sha256(body).digest() != digest:
        raise CheckpointError("checksum mismatch (truncated or altered)")
    try:
        snapshot = msgpack.unpackb(body, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several types on garbage
        raise CheckpointError(f"undecodable body: {type(exc).__name__}") from None
    if not isinstance(snapshot, dict):
        raise CheckpointError("body is not a map")
    return snapshot


def agent_dir(run_dir: str | Path, agent_id: str) -> Path:
    return Path(run_dir) / f"agent-{agent_id}"


def path_for(directory: Path, step: int) -> Path:
    return directory / f"ckpt-{step:012d}.ckpt"


def write(directory: Path, step: int, snapshot: dict) -> Path:
    """Write atomically; afterwards keep only the newest KEEP checkpoints."""
    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    final = path_for(directory, step)
    tmp = final.with_suffix(".tmp")
    with open(tmp, "wb") as fh:
        fh.write(encode(snapshot))
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, final)
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    for old in sorted(directory.glob("ckpt-*.ckpt"))[:-KEEP]:
        old.unlink(missing_ok=True)
    return final


def latest(directory: Path) -> tuple[dict | None, list[str]]:
    """The newest checkpoint that passes its checksum, and a line per one refused."""
    refused: list[str] = []
    for path in sorted(directory.glob("ckpt-*.ckpt"), reverse=True):
        try:
            return decode(path.read_bytes()), refused
        except (OSError, CheckpointError) as exc:
            refused.append(f"{path}: {exc}")
    return None, refused
