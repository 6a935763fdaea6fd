"""One atomic-write routine: write to a temporary name in the target's folder, flush and fsync it,
rename it over the target, fsync the folder. A crash at any point leaves either the old file or the
new one, never a torn one (checkpoints, demos, metrics trimming and run records all use it)."""

from __future__ import annotations

import os
import pathlib
import shutil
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


def _fresh_temp(path: str | os.PathLike) -> pathlib.Path:
    """`temp_path(path)` with a killed writer's leftover removed: it may be a hard link to a finished
    file (`atomic_link_or_copy` killed before its rename, its pid now reused), and writing into it
    would write through the link."""
    tmp = temp_path(path)
    if os.path.lexists(tmp):
        os.remove(tmp)
    return tmp


def atomic_write_bytes(path: str | os.PathLike, write: Callable) -> None:
    """`write(fh)` into a binary file handle, then `commit` it to `path`."""
    tmp = _fresh_temp(path)
    try:
        with open(tmp, "wb") as fh:
            write(fh)
        commit(tmp, path)
    finally:
        if os.path.lexists(tmp):
            os.remove(tmp)


def atomic_link_or_copy(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """`dst` becomes the finished file `src`, atomically: a hard link where the file system has them
    (no second copy on disk; safe because files written here are never modified in place, and deleting
    `src` later leaves `dst` whole), else a byte copy."""
    tmp = _fresh_temp(dst)
    try:
        try:
            os.link(src, tmp)
        except OSError:  # no hard links here (some network / FAT file systems)
            shutil.copyfile(src, tmp)
        commit(tmp, dst)
    finally:
        if os.path.lexists(tmp):
            os.remove(tmp)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, lambda fh: fh.write(text.encode()))
