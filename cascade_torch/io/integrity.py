"""Content checksums: a damaged model, checkpoint, exported file or dataset is never used silently.

Every file format of the package carries a SHA-256 of its content, computed when it
is written and compared when it is read:

- model files (`CascadedPoseRegressor.save`, safetensors): `tensors_sha256` of the
  tensors plus the canonical JSON header, stored in the header;
- trainer checkpoints (`last.ckpt`, `torch.save`): `state_sha256` of the whole
  checkpoint dict, stored under its `"sha256"` key;
- exported TorchScript files: `archive_sha256` of the archive's records (code,
  constants, tensor data, metadata), stored in the `integrity.json` extra file;
- datasets: `file_sha256` (whole) or `sampled_sha256` (cheap) of each data file, in
  the manifest.

The digests depend on the content only (names, dtypes, shapes, bytes; never on
paths, times or dict order), so the same config and seed still give the same bytes.
"""

import hashlib
import math
import os
import zipfile
import zlib
from typing import Any, Iterable, Mapping, Optional, Tuple

import torch

from .atomic import PathLike

__all__ = ["IntegrityError", "archive_sha256", "sampled_sha256", "state_sha256", "tensors_sha256"]

#: Extra file of an exported TorchScript archive that holds `archive_sha256` of the rest.
INTEGRITY_RECORD = "integrity.json"
#: Bytes read from each sampled block of a data file for the cheap check.
SAMPLE_BLOCK = 1 << 16
#: Number of blocks read (spread evenly over the file, first and last included).
SAMPLE_BLOCKS = 16


class IntegrityError(ValueError):
    """A file's content does not match the checksum written with it: the file is damaged."""


def _tensor_bytes(t: torch.Tensor) -> bytes:
    # The raw bytes of the values in row-major order, whatever the dtype (bf16, bool, ...).
    t = t.detach().to("cpu").contiguous().reshape(-1)
    return t.view(torch.uint8).numpy().tobytes() if t.numel() else b""


def _update_tensor(h: "hashlib._Hash", name: str, t: torch.Tensor) -> None:
    h.update(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
    h.update(_tensor_bytes(t))


def tensors_sha256(tensors: Mapping[str, torch.Tensor], header: Optional[str] = None) -> str:
    """Hex SHA-256 of named tensors (sorted by name), optionally with a header text first.

    Args:
        tensors: name -> tensor; the name, dtype, shape and value bytes of each are hashed.
        header: a canonical text (e.g. sorted-key JSON) that the digest also covers.
    """
    h = hashlib.sha256()
    if header is not None:
        h.update(b"header\0" + header.encode() + b"\0")
    for name in sorted(tensors):
        _update_tensor(h, name, tensors[name])
    return h.hexdigest()


def _update_state(h: "hashlib._Hash", obj: Any, path: str) -> None:
    # A type tag before every value, so that e.g. "1" and 1 or [] and {} never collide.
    if isinstance(obj, torch.Tensor):
        h.update(b"T")
        _update_tensor(h, path, obj)
    elif isinstance(obj, Mapping):
        h.update(f"D{len(obj)}\0".encode())
        for k in sorted(obj, key=lambda k: (type(k).__name__, str(k))):
            h.update(f"K{type(k).__name__}:{k}\0".encode())
            _update_state(h, obj[k], f"{path}.{k}")
    elif isinstance(obj, (list, tuple)):  # a tuple may come back as a list: hash both alike
        h.update(f"L{len(obj)}\0".encode())
        for i, v in enumerate(obj):
            _update_state(h, v, f"{path}[{i}]")
    elif isinstance(obj, bool) or obj is None:
        h.update(f"B{obj!r}\0".encode())
    elif isinstance(obj, int):
        h.update(f"I{obj}\0".encode())
    elif isinstance(obj, float):
        h.update(f"F{obj.hex() if math.isfinite(obj) else repr(obj)}\0".encode())
    elif isinstance(obj, (str, bytes)):
        b = obj.encode() if isinstance(obj, str) else obj
        h.update(f"S{type(obj).__name__}{len(b)}\0".encode() + b)
    else:  # anything else (torch.Size, dtype, numpy scalars) by its text, which round-trips
        h.update(f"O{type(obj).__name__}:{obj!r}\0".encode())


def state_sha256(state: Mapping[str, Any], exclude: Iterable[str] = ("sha256",)) -> str:
    """Hex SHA-256 of a nested checkpoint dict (dicts, lists, tensors, plain scalars).

    Args:
        state: the dict written by `torch.save`.
        exclude: top-level keys left out (the key that holds the digest itself).
    """
    skip = set(exclude)
    h = hashlib.sha256()
    _update_state(h, {k: v for k, v in state.items() if k not in skip}, "")
    return h.hexdigest()


def _archive_records(z: zipfile.ZipFile) -> Iterable[Tuple[str, bytes]]:
    for info in sorted(z.infolist(), key=lambda i: i.filename):
        # drop the archive's own top folder: it follows the file name, not the content
        name = info.filename.split("/", 1)[-1]
        data = z.read(info)  # zipfile checks each record's CRC-32 here, the skipped ones too
        # the digest's own record cannot cover itself; the serialization id is random per save
        if name == "extra/" + INTEGRITY_RECORD or name.endswith("serialization_id"):
            continue
        yield name, data


def archive_sha256(source: Any) -> str:
    """Hex SHA-256 of a TorchScript archive's records (code, constants, tensors, metadata) but its digest.

    Args:
        source: a path or a binary file object of the archive (`torch.jit.save` output).

    Raises:
        IntegrityError: the archive cannot be read (truncated, bytes changed: bad CRC).
    """
    h = hashlib.sha256()
    try:
        with zipfile.ZipFile(source) as z:
            for name, data in _archive_records(z):
                h.update(f"{name}\0{len(data)}\0".encode())
                h.update(data)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, ValueError, zlib.error, KeyError,
            NotImplementedError, RuntimeError) as e:  # what zipfile raises on changed headers or data
        raise IntegrityError(f"the archive is damaged or truncated ({e})") from None
    return h.hexdigest()


def sampled_sha256(path: PathLike, blocks: int = SAMPLE_BLOCKS, block: int = SAMPLE_BLOCK) -> str:
    """Hex SHA-256 of the file size and `blocks` evenly spread blocks of `block` bytes.

    Cheap enough to run on every open of a multi-GB file (1 MiB read by default); it
    catches truncation always and damage inside a sampled block.
    """
    size = os.path.getsize(path)
    h = hashlib.sha256(f"size={size}\0".encode())
    with open(path, "rb") as f:
        if size <= blocks * block:
            h.update(f.read())
        else:
            step = (size - block) / (blocks - 1)
            for i in range(blocks):
                f.seek(int(round(i * step)))
                h.update(f.read(block))
    return h.hexdigest()
