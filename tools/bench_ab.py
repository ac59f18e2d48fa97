"""Time two exported models against each other in one process (A/B), interleaved, one thread.

    python tools/bench_ab.py A.ts B.ts [--batch 1] [--blocks 15] [--calls 50]

Both TorchScript files are loaded into the same process and called on the same
rendered frame, in alternating blocks (A B, B A, ...), so a machine whose speed
drifts (other jobs, frequency scaling) slows both alike; the medians of the blocks
and their ratio are printed, last as one JSON line. Use it to compare two exports
of one model (before and after a change of the runtime) or two models.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import torch

from cascade_torch.runtime.export import read_metadata, sample_frames


def time_blocks(models: list, x: torch.Tensor, blocks: int, calls: int) -> list:
    """Seconds per call of each model, one list per model, measured in alternating blocks."""
    out: list = [[] for _ in models]
    order = list(range(len(models)))
    with torch.no_grad():
        for m in models:  # the first calls of a TorchScript module optimise its graph
            for _ in range(20):
                m(x)
        for b in range(blocks):
            for k in (order if b % 2 == 0 else order[::-1]):
                t0 = time.perf_counter()
                for _ in range(calls):
                    models[k](x)
                out[k].append((time.perf_counter() - t0) / calls)
    return out


def main(argv: list | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", help="exported model A (.ts)")
    ap.add_argument("b", help="exported model B (.ts), the baseline")
    ap.add_argument("--batch", type=int, default=1, help="frames per call")
    ap.add_argument("--blocks", type=int, default=15, help="timed blocks per model")
    ap.add_argument("--calls", type=int, default=0, help="calls per block (default: 50 at batch 1, else 3)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    a = ap.parse_args(argv)
    if a.batch < 1 or a.blocks < 1 or a.calls < 0 or a.threads < 1:
        ap.error("--batch, --blocks, --threads must be >= 1 and --calls >= 0")
    torch.set_num_threads(a.threads)
    models = [torch.jit.load(a.a), torch.jit.load(a.b)]
    frame = sample_frames(read_metadata(a.a)["camera"], 1)
    x = frame.expand(a.batch, -1, -1).contiguous()
    calls = a.calls or (50 if a.batch == 1 else 3)
    ta, tb = time_blocks(models, x, a.blocks, calls)
    ma, mb = statistics.median(ta), statistics.median(tb)
    print(f"batch {a.batch}: A {ma * 1e3:.3f} ms per call (range {min(ta) * 1e3:.3f}-{max(ta) * 1e3:.3f}), "
          f"B {mb * 1e3:.3f} ms (range {min(tb) * 1e3:.3f}-{max(tb) * 1e3:.3f}), A/B time {ma / mb:.3f}")
    print(json.dumps({"batch": a.batch, "a_ms": ma * 1e3, "b_ms": mb * 1e3, "a_over_b": ma / mb,
                      "a_fps": a.batch / ma, "b_fps": a.batch / mb}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
