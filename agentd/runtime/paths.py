"""The files a command reads and writes, checked before anything starts.

An input must be a regular file (a FIFO would block the reader, a device or a directory is
no input). An output must not be one of the command's inputs, nor another of its outputs
(paths resolved, symlinks followed, so a link to the topology is the topology); it must be
new unless replacing is allowed (then a regular file), and its directory writable. A
problem is an `InputError`: one line naming the path, the flag and the reason (exit 2).
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Mapping
from pathlib import Path

from agentd.runtime.errors import InputError


class OutputError(InputError):
    """An output that could not be written once the command had run (a full disk, an I/O
    error): one line naming the path and the reason, exit 2."""


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two paths name one file: resolved (symlinks followed), or, for files that
    exist, the same inode (a hard link)."""
    if Path(a).resolve() == Path(b).resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def regular_input(path: str | os.PathLike, flag: str) -> None:
    """An input file: present and a regular file (stat follows symlinks; nothing is
    opened, so a FIFO is never read)."""
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise InputError(f"{path}: {flag}: no such file") from None
    except OSError as exc:
        raise InputError(f"{path}: {flag}: cannot be read ({exc.strerror})") from None
    if not stat.S_ISREG(info.st_mode):
        raise InputError(f"{path}: {flag}: not a regular file")
    if not os.access(path, os.R_OK):
        raise InputError(f"{path}: {flag}: not readable")


def check_outputs(inputs: Mapping[str, str | os.PathLike | None],
                  outputs: Mapping[str, str | os.PathLike | None], *,
                  replace: bool = False) -> None:
    """Every output (flag -> path, None: not asked for) against every input and every other
    output, then on its own (`writable_file`)."""
    given = [(f, p) for f, p in outputs.items() if p is not None]
    for k, (flag, path) in enumerate(given):
        not_an_input(path, flag, inputs)
        for other_flag, other in given[:k]:
            if same_file(path, other):
                raise InputError(f"{path}: {flag}: the same file as {other_flag}")
    for flag, path in given:
        writable_file(path, flag, replace=replace)


def not_an_input(path: str | os.PathLike, flag: str,
                 inputs: Mapping[str, str | os.PathLike | None]) -> None:
    for in_flag, in_path in inputs.items():
        if in_path is not None and same_file(path, in_path):
            raise InputError(f"{path}: {flag}: is an input of this command ({in_flag})")


def writable_file(path: str | os.PathLike, flag: str, *, replace: bool = False) -> None:
    """An output file: its directory exists and takes new files; the file is new, or a
    writable regular file that `replace` allows to be replaced."""
    target = Path(path).resolve()
    parent = target.parent
    if not parent.is_dir():
        raise InputError(f"{path}: {flag}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{path}: {flag}: directory {parent} is not writable")
    _creates_files(path, flag, parent)
    if not os.path.lexists(target):
        return
    info = os.stat(target) if target.exists() else None
    if info is None or not stat.S_ISREG(info.st_mode):
        raise InputError(f"{path}: {flag}: exists and is not a regular file")
    if not replace:
        raise InputError(f"{path}: {flag}: exists (use --force to replace it)")
    if not os.access(target, os.W_OK):
        raise InputError(f"{path}: {flag}: not writable")


def output_directory(path: str | os.PathLike, flag: str,
                     inputs: Mapping[str, str | os.PathLike | None]) -> None:
    """A directory to write files into: an existing directory, or one that can be made
    under the nearest existing one; never an existing file or an input."""
    target = Path(path)
    not_an_input(target, flag, inputs)
    if target.exists() and not target.is_dir():
        raise InputError(f"{path}: {flag}: exists and is not a directory")
    existing = next((p for p in (target, *target.resolve().parents) if p.exists()), None)
    if existing is None or not existing.is_dir():
        raise InputError(f"{path}: {flag}: cannot be created")
    _creates_files(path, flag, existing)


def _creates_files(path: str | os.PathLike, flag: str, directory: Path) -> None:
    """A file can be made in `directory` (tried: root passes os.access everywhere, /proc
    and read-only mounts included)."""
    try:
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as exc:
        raise InputError(f"{path}: {flag}: cannot create files in {directory} "
                         f"({exc.strerror})") from None


def write_text(path: str | os.PathLike, text: str, flag: str) -> None:
    """Write an output file whole, or raise OutputError naming it (a full disk, an I/O
    error); what was written of it is removed, so a failed write leaves no half file."""
    try:
        with open(path, "w") as fh:
            fh.write(text)
    except OSError as exc:
        with contextlib.suppress(OSError):
            if os.path.isfile(path):
                os.unlink(path)
        raise OutputError(f"{path}: {flag}: cannot write ({exc.strerror or exc})") from None

