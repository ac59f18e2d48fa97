"""Atomic file writes: nothing already written is lost when a process dies mid-write.

Every writer of the package goes through `atomic_write`: the data goes to a
hidden temporary name in the destination folder (`.NAME.PID.tmp`), is flushed to
disk, and only then replaces the target with `os.replace` (atomic on POSIX), so a
SIGKILL at any moment never leaves a truncated file under the real name.
"""
import hashlib
import os
from pathlib import Path
from typing import Any, Callable, Union

PathLike = Union[str, "os.PathLike[str]"]
TMP_SUFFIX = ".tmp"


def temporary_name(path: PathLike) -> Path:
    """The hidden name `path` is written under before the rename: `.NAME.PID.tmp`."""
    p = Path(path)
    return p.with_name(f".{p.name}.{os.getpid()}{TMP_SUFFIX}")


def atomic_write(path: PathLike, write: Callable[[str], None]) -> None:
    """Call `write(tmp_path)`, flush the file to disk, and move it onto `path` atomically.

    Args:
        path: the destination; its folder is created when missing.
        write: writes the whole file to the path it is given.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    try:
        write(str(tmp))
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    """Write `data` to `path` so that readers see either the old file or the whole new one."""
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


def atomic_torch_save(obj: Any, path: PathLike) -> None:
    """`torch.save(obj, path)` through `atomic_write`."""
    import torch

    atomic_write(path, lambda tmp: torch.save(obj, tmp))


def file_sha256(path: PathLike) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
