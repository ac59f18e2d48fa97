"""Time depth + label rendering at 512 x 424 for random poses 1.5-4 m from the camera.

Usage: python tools/bench_render.py [--frames 512] [--batch 64] [--threads 2] [--repeats 5] [--noise]
Poses: joint angles drawn uniformly within a shrunken band of the skeleton's limits
(half of each range around its centre), random yaw, pelvis 1.5-4.0 m in front of the
camera with a random lateral offset; body shapes from `BodySampler`. `--threads` is the
renderer's frame-parallel worker count (torch ops run with one intra-op thread each).
Prints one JSON line: the median wall-clock frames_per_second over the repeats, the
process CPU time per frame (less sensitive to other jobs on a shared machine), batch
size, threads, the load average, mean foreground pixels and (tile, primitive) pairs per
frame.
"""

import argparse
import json
import os
import statistics
import time

import torch

from cascade_torch.skeleton.body import BodySampler
from cascade_torch.camera.pinhole import Camera
from cascade_torch.render.noise import KinectNoise
from cascade_torch.render.raster import DepthRenderer
from cascade_torch.skeleton.definition import Skeleton


def random_poses(n: int, g: torch.Generator) -> torch.Tensor:
    """(n, 38) poses: angles in the middle half of each limit range, root 1.5-4 m away."""
    sk = Skeleton.default()
    lim = sk.limits.float()
    mid, half = lim.mean(1), (lim[:, 1] - lim[:, 0]) * 0.25
    q = mid + half * (2.0 * torch.rand(n, 38, generator=g) - 1.0)
    q[:, 3] = 0.2 * (2.0 * torch.rand(n, generator=g) - 1.0)  # small pitch
    q[:, 5] = 0.1 * (2.0 * torch.rand(n, generator=g) - 1.0)  # small roll
    q[:, 4] = 3.14159 * (2.0 * torch.rand(n, generator=g) - 1.0)  # any yaw
    z = 1.5 + 2.5 * torch.rand(n, generator=g)
    q[:, 2] = z
    q[:, 0] = (torch.rand(n, generator=g) - 0.5) * 0.6 * z  # within the view
    q[:, 1] = 0.1 * z * (torch.rand(n, generator=g) - 0.5)
    return q


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=512)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--noise", action="store_true", help="also apply KinectNoise")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(args.seed)
    q = random_poses(args.frames, g)
    bones = BodySampler(seed=args.seed).sample(args.frames)
    r = DepthRenderer(Camera.kinect_v2(), max_batch=args.batch, threads=args.threads)
    noise = KinectNoise() if args.noise else None

    def run() -> torch.Tensor:
        out = []
        step = args.batch * args.threads  # one call keeps every worker busy
        for s in range(0, args.frames, step):
            gn = torch.Generator().manual_seed(s)
            d, _ = r(q[s:s + step], bones[s:s + step], noise=noise, generator=gn)
            out.append(d)
        return torch.cat(out)

    depth = run()  # warm-up
    times, cpu = [], []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        run()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    med = statistics.median(times)
    with torch.no_grad():
        P = r.body.primitives(q[: args.batch], bones[: args.batch])
        pairs = r._pairs(P)[0].numel() / min(args.batch, args.frames)
    print(json.dumps({
        "frames_per_second": round(args.frames / med, 1),
        "ms_per_frame": round(1000.0 * med / args.frames, 4),
        "cpu_ms_per_frame": round(1000.0 * statistics.median(cpu) / args.frames, 4),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "batch_size": args.batch,
        "threads": args.threads,
        "frames": args.frames,
        "noise": bool(args.noise),
        "foreground_px_per_frame": round(float((depth < 50).sum()) / args.frames, 1),
        "pairs_per_frame": round(pairs, 1),
        "resolution": [r.camera.width, r.camera.height],
    }))


if __name__ == "__main__":
    main()
