"""Tests of cascade_torch.model.leaves: joint-space leaf values on a fixed partition."""

import torch

from cascade_torch.model.leaves import joint_space_leaves, partition_predictions
from cascade_torch.model.objectives import EulerResidual
from cascade_torch.skeleton.definition import Skeleton


def _case(n=64, seed=0):
    sk = Skeleton.default()
    g = torch.Generator().manual_seed(seed)
    q_star = sk.a_pose().expand(n, -1).clone()
    q_star[:, 6:] += 0.3 * torch.randn(n, 32, generator=g)
    q_star[:, 2] = 2.5
    q = q_star.clone()
    dims = torch.tensor(sk.groups["left_arm"])
    q[:, dims] += 0.4 * torch.randn(n, dims.numel(), generator=g)
    bones = sk.default_bones()
    return sk, q.double(), q_star.double(), bones.double(), dims


def test_leaves_lower_each_leafs_joint_loss_and_reach_a_lone_frames_truth():
    sk, q, q_star, bones, dims = _case()
    obj = EulerResidual(sk)
    gt = obj.stage_joints(q, q_star, bones, dims)
    n, T = q.shape[0], 2
    leaf = torch.stack([torch.arange(n) % 8, 8 + torch.arange(n)], 1)  # tree 0: 8 shared leaves, tree 1: one per frame
    inbag = torch.ones(n, T, dtype=torch.int32)
    start = torch.zeros(8 + n, dims.numel())
    values = joint_space_leaves(obj, q, gt, bones, dims, leaf, inbag, start, n_iters=8, damping=1e-3)

    def loss(v, t):
        st = obj.apply(q, dims, v[leaf[:, t]].double())
        return ((sk.joints(st, bones) - gt) ** 2).sum((1, 2))

    assert loss(values, 0).sum() < loss(start, 0).sum()
    # a leaf holding one frame is that frame's own Gauss-Newton fit: its joints move to the
    # target (all but the largest rotations within the 8 steps), and no frame gets worse
    assert loss(values, 1).median() < 1e-6
    assert bool((loss(values, 1) <= loss(start, 1) + 1e-12).all())


def test_leaves_are_the_same_for_any_thread_count():
    sk, q, q_star, bones, dims = _case(200, 1)
    obj = EulerResidual(sk)
    gt = obj.stage_joints(q, q_star, bones, dims)
    g = torch.Generator().manual_seed(3)
    leaf = torch.randint(0, 16, (200, 3), generator=g) + torch.tensor([0, 16, 32])
    inbag = torch.randint(0, 3, (200, 3), generator=g, dtype=torch.int32)
    start = 0.1 * torch.randn(48, dims.numel(), generator=g)
    old = torch.get_num_threads()
    try:
        out = []
        for th in (1, 2):
            torch.set_num_threads(th)
            out.append(joint_space_leaves(obj, q, gt, bones, dims, leaf, inbag, start, 2, 0.01, chunk=64))
    finally:
        torch.set_num_threads(old)
    assert torch.equal(out[0], out[1])


def test_partition_predictions_average_the_out_of_bag_trees():
    values = torch.tensor([[1.0], [2.0], [10.0], [20.0]])
    leaf = torch.tensor([[0, 2], [1, 3]])
    inbag = torch.tensor([[1, 0], [0, 0]])
    p = partition_predictions(values, leaf, inbag)
    assert p.tolist() == [[10.0], [11.0]]
    everywhere = partition_predictions(values, leaf, torch.ones(2, 2, dtype=torch.int32))
    assert everywhere.tolist() == [[5.5], [11.0]]
    assert partition_predictions(values, leaf).tolist() == [[5.5], [11.0]]
