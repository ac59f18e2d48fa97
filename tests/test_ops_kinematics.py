"""Tests for cascade_torch/ops/kinematics.py: one flattened tree, its eager and runtime kernels."""

import io
from typing import List

import numpy as np
import pytest
import torch

from cascade_torch.ops import kinematics as K
from cascade_torch.runtime.compile import check_fk_plan, fk_plan
from cascade_torch.skeleton.definition import Skeleton


@pytest.fixture(scope="module")
def sk() -> Skeleton:
    return Skeleton.default()


def _poses(sk: Skeleton, n: int, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lim = sk.limits.double()
    q = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(n, 38, generator=g, dtype=torch.float64)
    q[:, :3] = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return q.to(dtype)


def _bones(sk: Skeleton, n: int, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    b = sk.default_bones().double()
    return (b * (0.8 + 0.4 * torch.rand(n, b.shape[0], generator=g, dtype=torch.float64))).to(dtype)


def _camera() -> torch.Tensor:
    return torch.tensor([[365.5, 0.0, 256.0, 0.0], [0.0, 365.5, 212.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)


def test_flat_tree_is_level_ordered_and_scripts(sk: Skeleton) -> None:
    tree = sk.flat_tree()
    J = len(sk.joint_names)
    assert sum(tree.level_sizes) == J and tree.level_sizes[0] == 1
    level = torch.argsort(tree.to_public)  # level row -> public joint
    parents = tree.parents.tolist()
    row = {int(j): i for i, j in enumerate(level.tolist())}
    assert all(p < 0 or row[p] < row[j] for j, p in enumerate(parents))  # parents first
    start = 0
    for lv, par in enumerate(tree.level_parents):  # parents within the previous level
        prev, start = start, start + tree.level_sizes[lv]
        kids = level[start:start + tree.level_sizes[lv + 1]]
        assert [parents[int(k)] for k in kids] == level[prev + par].tolist()
    scripted = torch.jit.script(sk).flat_tree()
    for a, b in zip(tree, scripted):
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, b)
        else:
            assert len(a) == len(b) and all(torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y
                                            for x, y in zip(a, b))


def test_flatten_tree_refuses_bad_trees() -> None:
    rot_dof = torch.tensor([[3, 5, 5], [4, 5, 5]])
    axis = torch.tensor([[0, 1, 2], [0, 1, 2]])
    off = torch.zeros(1, 2, 3, dtype=torch.float64)
    tree = K.flatten_tree([-1, 0], rot_dof, axis, off, 5)
    assert tree.level_sizes == [1, 1] and tree.ancestor.tolist() == [[1, 1, 1, 0, 0], [1, 1, 1, 1, 0]]
    with pytest.raises(ValueError, match="exactly one Euler slot"):
        K.flatten_tree([-1, 0], torch.tensor([[3, 5, 5], [3, 5, 5]]), axis, off, 5)
    with pytest.raises(ValueError, match="one root"):
        K.flatten_tree([-1, -1], rot_dof, axis, off, 5)


def test_frame_dofs(sk: Skeleton) -> None:
    tree = sk.flat_tree()
    name = sk.dof_names.index
    got = K.frame_dofs(tree, [sk.joint_names.index("lradius")])
    want = [0, 1, 2, 3, 4, 5, 6, 7, 8, name("lclavicle_ry"), name("lclavicle_rz"), name("lhumerus_rx"),
            name("lhumerus_ry"), name("lhumerus_rz"), name("lradius_rx")]
    assert got == sorted(want)
    assert K.frame_dofs(tree, [0]) == list(range(6))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_eager_kernels_script_to_the_same_bits(sk: Skeleton, dtype: torch.dtype) -> None:
    tree = sk.flat_tree()
    q, b = _poses(sk, 40, 0, dtype), _bones(sk, 40, 1, dtype)
    off = K.joint_offsets(tree.offset_w_lv, b, dtype)
    assert torch.equal(torch.jit.script(K.joint_offsets)(tree.offset_w_lv, b, dtype), off)
    R, p, a = K.forward_kinematics(tree, q, off, True, True, 16)  # 16: several chunks
    R2, p2, a2 = torch.jit.script(K.forward_kinematics)(tree, q, off, True, True, 16)
    assert torch.equal(R, R2) and torch.equal(p, p2) and torch.equal(a, a2)
    assert a.shape == (40, 35, 3) and torch.allclose(a.norm(dim=-1), torch.ones(40, 35, dtype=dtype))
    Rs, ps = sk.frames(q, b)
    assert torch.equal(R.index_select(1, tree.to_public), Rs) and torch.equal(p.index_select(1, tree.to_public), ps)
    pj, jac = K.joints_and_jacobian(tree, q, off)
    pj2, jac2 = torch.jit.script(K.joints_and_jacobian)(tree, q, off, None)
    assert torch.equal(pj, pj2) and torch.equal(jac, jac2) and torch.equal(jac, sk.jacobian(q, b))


def test_affine_chain_in_float64_matches_the_skeleton(sk: Skeleton) -> None:
    tree = sk.flat_tree()
    q, b = _poses(sk, 6, 2), _bones(sk, 6, 3)
    R, p = sk.frames(q, b)
    want = torch.cat([torch.cat([R, p.unsqueeze(-1)], -1),
                      torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64).expand(6, 24, 1, 4)], 2)
    lhand = sk.joint_names.index("lhand")
    for joints, M in (([lhand], None), (list(range(24)), None), ([lhand, 2], _camera())):
        ch = K.affine_chain(tree, joints, M)
        present = [j for j in range(24) if int(ch.joint_node[j]) >= 0]
        closure = set()
        for j in joints:  # the joints and their ancestors, no more
            while j >= 0:
                closure.add(j)
                j = int(tree.parents[j])
        assert set(present) == closure
        anc: List[torch.Tensor] = list(ch.anc)
        Mw = torch.eye(4, dtype=torch.float64) if M is None else M
        z = K.chain_inputs(q, b, ch.node_dof)
        Tb = K.chain_frames_batched(z, ch.am12, ch.bigm_t12, anc, ch.n_nodes)  # (n, 3, 4, B)
        for i in range(6):
            T1 = K.chain_frames_single(z[i:i + 1], ch.am_row, ch.bigm, anc, ch.n_nodes)  # (n, 4, 4)
            for j in present:
                ref = Mw @ want[i, j]
                assert (T1[int(ch.joint_node[j])] - ref).abs().max() < 1e-9 * float(Mw.abs().max())
                assert (Tb[int(ch.joint_node[j]), :, :, i] - ref[:3]).abs().max() < 1e-9 * float(Mw.abs().max())


def test_runtime_kernels_script_to_the_same_bits(sk: Skeleton) -> None:
    ch = K.affine_chain(sk.flat_tree(), list(range(24)), _camera())
    f = {k: getattr(ch, k).float() for k in ("am_row", "bigm", "am12", "bigm_t12")}
    anc: List[torch.Tensor] = list(ch.anc)
    q, b = _poses(sk, 5, 4, torch.float32), _bones(sk, 5, 5, torch.float32)
    z = K.chain_inputs(q, b, ch.node_dof)
    assert torch.equal(torch.jit.script(K.chain_inputs)(q, b, ch.node_dof), z)
    T1 = K.chain_frames_single(z[:1], f["am_row"], f["bigm"], anc, ch.n_nodes)
    assert torch.equal(torch.jit.script(K.chain_frames_single)(z[:1], f["am_row"], f["bigm"], anc, ch.n_nodes), T1)
    Tb = K.chain_frames_batched(z, f["am12"], f["bigm_t12"], anc, ch.n_nodes)
    assert torch.equal(torch.jit.script(K.chain_frames_batched)(z, f["am12"], f["bigm_t12"], anc, ch.n_nodes), Tb)
    assert torch.allclose(T1[:, :3], Tb[..., 0], rtol=1e-5, atol=1e-3)  # pixels: float32 of ~400
    buf = io.BytesIO()
    torch.jit.save(torch.jit.script(K.chain_frames_batched), buf)
    buf.seek(0)
    assert torch.equal(torch.jit.load(buf)(z, f["am12"], f["bigm_t12"], anc, ch.n_nodes), Tb)


def test_the_runtime_reads_the_tree_through_the_public_method(sk: Skeleton) -> None:
    """`fk_plan` needs nothing of a skeleton but `flat_tree()`; the float32 plan equals
    the float64 chain rounded once."""

    class OnlyTree:
        def flat_tree(self) -> K.KinematicTree:
            return sk.flat_tree()

    cam = _camera().numpy()
    plan = fk_plan(OnlyTree(), [3, 10], cam)
    ch = K.affine_chain(sk.flat_tree(), [3, 10], torch.from_numpy(cam))
    assert torch.equal(plan["bigm_t12"], ch.bigm_t12.float()) and plan["bigm_t12"].is_contiguous()
    assert torch.equal(plan["am"], ch.am_row.float().reshape(-1)) and torch.equal(plan["anc"], ch.anc)
    assert plan["joint_node"] == {j: int(n) for j, n in enumerate(ch.joint_node.tolist()) if n >= 0}
    check_fk_plan(sk, plan, [3, 10], root_transform=np.asarray(cam))
