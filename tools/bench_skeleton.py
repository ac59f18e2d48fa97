"""Time batched forward kinematics + analytic Jacobian on many random poses.

Usage: python tools/bench_skeleton.py [--n 200000] [--repeats 5] [--threads 2]
Prints one JSON line: medians in seconds for FK, FK+Jacobian (into a fresh tensor
and into a reused `out=` buffer, as a chunked training loop calls it), FK+J^T r,
and pytorch-kinematics' own FK on a subset (scaled to n) for comparison.

The Jacobian of 200 K poses is 2.2 GB of fresh memory per call, and faulting in
its 4 KB pages costs as much as computing it. PyTorch's allocator backs large
tensors with transparent huge pages when THP_MEM_ALLOC_ENABLE=1 is set before
torch is imported; this script sets it unless the caller chose (set it to 0 to
compare). The JSON line records the value used.
"""

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")  # read once, at torch's first allocation

import torch  # noqa: E402

from cascade_torch.skeleton.definition import Skeleton  # noqa: E402


def _median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--pk-subset", type=int, default=20_000)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sk = Skeleton.default()
    g = torch.Generator().manual_seed(0)
    lim = sk.limits.float()
    q = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(args.n, 38, generator=g)
    q[:, :3] = torch.randn(args.n, 3, generator=g)
    bones = sk.default_bones()
    r = torch.randn(args.n, len(sk.joint_names), 3, generator=g)
    with torch.no_grad():
        t_fk = _median_time(lambda: sk.joints(q, bones), args.repeats)
        t_jac = _median_time(lambda: sk.joints_and_jacobian(q, bones), args.repeats)
        buf = torch.empty(args.n, 3 * len(sk.joint_names), 38)
        t_jac_out = _median_time(lambda: sk.joints_and_jacobian(q, bones, buf), args.repeats)
        del buf
        t_jt = _median_time(lambda: sk.jacobian_t(q, bones, r), args.repeats)
        chain = sk.chain(bones)
        names = chain.get_joint_parameter_names()
        th = q[: args.pk_subset, [sk.dof_names.index(n) for n in names]]
        t_pk = _median_time(lambda: chain.forward_kinematics(th), max(1, args.repeats // 2))
    print(json.dumps({
        "n_poses": args.n, "threads": args.threads, "thp_mem_alloc": os.environ["THP_MEM_ALLOC_ENABLE"],
        "fk_s": round(t_fk, 4), "fk_plus_jacobian_s": round(t_jac, 4),
        "fk_plus_jacobian_out_s": round(t_jac_out, 4),
        "fk_plus_jacobian_transpose_s": round(t_jt, 4),
        "pytorch_kinematics_fk_s_scaled": round(t_pk * args.n / args.pk_subset, 3),
    }))


if __name__ == "__main__":
    main()
