"""Tests of cascade_torch.objectives: Eq. 3 vs autograd of Eq. 2, line search, the four objectives."""

import math

import pytest
import torch

from cascade_torch.model.objectives import (OBJECTIVES, EulerResidual, GaussNewton, JointPosition, LineSearchError,
                                            PoseGradient, joints_moved_by, line_search, make_objective,
                                            root_aligned_frame, step_loss, wrap_angle)
from cascade_torch.skeleton.definition import Skeleton


@pytest.fixture(scope="module")
def skel():
    return Skeleton.default()


def _poses(skel, n, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    q = skel.a_pose().to(dtype).expand(n, -1).clone()
    q[:, 3:] += 0.3 * torch.randn(n, 35, generator=g, dtype=dtype)
    q[:, 2] = 2.5
    q_star = q + 0.1 * torch.randn(n, 38, generator=g, dtype=dtype)
    return q, q_star


def test_registry():
    assert OBJECTIVES == ("pose_gradient", "gauss_newton", "joint_position", "euler")
    skel = Skeleton.default()
    kinds = {"pose_gradient": PoseGradient, "gauss_newton": GaussNewton, "joint_position": JointPosition,
             "euler": EulerResidual}
    for name in OBJECTIVES:
        obj = make_objective(name, skel)
        assert type(obj) is kinds[name] and obj.name == name  # each name says what it computes
    with pytest.raises(ValueError, match="unknown objective"):
        make_objective("quaternion", skel)


def test_precondition_belongs_to_pose_gradient_only(skel):
    """The damped Gauss-Newton step is no scaling of Eq. 3: pose_gradient refuses it,
    and no other objective takes a precondition it would not read."""
    with pytest.raises(ValueError, match="objective 'gauss_newton' now"):
        PoseGradient(skel, "gauss_newton")
    with pytest.raises(ValueError, match="objective 'gauss_newton' now"):
        make_objective("pose_gradient", skel, precondition="gauss_newton")
    for name in ("gauss_newton", "euler", "joint_position"):
        with pytest.raises(ValueError, match="pose_gradient' only"):
            make_objective(name, skel, precondition="jacobi")
    assert make_objective("pose_gradient", skel, precondition="jacobi").precondition == "jacobi"


@pytest.mark.parametrize("group", ["root", "torso", "left_arm", "right_leg"])
def test_eq3_target_is_negative_gradient_of_eq2(skel, group):
    q, q_star = _poses(skel, 4, 0)
    bones = skel.default_bones().double() * 1.03
    obj = PoseGradient(skel)
    dims = torch.tensor(obj.dims(group))
    y = obj.target(q, q_star, bones, dims)
    qa = q.clone().requires_grad_(True)
    L = ((skel.joints(qa, bones) - skel.joints(q_star, bones)) ** 2).sum()
    (grad,) = torch.autograd.grad(L, qa)
    # Eq. 3 drops the factor 2 of d/dq ||.||^2 (the line search absorbs scale)
    assert torch.allclose(y, -0.5 * grad[:, dims], atol=1e-10, rtol=1e-9)
    assert y.shape == (4, len(skel.groups[group]))


def test_jacobi_preconditioning_rescales_per_dof(skel):
    q, q_star = _poses(skel, 6, 1)
    bones = skel.default_bones().double()
    dims = torch.tensor(skel.groups["root"])
    plain = PoseGradient(skel).target(q, q_star, bones, dims)
    pre = PoseGradient(skel, "jacobi").target(q, q_star, bones, dims)
    jac = skel.jacobian(q, bones)[:, :, dims]
    scale = (jac ** 2).sum(1).mean(0)
    assert torch.allclose(pre, plain / scale, rtol=1e-9)
    assert scale[0].item() == pytest.approx(len(skel.joint_names))  # translation: one per joint
    with pytest.raises(ValueError, match="precondition"):
        PoseGradient(skel, "newton")


def test_gauss_newton_target(skel):
    q, _ = _poses(skel, 3, 4)
    bones = skel.default_bones().double()
    dims = torch.tensor(skel.groups["left_arm"])
    q_star = q.clone()
    q_star[:, dims] += 1e-4 * torch.randn(3, dims.numel(), generator=torch.Generator().manual_seed(0),
                                          dtype=torch.float64)
    # undamped, for a small error on the stage's DOF only: the step recovers it
    obj = GaussNewton(skel, "stage", damping=0.0)
    y = obj.target(q, q_star, bones, dims)
    assert torch.allclose(y, (q_star - q)[:, dims], rtol=0.0, atol=3e-6)  # 3 % of the 1e-4 error
    # damped: the Levenberg-Marquardt system, solved per frame
    q_star2 = q + 0.05
    obj = GaussNewton(skel, "full", damping=0.1)
    y = obj.target(q, q_star2, bones, dims)
    jac = skel.jacobian(q, bones)[:, :, dims]
    r = (skel.joints(q, bones) - skel.joints(q_star2, bones)).reshape(3, -1, 1)
    H = jac.transpose(1, 2) @ jac
    d = torch.diagonal(H, dim1=1, dim2=2)
    H = H + torch.diag_embed(0.1 * (d + d.mean(1, keepdim=True)))
    assert torch.allclose(y, torch.linalg.solve(H, -jac.transpose(1, 2) @ r).squeeze(-1), rtol=1e-8)
    for cls in (PoseGradient, GaussNewton):
        with pytest.raises(ValueError, match="target"):
            cls(skel, target="global")


@pytest.mark.parametrize("cls", [PoseGradient, GaussNewton])
def test_stage_target_points_at_the_stage_truth(skel, cls):
    q, q_star = _poses(skel, 4, 5)
    bones = skel.default_bones().double()
    dims = torch.tensor(skel.groups["root"])
    obj = cls(skel, target="stage")
    local = q.clone()
    local[:, dims] = q_star[:, dims]
    y = obj.target(q, q_star, bones, dims)
    ref = cls(skel).target(q, local, bones, dims)
    assert torch.allclose(y, ref)


@pytest.mark.parametrize("method", ["brent", "golden"])
def test_line_search_finds_quadratic_minimum(method):
    for opt in (3.7, 0.0123, 250.0, 1.0):
        calls = []

        def f(b, opt=opt):
            calls.append(b)
            return 2.0 * (b - opt) ** 2 + 1.0

        beta, fb, n = line_search(f, beta0=1.0, rel_tol=1e-4, method=method)
        assert beta == pytest.approx(opt, rel=2e-4)
        assert 1.0 <= fb <= 1.0 + 2.0 * (1e-4 * opt) ** 2 + 1e-12
        assert n == len(set(calls)) and n < 80
        assert min(calls) >= 0.0


def test_brent_needs_fewer_evaluations_than_golden_section():
    for opt in (3.7, 0.0123, 250.0, 1.0):
        f = lambda b, opt=opt: 2.0 * (b - opt) ** 2 + 1.0  # noqa: E731
        nb = line_search(f, method="brent")[2]
        ng = line_search(f, method="golden")[2]
        assert nb < ng
    assert line_search(lambda b: (b - 1.1) ** 2, beta0=1.0)[2] <= 8


def test_line_search_on_a_non_quadratic():
    f = lambda b: (b - 2.0) ** 4 + math.cos(3 * b) * 0.01 + 0.5 * (b - 2.0) ** 2  # noqa: E731
    beta, fb, _ = line_search(f, rel_tol=1e-6)
    grid = torch.linspace(0, 5, 500001, dtype=torch.float64)
    vals = (grid - 2.0) ** 4 + torch.cos(3 * grid) * 0.01 + 0.5 * (grid - 2.0) ** 2
    assert fb <= float(vals.min()) + 1e-9


def test_line_search_keeps_zero_when_every_step_hurts():
    beta, fb, _ = line_search(lambda b: 5.0 + b, beta0=1.0)
    assert beta == 0.0 and fb == 5.0
    beta, fb, _ = line_search(lambda b: float("nan") if b > 0 else 2.0)
    assert beta == 0.0 and fb == 2.0


def test_line_search_validates():
    with pytest.raises(LineSearchError, match="beta0"):
        line_search(lambda b: b, beta0=0.0)
    with pytest.raises(LineSearchError, match="grow"):
        line_search(lambda b: b, grow=1.0)


def test_step_loss_is_eq4(skel):
    q, q_star = _poses(skel, 5, 2)
    bones = skel.default_bones().double()
    obj = PoseGradient(skel)
    dims = torch.tensor(skel.groups["torso"])
    gt = skel.joints(q_star, bones)
    g = obj.target(q, q_star, bones, dims)
    f = step_loss(obj, q, dims, g, gt, bones, chunk=2)
    q2 = q.clone()
    q2[:, dims] += 0.3 * g
    ref = ((skel.joints(q2, bones) - gt) ** 2).sum().item()
    assert f(0.3) == pytest.approx(ref, rel=1e-12)
    # the negative gradient is a descent direction: a small step lowers Eq. 2
    assert f(1e-3) < f(0.0)


def test_euler_residual_wraps_angles(skel):
    obj = EulerResidual(skel)
    q = torch.zeros(2, 38)
    qs = torch.zeros(2, 38)
    q[:, 4] = math.radians(170)
    qs[:, 4] = math.radians(-170)
    qs[:, 0] = 5.0  # translations are not wrapped
    y = obj.target(q, qs, skel.default_bones(), torch.tensor(skel.groups["root"]))
    assert y[0, 4].item() == pytest.approx(math.radians(20), abs=1e-5)
    assert y[0, 0].item() == 5.0
    assert wrap_angle(torch.tensor([2.5 * math.pi])).item() == pytest.approx(0.5 * math.pi, abs=1e-5)


def test_joint_position_objective(skel):
    obj = JointPosition(skel)
    bones = skel.default_bones()
    q, q_star = _poses(skel, 3, 3, torch.float32)
    st = obj.init_state(q, bones)
    star = obj.star_state(q_star, bones)
    assert st.shape == (3, 24, 3)
    root_dims = obj.dims("root")
    assert len(root_dims) == 72  # the root moves every joint
    arm = joints_moved_by(skel, skel.groups["left_arm"])
    assert [skel.joint_names[j] for j in arm] == ["lradius", "lhand", "lhand_end"]
    dims = torch.tensor(obj.dims("left_arm"))
    y = obj.target(st, star, bones, dims)
    new = obj.apply(st, dims, y)
    moved = torch.tensor(arm)
    assert torch.allclose(new[:, moved], star[:, moved])
    others = torch.tensor([j for j in range(24) if j not in arm])
    assert torch.equal(new[:, others], st[:, others])
    assert torch.allclose(obj.loss(star, star, bones), torch.zeros(3))


def test_root_aligned_frame(skel):
    bones = skel.default_bones().double()
    q = torch.zeros(1, 38, dtype=torch.float64)
    assert torch.allclose(root_aligned_frame(skel.joints(q, bones), skel), torch.eye(3, dtype=torch.float64))
    q[0, 4] = 0.7  # yaw the body: the frame turns with it
    R, _ = skel.frames(q, bones)
    F = root_aligned_frame(skel.joints(q, bones), skel)
    assert torch.allclose(F[0], R[0, 0], atol=1e-12)
    Rj, pj = JointPosition(skel).frames(skel.joints(q, bones), bones)
    assert Rj.shape == (1, 24, 3, 3) and torch.allclose(Rj[0, 5], F[0])


def test_root_feature_frame(skel):
    bones = skel.default_bones().double()
    q = torch.zeros(2, 38, dtype=torch.float64)
    q[:, 3:6] = torch.tensor([[0.2, 0.7, -0.1], [0.0, -1.2, 0.3]], dtype=torch.float64)
    q[:, 20] = 0.9  # bend a limb: its joint frames turn, the root's do not
    R, p = skel.frames(q, bones)
    for name in ("euler", "pose_gradient", "gauss_newton"):
        Rr, pr = make_objective(name, skel, feature_frame="root").frames(q, bones)
        assert torch.equal(pr, p) and torch.equal(Rr, R[:, :1].expand_as(R))
        Rj, _ = make_objective(name, skel).frames(q, bones)
        assert torch.equal(Rj, R) and not torch.allclose(Rj, Rr)
    with pytest.raises(ValueError, match="feature_frame"):
        EulerResidual(skel, feature_frame="limb")


def test_apply_moves_only_dims(skel):
    obj = make_objective("pose_gradient", skel)
    q = torch.zeros(2, 38)
    dims = torch.tensor([1, 7])
    out = obj.apply(q, dims, torch.ones(2, 2))
    assert out[:, [1, 7]].eq(1).all() and out.sum() == 4 and q.sum() == 0


def test_gauss_newton_ignores_dof_the_joints_cannot_see(skel):
    """The head's twist moves no joint (both head joints lie on its axis): its
    Gauss-Newton step must stay ~0, not noise divided by a zero curvature, while the
    observable DOF are recovered."""
    q, _ = _poses(skel, 8, 4)
    head_ry = skel.dof_names.index("head_ry")
    q[:, [skel.dof_names.index("head_rx"), skel.dof_names.index("head_rz")]] = 0.0  # head_end on the axis
    q_star = q.clone()
    q_star[:, head_ry] += 0.5
    q_star[:, skel.dof_names.index("upperback_rx")] += 0.1
    bones = skel.default_bones().double()
    dims = torch.tensor(skel.groups["torso"])
    obj = GaussNewton(skel, target="stage", damping=0.01, gn_iters=5)
    y = obj.target(q, q_star, bones, dims)
    col = dims.tolist().index(head_ry)
    assert y[:, col].abs().max() < 1e-3
    ub = dims.tolist().index(skel.dof_names.index("upperback_rx"))
    assert torch.allclose(y[:, ub], torch.full((8,), 0.1, dtype=y.dtype), atol=0.015)  # damped: a bit short


def test_gauss_newton_truth_prior_recovers_what_the_joints_cannot_see(skel):
    """gn_prior="truth" damps towards q* - q: the unseen head twist gets its true value
    and the observable DOF the same step as with the zero prior."""
    q, _ = _poses(skel, 8, 4)
    head_ry = skel.dof_names.index("head_ry")
    q[:, [skel.dof_names.index("head_rx"), skel.dof_names.index("head_rz")]] = 0.0
    q_star = q.clone()
    q_star[:, head_ry] += 0.5
    q_star[:, skel.dof_names.index("upperback_rx")] += 0.1
    bones = skel.default_bones().double()
    dims = torch.tensor(skel.groups["torso"])
    zero = GaussNewton(skel, "stage", damping=0.01, gn_iters=5).target(q, q_star, bones, dims)
    truth = GaussNewton(skel, "stage", damping=0.01, gn_iters=5, gn_prior="truth").target(q, q_star, bones, dims)
    col = dims.tolist().index(head_ry)
    assert torch.allclose(truth[:, col], torch.full((8,), 0.5, dtype=truth.dtype), atol=1e-3)
    ub = dims.tolist().index(skel.dof_names.index("upperback_rx"))
    assert torch.allclose(truth[:, ub], torch.full((8,), 0.1, dtype=truth.dtype), atol=1e-3)
    assert (truth[:, ub] - 0.1).abs().max() <= (zero[:, ub] - 0.1).abs().max() + 1e-9
    with pytest.raises(ValueError, match="gn_prior"):
        GaussNewton(skel, gn_prior="previous")
