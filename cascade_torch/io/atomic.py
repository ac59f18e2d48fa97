"""Atomic file writes: nothing already written is lost when a process dies mid-write.

Every writer of the package goes through `atomic_write`: the data goes to a
hidden temporary name in the destination folder (`.NAME.PID.tmp`), is flushed to
disk, and only then replaces the target with `os.replace` (atomic on POSIX), so a
SIGKILL at any moment never leaves a truncated file under the real name.
"""
import hashlib
import logging
import os
import re
import shutil
from pathlib import Path
from typing import Any, Callable, Dict, List, Tuple, Union

PathLike = Union[str, "os.PathLike[str]"]
TMP_SUFFIX = ".tmp"
log = logging.getLogger("cascade_torch.io")
# `.NAME.PID.tmp` (temporary_name) and `NAME.partial-PID` (a dataset being built)
_TMP_RE = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.tmp(\.[^.]+)?$")
_PARTIAL_RE = re.compile(r"^(?P<name>.+)\.partial-(?P<pid>\d+)$")


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists on this machine (conservative: True when unsure)."""
    if pid <= 0:
        return False
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):  # exists, owned by someone else (or cannot tell)
        return True
    return True


def clean_stale(folder: PathLike, name: Union[str, None] = None) -> List[Path]:
    """Delete the temporary files and partial dataset folders of dead processes in `folder`.

    A SIGKILL between the write and the rename of `atomic_write` (or during a dataset
    build) leaves `.NAME.PID.tmp` (or `NAME.partial-PID`); the PID in the name says
    whose it was, so only leftovers of processes that no longer run are removed, never
    the file another live process is writing right now.

    Args:
        folder: where to look (not recursive); a missing folder is fine.
        name: only leftovers of this target name (None: all).

    Returns:
        the removed paths.
    """
    removed: List[Path] = []
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return removed
    for e in entries:
        m = _TMP_RE.match(e.name) or _PARTIAL_RE.match(e.name)
        if m is None or (name is not None and m.group("name") != name) or pid_alive(int(m.group("pid"))):
            continue
        try:
            if e.is_dir() and not e.is_symlink():
                shutil.rmtree(e)
            else:
                e.unlink()
        except OSError:  # removed meanwhile by another cleaner, or not ours to remove
            continue
        removed.append(e)
        log.info("removed %s, left by process %s that no longer runs", e, m.group("pid"))
    return removed


# folder -> {target name: [(leftover, pid)]}: each folder is listed once per process, so a writer
# of many files into one folder (infer's overlays, one per frame) does not list it per file.
_LEFTOVERS: Dict[str, Dict[str, List[Tuple[Path, int]]]] = {}


def _remove_dead_leftovers(folder: Path, name: str) -> None:
    """Remove the `.NAME.PID.tmp` files that dead processes left for target `name` in `folder`."""
    key = os.path.abspath(folder)
    index = _LEFTOVERS.get(key)
    if index is None:
        index = {}
        try:
            entries = list(Path(folder).iterdir())
        except OSError:
            entries = []
        for e in entries:
            m = _TMP_RE.match(e.name)
            if m is not None:
                index.setdefault(m.group("name"), []).append((e, int(m.group("pid"))))
        _LEFTOVERS[key] = index
    for e, pid in index.pop(name, []):
        if pid_alive(pid):
            continue
        try:
            e.unlink()
            log.info("removed %s, left by process %s that no longer runs", e, pid)
        except OSError:  # removed meanwhile by another cleaner, or not ours to remove
            pass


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
    _remove_dead_leftovers(path.parent, path.name)  # of an earlier writer of this file that was killed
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
