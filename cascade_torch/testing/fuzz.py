"""Corrupted inputs for the fuzz tests and `tools/fuzz_report.py`: mutations, seeds, verdicts.

Every reader of the package must either read a damaged file correctly or refuse it
with its typed error; never crash with another exception, never hand back NaN. This
module makes the damaged files (from the real mocap in the shared data folder when it
is there, from small synthetic files otherwise) and classifies what a reader did.

Mutations (all deterministic given the `random.Random`):

- `truncate`: cut at a random offset; `empty`: zero bytes;
- `random_bytes`: 64 random bytes written at a random offset; `flip`: bits flipped;
- `huge` / `nan` / `inf`: one number of the file replaced by `1e300`, `nan`, `inf`;
- `drop_token` / `extra_token`: one line loses or gains a value (wrong channel count);
- `drop_line` / `drop_section`: a line or a `:keyword` / `MOTION` section removed;
- `non_utf8`: bytes that are not UTF-8 inserted; `crlf`: CRLF line ends (must parse).
"""

import math
import random
import re
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

__all__ = ["MUTATIONS", "mocap_seeds", "mutate", "mocap_verdict", "flip_bytes", "truncate_bytes"]

_NUMBER = re.compile(rb"(?<![\w.])-?\d+\.?\d*(?:[eE][-+]?\d+)?(?![\w.])")

# A small BVH (root with 6 channels, two joints) and a small ASF/AMC pair, for when the
# shared data is absent; they parse to finite motions.
SYNTH_BVH = b"""HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0 60 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Head
    {
      OFFSET 0 50 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0 20 0
      }
    }
  }
  JOINT Leg
  {
    OFFSET 10 -5 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -90 0
    }
  }
}
MOTION
Frames: 4
Frame Time: 0.0333333
0 100 0 0 0 0 0 0 0 0 0 0 0 0 0
1 100 0 5 0 0 10 0 0 0 5 0 0 0 3
2 100 0 10 0 0 20 0 0 0 10 0 0 0 6
3 100 0 15 0 0 30 0 0 0 15 0 0 0 9
"""

SYNTH_ASF = b"""# a root and two bones
:version 1.10
:name synth
:units
  mass 1.0
  length 1.0
  angle deg
:documentation
  synthetic
:root
  order TX TY TZ RX RY RZ
  axis XYZ
  position 0 0 0
  orientation 0 0 0
:bonedata
  begin
    id 1
    name a
    direction 0 1 0
    length 20
    axis 0 0 0 XYZ
    dof rx ry rz
    limits (-180 180)
           (-180 180)
           (-180 180)
  end
  begin
    id 2
    name b
    direction 0 1 0
    length 15
    axis 0 0 90 XYZ
    dof rx
    limits (-180 180)
  end
:hierarchy
  begin
    root a
    a b
  end
"""

SYNTH_AMC = b"""#!OML:ASF synth.asf
:FULLY-SPECIFIED
:DEGREES
1
root 0 40 0 0 0 0
a 10 0 0
b 5
2
root 1 40 0 0 5 0
a 12 1 0
b 6
3
root 2 40 0 0 10 0
a 14 2 0
b 7
"""


# ----------------------------------------------------------------------------- mutations
def truncate_bytes(data: bytes, rng: random.Random) -> bytes:
    """`data` cut at a random offset (at least one byte is lost)."""
    return data[: rng.randrange(0, max(len(data), 1))]


def flip_bytes(data: bytes, rng: random.Random, start: int = 0, n: int = 64, end: Optional[int] = None) -> bytes:
    """`n` bytes at random offsets in [start, end) XOR-ed with a random non-zero mask."""
    b = bytearray(data)
    end = len(b) if end is None else end
    if end <= start:
        return bytes(b)
    for _ in range(n):
        i = rng.randrange(start, end)
        b[i] ^= rng.randrange(1, 256)
    return bytes(b)


def _lines(data: bytes) -> List[bytes]:
    return data.split(b"\n")


def _replace_number(data: bytes, rng: random.Random, value: bytes, after: float = 0.0) -> bytes:
    """One number token (in the last `1 - after` of the file) replaced by `value`."""
    found = [m for m in _NUMBER.finditer(data) if m.start() >= after * len(data)]
    if not found:
        return data + b" " + value
    m = rng.choice(found)
    return data[: m.start()] + value + data[m.end():]


def _drop_token(data: bytes, rng: random.Random) -> bytes:
    lines = _lines(data)
    cand = [i for i, ln in enumerate(lines) if len(ln.split()) >= 2 and _NUMBER.search(ln)]
    if not cand:
        return data[:-1]
    i = rng.choice(cand[len(cand) // 2:])  # mostly frame lines, where the channel count matters
    toks = lines[i].split()
    del toks[rng.randrange(len(toks))]
    lines[i] = b" ".join(toks)
    return b"\n".join(lines)


def _extra_token(data: bytes, rng: random.Random) -> bytes:
    lines = _lines(data)
    cand = [i for i, ln in enumerate(lines) if _NUMBER.search(ln)]
    if not cand:
        return data + b" 1"
    i = rng.choice(cand[len(cand) // 2:])
    lines[i] = lines[i].rstrip() + b" 0.5"
    return b"\n".join(lines)


def _drop_line(data: bytes, rng: random.Random) -> bytes:
    lines = _lines(data)
    if len(lines) < 2:
        return b""
    del lines[rng.randrange(len(lines))]
    return b"\n".join(lines)


def _drop_section(data: bytes, rng: random.Random) -> bytes:
    lines = _lines(data)
    heads = [i for i, ln in enumerate(lines) if ln.strip().startswith((b":", b"MOTION", b"HIERARCHY", b"Frames:",
                                                                      b"Frame Time", b"begin", b"End Site"))]
    if not heads:
        return _drop_line(data, rng)
    k = rng.randrange(len(heads))
    i = heads[k]
    j = heads[k + 1] if k + 1 < len(heads) else min(len(lines), i + 1)
    return b"\n".join(lines[:i] + lines[j:])


def _non_utf8(data: bytes, rng: random.Random) -> bytes:
    i = rng.randrange(0, max(len(data), 1))
    return data[:i] + bytes([0xFF, 0xFE, 0xC3, 0x28, 0x80]) + data[i:]


MUTATIONS: Dict[str, Callable[[bytes, random.Random], bytes]] = {
    "truncate": truncate_bytes,
    "empty": lambda d, r: b"",
    "random_bytes": lambda d, r: (lambda i: d[:i] + bytes(r.randrange(256) for _ in range(64)) + d[i + 64:])(
        r.randrange(0, max(len(d), 1))),
    "flip": lambda d, r: flip_bytes(d, r, n=8),
    "huge": lambda d, r: _replace_number(d, r, r.choice([b"1e300", b"-1e300", b"9e99"]), after=0.3),
    "nan": lambda d, r: _replace_number(d, r, r.choice([b"nan", b"NaN", b"-nan"]), after=0.3),
    "inf": lambda d, r: _replace_number(d, r, r.choice([b"inf", b"-inf", b"1e999"]), after=0.3),
    "drop_token": _drop_token,
    "extra_token": _extra_token,
    "drop_line": _drop_line,
    "drop_section": _drop_section,
    "non_utf8": _non_utf8,
    "crlf": lambda d, r: d.replace(b"\r\n", b"\n").replace(b"\n", b"\r\n"),
}


def mutate(data: bytes, rng: random.Random, name: Optional[str] = None) -> Tuple[str, bytes]:
    """One mutation of `data`: (its name, the damaged bytes); a random one if `name` is None."""
    name = name if name is not None else rng.choice(sorted(MUTATIONS))
    return name, MUTATIONS[name](data, rng)


# ----------------------------------------------------------------------------- seeds
def _bvh_excerpt(text: bytes, frames: int) -> bytes:
    """The hierarchy and the first `frames` frames of a BVH file (real numbers, small file)."""
    lines = text.replace(b"\r\n", b"\n").split(b"\n")
    i = next(k for k, ln in enumerate(lines) if ln.strip().startswith(b"Frame Time"))
    body = [ln for ln in lines[i + 1:] if ln.strip()][:frames]
    head = [re.sub(rb"Frames:\s*\d+", b"Frames: " + str(len(body)).encode(), ln) for ln in lines[:i + 1]]
    return b"\n".join(head + body) + b"\n"


def _amc_excerpt(text: bytes, frames: int) -> bytes:
    """The header and the first `frames` frames of an AMC file."""
    out, n = [], 0
    for line in text.replace(b"\r\n", b"\n").split(b"\n"):
        toks = line.split()
        if len(toks) == 1 and toks[0].isdigit():
            n += 1
            if n > frames:
                break
        out.append(line)
    return b"\n".join(out) + b"\n"


def mocap_seeds(data_dir: Optional[Path], frames: int = 12) -> List[Dict[str, object]]:
    """Seed files to mutate: small excerpts of real clips when `data_dir` has them, else synthetic.

    Returns:
        dicts with `name`, `kind` ("bvh", "asf" or "amc"), `data` (bytes) and, for AMC,
        `asf` (the skeleton bytes it is read against; damaged separately as kind "asf").
    """
    seeds: List[Dict[str, object]] = []
    if data_dir is not None and Path(data_dir).is_dir():
        root = Path(data_dir)
        bvhs = sorted(root.glob("cmu_bvh/*.bvh"))[:1] + sorted(root.glob("bandai1/**/*.bvh"))[:1]
        for p in bvhs:
            seeds.append({"name": f"real:{p.name}", "kind": "bvh", "data": _bvh_excerpt(p.read_bytes(), frames)})
        asfs = sorted(root.glob("cmu/*/*.asf"))[:1]
        for a in asfs:
            amcs = sorted(a.parent.glob("*.amc"))[:1]
            asf = a.read_bytes()
            seeds.append({"name": f"real:{a.name}", "kind": "asf", "data": asf,
                          "amc": _amc_excerpt(amcs[0].read_bytes(), frames) if amcs else None})
            for m in amcs:
                seeds.append({"name": f"real:{m.name}", "kind": "amc", "data": _amc_excerpt(m.read_bytes(), frames),
                              "asf": asf})
    if not seeds:
        seeds = [{"name": "synthetic.bvh", "kind": "bvh", "data": SYNTH_BVH},
                 {"name": "synthetic.asf", "kind": "asf", "data": SYNTH_ASF, "amc": SYNTH_AMC},
                 {"name": "synthetic.amc", "kind": "amc", "data": SYNTH_AMC, "asf": SYNTH_ASF}]
    return seeds


# ----------------------------------------------------------------------------- verdicts
def _finite_motion(m: object) -> bool:
    return all(np.isfinite(np.asarray(getattr(m, k))).all() for k in ("positions", "rotations", "offsets"))


def mocap_verdict(seed: Dict[str, object], data: bytes, folder: Path, tag: str,
                  retarget: bool = False) -> Tuple[str, str]:
    """Write one damaged seed under `folder` and read it with the package's reader.

    Args:
        seed: from `mocap_seeds`; `data` replaces the seed's own bytes.
        retarget: also retarget to our skeleton and check q (what convert writes).

    Returns:
        (verdict, detail): "parsed" (read, every value finite), "typed" (a
        `MocapParseError` naming the file), "nan" (read but not finite: a failure),
        "untyped" (another exception: a failure) or "unnamed" (typed, but the message
        lacks the file name: a failure).
    """
    from .. import mocap
    from ..mocap.errors import MocapParseError
    from ..mocap.retarget import RetargetError

    folder.mkdir(parents=True, exist_ok=True)
    kind = str(seed["kind"])
    if kind == "bvh":
        path = folder / f"{tag}.bvh"
        path.write_bytes(data)
        args: Tuple[object, ...] = (path,)
    elif kind == "amc":
        path = folder / f"{tag}.amc"
        path.write_bytes(data)
        asf = folder / f"{tag}.asf"
        asf.write_bytes(seed["asf"])  # type: ignore[arg-type]
        args = (path, asf)
    else:  # a damaged skeleton, read with its intact motion
        path = folder / f"{tag}.asf"
        path.write_bytes(data)
        amc = folder / f"{tag}.amc"
        amc.write_bytes(seed.get("amc") or SYNTH_AMC)  # type: ignore[arg-type]
        args = (amc, path)
    try:
        m = mocap.load(*args)  # type: ignore[arg-type]
        if not _finite_motion(m):
            return "nan", f"{path.name}: non-finite motion"
        if retarget:
            res = mocap.retarget(m.resample(30.0))
            if not np.isfinite(res.q).all():
                return "nan", f"{path.name}: non-finite q after retargeting"
    except MocapParseError as e:
        return ("typed", str(e)) if path.name in str(e) or Path(e.path).name in (path.name, Path(args[0]).name) \
            else ("unnamed", str(e))
    except RetargetError as e:  # a clip read correctly that does not fit our skeleton: typed too
        return "typed", str(e)
    except Exception as e:  # noqa: BLE001 - what the fuzz looks for
        return "untyped", f"{type(e).__name__}: {e}"
    return "parsed", path.name


def finite_json(text: str) -> bool:
    """Whether `text` is strict JSON (no bare NaN / Infinity)."""
    import json

    def bad(_: str) -> float:
        raise ValueError("non-finite constant")

    try:
        json.loads(text, parse_constant=bad)
    except ValueError:
        return False
    return True


def summary(verdicts: Sequence[str]) -> Dict[str, int]:
    """Counts per verdict."""
    out: Dict[str, int] = {}
    for v in verdicts:
        out[v] = out.get(v, 0) + 1
    return out


def is_close(a: float, b: float) -> bool:  # small helper for reports
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)


def zip_record_spans(data: bytes) -> List[Tuple[str, int, int]]:
    """(name, first byte, end) of every record's stored data in a zip archive (torch.save, jit.save).

    The offsets come from each record's local header (its extra field, which torch
    uses for alignment padding, may differ in length from the central directory's).
    """
    import io
    import struct
    import zipfile

    out = []
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        for info in z.infolist():
            o = info.header_offset
            n_name, n_extra = struct.unpack("<HH", data[o + 26:o + 30])
            start = o + 30 + n_name + n_extra
            out.append((info.filename, start, start + info.compress_size))
    return out
