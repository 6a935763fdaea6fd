"""One atomic-write routine: write to a temporary name in the target's folder, flush and fsync it,
rename it over the target, fsync the folder. A crash at any point leaves either the old file or the
new one, never a torn one (checkpoints, demos, metrics trimming and run records all use it)."""

from __future__ import annotations

import os
import pathlib
from typing import Callable


def temp_path(path: str | os.PathLike) -> pathlib.Path:
    """The temporary name `commit` expects: hidden, in the same folder (a rename never crosses disks)."""
    path = pathlib.Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def commit(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
    """fsync the finished temporary file, rename it to `path`, fsync the folder."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    dir_fd = os.open(pathlib.Path(path).parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def atomic_write_bytes(path: str | os.PathLike, write: Callable) -> None:
    """`write(fh)` into a binary file handle, then `commit` it to `path`."""
    tmp = temp_path(path)
    if os.path.lexists(tmp):  # a killed writer's leftover, maybe a hard link to a finished file: never write through it
        os.remove(tmp)
    try:
        with open(tmp, "wb") as fh:
            write(fh)
        commit(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, lambda fh: fh.write(text.encode()))
