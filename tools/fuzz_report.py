"""Corpus figures of the reliability issue: damaged inputs are refused with typed errors, never used.

    python tools/fuzz_report.py [--mocap 260] [--damaged 100] [--seed 0] [--keep DIR] [--run RUN_DIR]

Builds, in a temporary folder (or `--keep DIR`):

1. a corrupted mocap corpus (>= 100 files: every mutation of
   `cascade_torch.testing.fuzz` over excerpts of the real clips in the shared data,
   synthetic files when it is absent), reads each with `mocap.load` and counts typed
   errors, correct parses, untyped exceptions (tracebacks) and NaN motions; then runs
   `mocap.convert` (on_error=skip) on the corrupted BVH/AMC files and checks that every
   written pose is finite and the summary line is strict JSON;
2. damaged model files, trainer checkpoints, exported TorchScript files and datasets
   (bytes flipped inside the data, anywhere, truncated), and counts how many the
   package refuses; a variant that loads with content identical to the original (a
   flip in zip alignment padding) is "harmless", not damage;
3. the command lines (`export`, `infer`, `bench`) on damaged model files: exit
   status 2 with one line, no traceback.

Prints one line per figure and a last JSON line with all of them.
"""

import argparse
import contextlib
import io
import json
import random
import shutil
import struct
import sys
import tempfile
import traceback
from pathlib import Path
from typing import Any, Callable, Dict, List

import numpy as np
import torch


def mocap_corpus(folder: Path, n: int, seed: int) -> Dict[str, Any]:
    """Counts of verdicts over `n` corrupted mocap files, and the convert check."""
    from cascade_torch import mocap
    from cascade_torch.mocap.convert import convert
    from cascade_torch.testing.fuzz import MUTATIONS, finite_json, mocap_seeds, mocap_verdict, mutate

    seeds = mocap_seeds(mocap.default_data_dir())
    rng = random.Random(seed)
    names = sorted(MUTATIONS)
    counts: Dict[str, int] = {}
    failures: List[str] = []
    conv_in = folder / "convert_in"
    conv_in.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        s = seeds[k % len(seeds)]
        name, data = mutate(s["data"], rng, names[(k // len(seeds)) % len(names)])
        tag = f"c{k:04d}_{name}"
        v, detail = mocap_verdict(s, data, folder / "mocap", tag, retarget=s["kind"] != "asf")
        counts[v] = counts.get(v, 0) + 1
        if v not in ("typed", "parsed"):
            failures.append(f"{s['name']} {name}: {v}: {detail[:160]}")
        if s["kind"] == "bvh":
            (conv_in / f"{tag}.bvh").write_bytes(data)
        elif s["kind"] == "amc":
            sub = conv_in / tag
            sub.mkdir(exist_ok=True)
            (sub / f"{tag}.amc").write_bytes(data)
            (sub / f"{tag}.asf").write_bytes(s["asf"])  # type: ignore[arg-type]
    out = folder / "convert_out"
    buf = io.StringIO()
    with contextlib.redirect_stderr(buf):
        summary = convert([str(conv_in)], str(out), jobs=1, on_error="skip")
    line = json.dumps(summary, allow_nan=False)
    nan_files = [p.name for p in out.rglob("*.npz") if not np.isfinite(np.load(p)["q"]).all()]
    return {"files": n, "typed_errors": counts.get("typed", 0), "correct_parses": counts.get("parsed", 0),
            "tracebacks": counts.get("untyped", 0), "nan_motions": counts.get("nan", 0),
            "typed_without_file_name": counts.get("unnamed", 0), "failures": failures[:10],
            "convert_clips_in": summary["clips"] + summary["failed"], "convert_written": summary["clips"],
            "convert_refused": summary["failed"], "nan_poses_written": len(nan_files),
            "convert_summary_strict_json": finite_json(line)}


def _damage_loop(good: bytes, folder: Path, suffix: str, n: int, rng: random.Random, regions: List[tuple],
                 load: Callable[[Path], Any], same: Callable[[Any], bool], refused: tuple) -> Dict[str, int]:
    """Flip bytes inside `regions` (n/2), anywhere (n/4), truncate (n/4); count detections."""
    from cascade_torch.testing.fuzz import flip_bytes

    folder.mkdir(parents=True, exist_ok=True)
    res = {"variants": 0, "detected": 0, "harmless": 0, "undetected": 0}
    for k in range(n):
        if k < n // 2:
            start, end = rng.choice(regions)
            bad = flip_bytes(good, rng, start=start, end=end, n=rng.choice([1, 8, 64]))
        elif k < 3 * n // 4:
            bad = flip_bytes(good, rng, n=rng.choice([1, 8, 64]))
        else:
            bad = good[: rng.randrange(0, len(good))]
        if bad == good:
            continue
        p = folder / f"v{k:03d}{suffix}"
        p.write_bytes(bad)
        res["variants"] += 1
        try:
            got = load(p)
        except refused:
            res["detected"] += 1
            continue
        res["harmless" if same(got) else "undetected"] += 1
    return res


def damaged_files(folder: Path, n: int, seed: int, run: Path = None) -> Dict[str, Any]:
    """Detection figures for model files, checkpoints, exported files and datasets.

    Args:
        run: a training run folder; its `model.safetensors` and `checkpoints/last.ckpt`
            are damaged instead of a synthetic model and checkpoint.
    """
    from cascade_torch.data.dataset import DatasetError, DatasetWriter, DepthDataset
    from cascade_torch.io.checkpoint import CHECKPOINT_FORMAT, CheckpointError, load_checkpoint, save_checkpoint
    from cascade_torch.io.integrity import state_sha256
    from cascade_torch.model.cascade import CascadedPoseRegressor
    from cascade_torch.runtime.export import ExportError, export, verify_archive
    from cascade_torch.testing.fuzz import zip_record_spans
    from cascade_torch.testing.synthetic import synthetic_model

    rng = random.Random(seed)
    out: Dict[str, Any] = {}
    folder.mkdir(parents=True, exist_ok=True)
    mpath = folder / "model.safetensors"
    if run is not None:
        shutil.copy(run / "model.safetensors", mpath)
        model = CascadedPoseRegressor.load(mpath)
    else:
        model = synthetic_model(root_stages=1, torso_stages=2, limb_stages=1, n_trees=2, max_depth=5, n_features=16,
                                n_samples=300)
        model.save(mpath)
    ref = model.tensors()
    good = mpath.read_bytes()
    start = 8 + struct.unpack("<Q", good[:8])[0]
    same_model = lambda m: all(torch.equal(a, m.tensors()[k]) for k, a in ref.items())  # noqa: E731
    out["model_file"] = _damage_loop(good, folder / "m", ".safetensors", n, rng, [(start, len(good))],
                                     CascadedPoseRegressor.load, same_model, (CheckpointError,))

    cpath = folder / "last.ckpt"
    if run is not None:
        shutil.copy(run / "checkpoints" / "last.ckpt", cpath)
    else:
        save_checkpoint({"format": CHECKPOINT_FORMAT, "stages_done": 1, "module": {"tensors": ref},
                         "trainer": {"history": [{"loss": 0.25}], "fit_time_s": 2.0}, "config": "seed: 0\n"}, cpath)
    good = cpath.read_bytes()
    regions = [(a, b) for name, a, b in zip_record_spans(good) if "/data/" in name and b > a]
    ref_digest = state_sha256(load_checkpoint(cpath))
    same_ckpt = lambda c: state_sha256(c) == ref_digest  # noqa: E731
    out["trainer_checkpoint"] = _damage_loop(good, folder / "c", ".ckpt", n, rng, regions, load_checkpoint,
                                             same_ckpt, (CheckpointError,))

    ts = folder / "model.ts"
    export(mpath, ts, check=False, log=lambda s: None)
    good = ts.read_bytes()
    regions = [(a, b) for name, a, b in zip_record_spans(good) if not name.endswith("integrity.json") and b > a]

    def load_ts(p: Path) -> Any:
        verify_archive(p)
        return torch.jit.load(str(p))

    ref_ts = torch.jit.load(str(ts))
    frame = torch.full((1, model.height, model.width), 100.0)
    frame[:, 150:300, 230:280] = 2.5
    with torch.no_grad():
        ref_out = ref_ts(frame)
    same_ts = lambda m: all(torch.equal(a, b) for a, b in zip(ref_out, m(frame)))  # noqa: E731
    out["exported_file"] = _damage_loop(good, folder / "t", ".ts", n, rng, regions, load_ts, same_ts,
                                        (ExportError, RuntimeError))

    H, W = 24, 32
    cam = {"width": W, "height": H, "fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5, "near": 0.5, "far": 4.5}
    dpath = folder / "dataset"
    g = torch.Generator().manual_seed(seed)
    with DatasetWriter(dpath, cam) as w:
        for i in range(4):
            B = 16
            d = torch.full((B, H, W), 100.0)
            d[:, 4:20, 8:24] = 1.0 + 3.0 * torch.rand(B, 16, 16, generator=g)
            w.add(d, (d < 100).to(torch.uint8) * 2, torch.randn(B, 38, generator=g), torch.rand(B, 24, generator=g),
                  torch.randn(B, 24, 3, generator=g), torch.arange(B, dtype=torch.int32) % 4,
                  torch.arange(B, dtype=torch.int32) + i * B, torch.zeros(B, dtype=torch.int32))
        w.finish(["a", "b", "c", "d"], (0.5, 0.25, 0.25), seed=0, manifest_extra={"created": "x"})
    res = {"variants": 0, "detected": 0, "harmless": 0, "undetected": 0}
    files = sorted(p.name for p in dpath.iterdir() if p.name != "manifest.json")
    for k in range(n):
        ds = folder / f"d{k:03d}"
        shutil.copytree(dpath, ds)
        f = ds / files[k % len(files)]
        b = f.read_bytes()
        from cascade_torch.testing.fuzz import flip_bytes

        bad = b[: rng.randrange(0, max(len(b), 1))] if k % 4 == 3 else flip_bytes(b, rng, n=rng.choice([1, 8, 64]))
        if bad == b:
            shutil.rmtree(ds)
            continue
        f.write_bytes(bad)
        res["variants"] += 1
        try:
            DepthDataset(ds, "all", verify="quick")
        except (DatasetError, ValueError, OSError):
            res["detected"] += 1
        else:
            res["undetected"] += 1
        shutil.rmtree(ds)
    out["dataset"] = res
    return out


def cli_runs(folder: Path, n: int, seed: int) -> Dict[str, Any]:
    """Exit codes and tracebacks of export / infer / bench on damaged model files."""
    from cascade_torch.cli import bench, export, infer

    files = sorted((folder / "m").glob("*.safetensors"))[:n] + sorted((folder / "t").glob("*.ts"))[: n // 2] + \
        sorted((folder / "c").glob("*.ckpt"))[: n // 2]
    frames = folder / "frames"
    frames.mkdir(exist_ok=True)
    np.save(frames / "f.npy", np.full((424, 512), 100.0, np.float32))
    res = {"runs": 0, "exit_2_one_line": 0, "exit_0": 0, "tracebacks": 0, "other": 0}
    examples: List[str] = []
    for p in files:
        cmds = [("export", export.main, [f"checkpoint={p}", f"out={folder / 'o.ts'}", "check=false"]),
                ("infer", infer.main, [f"model={p}", f"input={frames}", f"out={folder / 'inf'}", "progress=false"])]
        if p.suffix == ".ts":
            cmds.append(("bench", bench.main, [f"model={p}", "seconds=0.05", "frames=1", "batch_size=1"]))
        for name, fn, args in cmds:
            res["runs"] += 1
            err, outb = io.StringIO(), io.StringIO()
            try:
                with contextlib.redirect_stderr(err), contextlib.redirect_stdout(outb):
                    rc = fn(args)
            except BaseException:  # noqa: BLE001 - an escaping exception is a traceback for the user
                res["tracebacks"] += 1
                examples.append(f"{name} {p.name}: {traceback.format_exc().splitlines()[-1]}")
                continue
            lines = [line for line in err.getvalue().splitlines() if line.startswith("error:")]
            if rc == 2 and len(lines) == 1:
                res["exit_2_one_line"] += 1
            elif rc == 0:
                res["exit_0"] += 1  # a harmless variant (content unchanged)
            else:
                res["other"] += 1
                examples.append(f"{name} {p.name}: rc={rc} {err.getvalue()[-200:]!r}")
    res["examples"] = examples[:5]
    return res


def main(argv: List[str] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mocap", type=int, default=260, help="corrupted mocap files (>= 100)")
    ap.add_argument("--damaged", type=int, default=100, help="damaged variants per file kind")
    ap.add_argument("--cli", type=int, default=12, help="damaged model files run through each command line")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, help="folder to keep the corpus in")
    ap.add_argument("--run", type=Path, default=None,
                    help="a training run folder whose model.safetensors and checkpoints/last.ckpt are damaged "
                         "(default: a small synthetic model and checkpoint)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    root = a.keep or Path(tempfile.mkdtemp(prefix="cascade_fuzz_"))
    root.mkdir(parents=True, exist_ok=True)
    m = mocap_corpus(root / "mocap_corpus", a.mocap, a.seed)
    print(f"mocap corpus: {m['files']} corrupted files: {m['typed_errors']} typed errors, {m['correct_parses']} "
          f"correct parses, {m['tracebacks']} tracebacks, {m['nan_motions']} NaN motions, "
          f"{m['typed_without_file_name']} errors without the file name")
    print(f"mocap.convert on them (on_error=skip): {m['convert_written']} written, {m['convert_refused']} refused, "
          f"{m['nan_poses_written']} files with NaN poses, strict JSON summary: {m['convert_summary_strict_json']}")
    d = damaged_files(root / "damaged", a.damaged, a.seed, a.run)
    for kind, r in d.items():
        damaged = r["detected"] + r["undetected"]
        print(f"{kind}: {r['variants']} damaged variants: {r['detected']} refused, {r['undetected']} used silently, "
              f"{r['harmless']} harmless (content unchanged); detected {100.0 * r['detected'] / max(damaged, 1):.1f} %")
    c = cli_runs(root / "damaged", a.cli, a.seed)
    print(f"command lines on damaged files: {c['runs']} runs: {c['exit_2_one_line']} exit 2 with one line, "
          f"{c['exit_0']} exit 0 (harmless variants), {c['tracebacks']} tracebacks, {c['other']} other")
    print(json.dumps({"mocap": m, "damaged": d, "cli": c, "folder": str(root)}))
    ok = (m["tracebacks"] == 0 and m["nan_motions"] == 0 and m["nan_poses_written"] == 0 and m["files"] >= 100
          and m["convert_summary_strict_json"] and all(r["undetected"] == 0 for r in d.values())
          and c["tracebacks"] == 0 and c["other"] == 0)
    if a.keep is None:
        shutil.rmtree(root, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
