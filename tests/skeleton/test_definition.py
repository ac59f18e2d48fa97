"""Tests for cascade_torch/skeleton.py: conventions, FK/Jacobian parity, scripting."""

import io

import pytest
import torch

from cascade_torch.skeleton.definition import DOF_NAMES, MIRROR_JOINT, Skeleton, mirror_pose


@pytest.fixture(scope="module")
def sk() -> Skeleton:
    return Skeleton.default()


def _random_poses(sk: Skeleton, n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lim = sk.limits.double()
    q = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(n, 38, generator=g, dtype=torch.float64)
    q[:, :3] = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return q


def _random_bones(sk: Skeleton, n: int, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    b = sk.default_bones().double()
    return b * (0.8 + 0.4 * torch.rand(n, b.shape[0], generator=g, dtype=torch.float64))


def test_layout(sk: Skeleton) -> None:
    assert len(sk.dof_names) == 38
    assert sk.dof_names[:6] == ["root_tx", "root_ty", "root_tz", "root_rx", "root_ry", "root_rz"]
    assert sk.dof_names[22:24] == ["lradius_rx", "rradius_rx"]
    assert sk.groups["root"] == list(range(6))
    for g in ("left_arm", "right_arm"):
        assert any(sk.dof_names[k].endswith("humerus_rx") for k in sk.groups[g])
    torso = set(sk.groups["torso"])
    assert {16, 19, 24, 27} <= torso  # humerus and femur refined in the torso stage too
    assert len(sk.joint_names) == 24 and sk.joint_names[-5:] == sk.end_sites
    assert sk.limits.shape == (38, 2) and bool((sk.limits[:, 0] < sk.limits[:, 1]).all())
    assert sk.default_bones().shape == (len(sk.bone_names),)


def test_rest_pose_conventions(sk: Skeleton) -> None:
    bones = sk.default_bones()
    P = sk.joints(torch.zeros(1, 38), bones)[0]
    name = sk.joint_names.index
    assert P[name("head_end"), 1] < P[name("root"), 1] < P[name("lfoot"), 1]  # head towards -y
    assert P[name("ltoes_end"), 2] < P[name("lfoot"), 2]  # feet point to -z, the camera
    assert P[name("lhumerus"), 0] > 0 > P[name("rhumerus"), 0]  # body's left is +x
    assert P[name("lhand"), 1] > P[name("lhumerus"), 1]  # arms hang down at q = 0
    height = (P[:, 1].max() - P[:, 1].min()).item()
    assert 1.6 < height < 1.85
    Pt = sk.joints(sk.t_pose()[None], bones)[0]
    assert abs(Pt[name("lhand"), 1] - Pt[name("lhumerus"), 1]) < 1e-6  # T-pose arms horizontal
    assert Pt[name("lhand"), 0] > Pt[name("lhumerus"), 0] + 0.5
    for q in (sk.a_pose(), sk.t_pose()):
        assert bool(((q.double() >= sk.limits[:, 0]) & (q.double() <= sk.limits[:, 1])).all())


def test_fk_matches_pytorch_kinematics(sk: Skeleton) -> None:
    q = _random_poses(sk, 1000)
    bones = _random_bones(sk, 1)[0]
    R, p = sk.frames(q, bones)
    chain = sk.chain(bones).to(dtype=torch.float64)
    names = chain.get_joint_parameter_names()
    assert set(names) == set(sk.dof_names)
    ret = chain.forward_kinematics(q[:, [sk.dof_names.index(n) for n in names]])
    for j, name in enumerate(sk.joint_names):
        m = ret[name].get_matrix()
        assert (m[:, :3, 3] - p[:, j]).abs().max().item() < 1e-6, name
        assert (m[:, :3, :3] - R[:, j]).abs().max().item() < 1e-6, name


def test_jacobian_matches_finite_differences(sk: Skeleton) -> None:
    q = _random_poses(sk, 16, seed=3)
    bones = _random_bones(sk, 16)
    jac = sk.jacobian(q, bones)
    eps = 1e-6
    cols = []
    for k in range(38):
        dq = torch.zeros(38, dtype=torch.float64)
        dq[k] = eps
        cols.append((sk.joints(q + dq, bones) - sk.joints(q - dq, bones)).reshape(16, -1) / (2 * eps))
    fd = torch.stack(cols, -1)
    assert jac.shape == (16, 72, 38)
    assert (jac - fd).abs().max().item() < 1e-6
    p, jac2 = sk.joints_and_jacobian(q, bones)
    assert torch.equal(jac, jac2) and torch.equal(p, sk.joints(q, bones))


def test_jacobian_transpose_product(sk: Skeleton) -> None:
    q = _random_poses(sk, 32, seed=4)
    bones = _random_bones(sk, 1)[0]
    r = torch.randn(32, 24, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    jt = sk.jacobian_t(q, bones, r)
    ref = torch.einsum("brk,br->bk", sk.jacobian(q, bones), r.reshape(32, -1))
    assert (jt - ref).abs().max().item() < 1e-10


def test_batched_bones_and_float32(sk: Skeleton) -> None:
    q = _random_poses(sk, 8, seed=6)
    bones = _random_bones(sk, 8)
    batched = sk.joints(q, bones)
    single = torch.cat([sk.joints(q[i : i + 1], bones[i]) for i in range(8)])
    assert (batched - single).abs().max().item() < 1e-12
    p32 = sk.joints(q.float(), bones.float())
    assert p32.dtype == torch.float32 and (p32.double() - batched).abs().max().item() < 1e-5


def test_torchscript_round_trip(sk: Skeleton) -> None:
    scripted = torch.jit.script(sk)
    buf = io.BytesIO()
    torch.jit.save(scripted, buf)
    buf.seek(0)
    loaded = torch.jit.load(buf)
    q = _random_poses(sk, 4, seed=7).float()
    bones = sk.default_bones()
    assert torch.equal(loaded.joints(q, bones), sk.joints(q, bones))
    assert torch.equal(loaded.jacobian(q, bones), sk.jacobian(q, bones))
    R1, p1 = loaded.frames(q, bones)
    R2, p2 = sk.frames(q, bones)
    assert torch.equal(R1, R2) and torch.equal(p1, p2)


def test_bad_shapes_raise(sk: Skeleton) -> None:
    bones = sk.default_bones()
    with pytest.raises(ValueError, match="q must have shape"):
        sk.joints(torch.zeros(2, 37), bones)
    with pytest.raises(ValueError, match="bones must have shape"):
        sk.joints(torch.zeros(2, 38), bones[:-1])
    with pytest.raises(ValueError, match="bones must have shape"):
        sk.joints(torch.zeros(2, 38), bones.expand(3, -1))
    with pytest.raises(KeyError, match="unknown bone"):
        sk.bone_index("tail_length")


def test_chunked_and_threaded_paths_agree(sk: Skeleton) -> None:
    """Many poses cross chunk boundaries and, with 2 threads, run in parallel parts;
    every pose must come out as if it were alone."""
    from cascade_torch.skeleton.definition import PARALLEL_MIN_POSES

    n = 2 * PARALLEL_MIN_POSES + 37
    q = _random_poses(sk, n, seed=8).float()
    bones = _random_bones(sk, n).float()
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        p2, j2 = sk.joints_and_jacobian(q, bones)
        R2, f2 = sk.frames(q, bones)
        assert torch.get_num_threads() == 2  # restored after the threaded parts
        torch.set_num_threads(1)
        p1, j1 = sk.joints_and_jacobian(q, bones)
        R1, f1 = sk.frames(q, bones)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(p1, p2) and torch.equal(j1, j2)
    assert torch.equal(R1, R2) and torch.equal(f1, f2) and torch.equal(f1, p1)
    idx = torch.tensor([0, 1023, 1024, PARALLEL_MIN_POSES, n - 1])
    p_ref, j_ref = sk.joints_and_jacobian(q[idx], bones[idx])
    assert torch.allclose(p1[idx], p_ref, atol=1e-6) and torch.allclose(j1[idx], j_ref, atol=1e-6)
    assert torch.allclose(p1, sk.joints(q, bones), atol=1e-6)


def test_jacobian_into_a_reused_buffer(sk: Skeleton) -> None:
    """`out=` receives every entry (stale values included), also when scripted; a buffer
    of the wrong shape or dtype is refused with both shapes named."""
    q = _random_poses(sk, 50, seed=9)
    bones = sk.default_bones().double()
    ref = sk.jacobian(q, bones)
    buf = torch.full_like(ref, float("nan"))
    got = sk.jacobian(q, bones, buf)
    assert got.data_ptr() == buf.data_ptr() and torch.equal(got, ref)
    scripted = torch.jit.script(sk)
    buf.fill_(7.0)
    assert torch.equal(scripted.jacobian(q, bones, buf), ref) and torch.equal(buf, ref)
    with pytest.raises(ValueError, match=r"\[50, 72, 38\]"):
        sk.jacobian(q, bones, torch.empty(50, 72, 37, dtype=torch.float64))
    with pytest.raises(ValueError, match="float64"):
        sk.jacobian(q, bones, torch.empty(50, 72, 38))


def test_mirror_pose_reflects_the_joints_and_keeps_the_limits(sk: Skeleton) -> None:
    q, bones = _random_poses(sk, 64), _random_bones(sk, 64)
    m = mirror_pose(q)
    J, Jm = sk.joints(q, bones), sk.joints(m, bones)[:, MIRROR_JOINT]
    Jm[..., 0] = -Jm[..., 0]
    assert (J - Jm).abs().max() < 1e-12
    assert torch.equal(mirror_pose(m), q)
    lim = sk.limits.double()
    assert torch.equal(torch.sort(mirror_pose(lim.T).T, dim=1).values, lim)
    assert MIRROR_JOINT[0] == 0 and DOF_NAMES[0] == "root_tx"  # the root maps onto itself
    with pytest.raises(ValueError, match="38"):
        mirror_pose(q[:, :37])
