"""Regression objectives of the cascade (paper §4.2.1 and the §5.2 comparison).

An `Objective` says what a stage's regressor learns and how its output moves the
state. All four share the loss of Eq. 2, `L = sum_i ||J(state_i) - J(q_i*)||^2`,
and a step size per stage found by `line_search` on that loss (Eq. 4), so every
stage can only lower the training loss (beta = 0 is always a candidate):

- `pose_gradient` (the paper's): state `q (B, 38)`, target Eq. 3
  `dq = -(dJ/dq)^T (J(q) - J(q*))` on the stage's DOF, update Eq. 5.
  `precondition="jacobi"` divides it by the batch mean of `diag(J^T J)`
  (translation and rotation gradients differ by ~50x in scale): still Eq. 3's
  direction per DOF, one scale per column for the whole batch.
- `gauss_newton` (not in the paper; the package default): state `q`, target the
  per-frame damped Gauss-Newton step on the stage's DOF, `gn_iters` of them summed
  (Newton boosting): what lowers Eq. 2 to second order, not its gradient. It was
  called `pose_gradient` with `precondition="gauss_newton"` before it got its name.
- `joint_position` (Sun et al. 2015, the paper's "without kinematic model"
  baseline): state = the joint positions `(B, J, 3)` themselves, target `J* - J`
  on the joints the stage's DOF would move, no bone-length constraint; features
  are indexed in a root-aligned frame built from the current joints.
- `euler`: state `q`, target the angle residual `q* - q` (wrapped to (-pi, pi]).

For `pose_gradient` and `gauss_newton`, `target="stage"` takes the residual against
the stage's own ground truth (Algorithm 1's `q^{s,*}`: the current pose with the
stage's DOF set to their true values) instead of `J(q*)`.

States are plain tensors; `dims` are indices into the state flattened to
`(B, D_state)` (DOF indices for q, `3 j + c` for joints).
"""

import math
from typing import Callable, Dict, List, Optional, Tuple

import torch
from torch import Tensor

from ..evaluation.metrics import exact_sum
from ..skeleton.definition import Skeleton

OBJECTIVES: Tuple[str, ...] = ("pose_gradient", "gauss_newton", "joint_position", "euler")
# How `pose_gradient` scales Eq. 3's gradient; the damped Gauss-Newton step is an objective
# of its own (`gauss_newton`), not a scaling of the gradient.
PRECONDITIONERS: Tuple[str, ...] = ("none", "jacobi")
TARGETS: Tuple[str, ...] = ("full", "stage")
GN_PRIORS: Tuple[str, ...] = ("zero", "truth")
FEATURE_FRAMES: Tuple[str, ...] = ("joint", "root")
JOINT_TARGETS: Tuple[str, ...] = ("moved", "own")

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0  # 0.618...


# Levenberg floor of the damped Gauss-Newton step, relative to the mean
# curvature of the stage's DOF in a frame: the system is H + damping (diag H + floor).
GN_FLOOR = 1.0


class LineSearchError(ValueError):
    """Bad line-search settings."""


# ------------------------------------------------------------------ line search
def line_search(
    loss_fn: Callable[[float], float],
    beta0: float = 1.0,
    grow: float = 1.0 / _GOLDEN,
    rel_tol: float = 1e-3,
    max_expand: int = 60,
    max_shrink: int = 40,
    max_iter: int = 60,
    method: str = "brent",
) -> Tuple[float, float, int]:
    """Minimise a 1-D function over beta >= 0: bracketing, then Brent (or golden section).

    Bracketing starts from `f(0)` and `f(beta0)`. If `beta0` lowers the loss the
    step grows by `grow` until the loss rises; otherwise it shrinks by `grow`
    until it falls below `f(0)` (giving up after `max_shrink` tries: beta = 0).
    The bracket `a < b < c` with `f(b) < f(a), f(c)` is then refined by Brent's
    method (parabolic interpolation through the best three points, with a golden
    section step whenever the parabola is not trustworthy; Numerical Recipes'
    `brent`), or by pure golden section (`method="golden"`), until the bracket is
    narrower than about `2 rel_tol beta`. The Eq. 4 loss is close to quadratic
    in beta near its minimum, so Brent typically needs 4-8 evaluations after the
    bracket (golden section ~15 for rel_tol 1e-3); a relative error of 1e-3 in
    beta costs ~1e-6 of the achievable loss decrease. The returned beta is the
    best point evaluated, beta = 0 included, so the loss never increases.

    Args:
        loss_fn: beta -> loss (a Python float; e.g. the summed training loss).
        beta0: first trial step (> 0), e.g. the previous stage's beta.
        grow: expansion/shrink factor (> 1).
        rel_tol: relative accuracy of beta at which to stop (> 0).
        max_expand, max_shrink, max_iter: caps on the three phases.
        method: "brent" or "golden".

    Returns:
        (beta, loss at beta, number of loss evaluations).
    """
    if not beta0 > 0 or not math.isfinite(beta0):
        raise LineSearchError(f"beta0 must be a finite number > 0, got {beta0}")
    if not grow > 1:
        raise LineSearchError(f"grow must be > 1, got {grow}")
    if not rel_tol > 0:
        raise LineSearchError(f"rel_tol must be > 0, got {rel_tol}")
    if method not in ("brent", "golden"):
        raise LineSearchError(f"method must be 'brent' or 'golden', got {method!r}")
    seen: Dict[float, float] = {}

    def f(b: float) -> float:
        if b not in seen:
            v = float(loss_fn(b))
            seen[b] = v if math.isfinite(v) else math.inf
        return seen[b]

    f0 = f(0.0)
    b = beta0
    fb = f(b)
    if fb < f0:
        a = 0.0
        c = b * grow
        fc = f(c)
        n = 0
        while fc < fb and n < max_expand:
            a, b, fb = b, c, fc
            c = b * grow
            fc = f(c)
            n += 1
    else:
        c = b
        n = 0
        while True:
            b = b / grow
            fb = f(b)
            n += 1
            if fb < f0 or n >= max_shrink:
                break
            c = b
        if not fb < f0:
            return 0.0, f0, len(seen)
        a = 0.0
    if method == "brent":
        _brent(f, a, b, c, fb, rel_tol, max_iter)
    else:
        _golden(f, a, c, rel_tol, max_iter)
    beta = min(seen, key=lambda k: (seen[k], k))
    return beta, seen[beta], len(seen)


def _golden(f: Callable[[float], float], a: float, c: float, rel_tol: float, max_iter: int) -> None:
    x1 = c - _GOLDEN * (c - a)
    x2 = a + _GOLDEN * (c - a)
    f1, f2 = f(x1), f(x2)
    for _ in range(max_iter):
        best = x1 if f1 < f2 else x2
        if c - a <= 2.0 * rel_tol * max(best, 1e-12):
            return
        if f1 < f2:
            c, x2, f2 = x2, x1, f1
            x1 = c - _GOLDEN * (c - a)
            f1 = f(x1)
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + _GOLDEN * (c - a)
            f2 = f(x2)


def _brent(f: Callable[[float], float], a: float, b: float, c: float, fb: float, rel_tol: float,
           max_iter: int) -> None:
    """Brent's minimisation inside the bracket a < b < c (after Numerical Recipes, `brent`)."""
    cgold = 1.0 - _GOLDEN
    x = w = v = b
    fx = fw = fv = fb
    d = e = 0.0
    for _ in range(max_iter):
        xm = 0.5 * (a + c)
        tol1 = rel_tol * abs(x) + 1e-12
        tol2 = 2.0 * tol1
        if abs(x - xm) <= tol2 - 0.5 * (c - a):
            return
        parabolic = False
        if abs(e) > tol1:
            r = (x - w) * (fx - fv)
            q = (x - v) * (fx - fw)
            p = (x - v) * q - (x - w) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            if abs(p) < abs(0.5 * q * e) and q * (a - x) < p < q * (c - x):
                e, d = d, p / q
                u = x + d
                if u - a < tol2 or c - u < tol2:
                    d = tol1 if xm >= x else -tol1
                parabolic = True
        if not parabolic:
            e = (a - x) if x >= xm else (c - x)
            d = cgold * e
        u = x + d if abs(d) >= tol1 else x + (tol1 if d >= 0 else -tol1)
        fu = f(u)
        if fu <= fx:
            if u >= x:
                a = x
            else:
                c = x
            v, w, x = w, x, u
            fv, fw, fx = fw, fx, fu
        else:
            if u < x:
                a = u
            else:
                c = u
            if fu <= fw or w == x:
                v, w = w, u
                fv, fw = fw, fu
            elif fu <= fv or v == x or v == w:
                v, fv = u, fu


# ------------------------------------------------------------------- helpers
def wrap_angle(x: Tensor) -> Tensor:
    """Angles mapped to (-pi, pi]."""
    return torch.atan2(torch.sin(x), torch.cos(x))


def root_frame_from_joints(joints: Tensor, lf: int, rf: int, root: int, ub: int) -> Tensor:
    """Body frame from joint positions alone (scriptable; see `root_aligned_frame`).

    Args:
        joints: (B, J, 3). lf, rf, root, ub: indices of the left/right hip, root, upperback.

    Returns:
        (B, 3, 3) rotation whose columns are the body axes in the camera frame.
    """
    x = joints[:, lf] - joints[:, rf]
    x = x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(1e-9)
    y = joints[:, root] - joints[:, ub]
    y = y - (y * x).sum(-1, keepdim=True) * x
    y = y / torch.linalg.vector_norm(y, dim=-1, keepdim=True).clamp_min(1e-9)
    z = torch.cross(x, y, dim=-1)
    return torch.stack([x, y, z], -1)


def root_aligned_frame(joints: Tensor, skeleton: Skeleton) -> Tensor:
    """Body frame from joint positions alone (for the joint-position objective).

    x = left hip minus right hip (the body's left), y = down the spine
    (root minus upperback) made orthogonal to x (Gram-Schmidt), z = x cross y;
    equal to the identity for the canonical pose q = 0.

    Args:
        joints: (B, J, 3).

    Returns:
        (B, 3, 3) rotation whose columns are the body axes in the camera frame.
    """
    n = skeleton.joint_names
    return root_frame_from_joints(joints, n.index("lfemur"), n.index("rfemur"), n.index("root"),
                                  n.index("upperback"))


def root_feature_frames(R: Tensor, root: int) -> Tensor:
    """`feature_frame="root"`: every joint's rotation replaced by the root's.

    Args:
        R: (B, J, 3, 3) joint world rotations. root: index of the root joint.

    Returns:
        (B, J, 3, 3) view. All joint frames are the identity at q = 0, so the canonical
        probe offsets keep their meaning.
    """
    return R[:, root: root + 1].expand(-1, R.shape[1], -1, -1)


def joints_moved_by(skeleton: Skeleton, dofs: List[int]) -> List[int]:
    """Joints whose position any of `dofs` changes (skeleton's ancestor mask)."""
    m = skeleton.ancestor[:, torch.tensor(dofs, dtype=torch.long)].sum(1) > 0
    return torch.nonzero(m).flatten().tolist()


def damped_step(H: Tensor, g: Tensor, damping: float, prior: Optional[Tensor] = None) -> Tensor:
    """The damped Gauss-Newton step `argmin_dq |J dq + r|^2 + (dq - prior)^T Lambda (dq - prior)`.

    `Lambda = damping (diag H + GN_FLOOR mean(diag H))`: Marquardt's term scales with each
    DOF's own curvature, which is ~0 for a DOF the joints cannot see (a head or a straight
    arm twisting about its own axis); the Levenberg floor keeps those steps ~0 (or at the
    prior) instead of noise divided by ~0. One formula for the per-frame stage targets and
    the per-leaf steps of `model.leaves`.

    Args:
        H: (B, D, D) `J^T J` (summed over the frames of a leaf, for leaves).
        g: (B, D) `J^T r`, r = current minus target joints.
        damping: the Levenberg-Marquardt factor (>= 0).
        prior: (B, D) what the damping pulls the step towards; None = zero.

    Returns:
        (B, D) float64 step.
    """
    H, g = H.double(), g.double()
    d = torch.diagonal(H, dim1=1, dim2=2)
    lam = damping * (d + GN_FLOOR * d.mean(1, keepdim=True)) + 1e-12
    rhs = -g
    if prior is not None:
        rhs = rhs + lam * prior.double()
    return torch.linalg.solve(H + torch.diag_embed(lam), rhs.unsqueeze(-1)).squeeze(-1)


# ----------------------------------------------------------------- objectives
class Objective:
    """What a stage regresses and how its output updates the state.

    Args:
        skeleton: the kinematic skeleton (FK and Jacobians go through it).
        feature_frame: "joint" (features indexed by each joint's world transform, Eq. 7)
            or "root" (by the root's rotation and the joint's position); see `frames`.
    """

    name: str = ""
    state_is_q: bool = True

    def __init__(self, skeleton: Skeleton, feature_frame: str = "joint") -> None:
        if feature_frame not in FEATURE_FRAMES:
            raise ValueError(f"feature_frame must be one of {FEATURE_FRAMES}, got {feature_frame!r}")
        self.skeleton = skeleton
        self.feature_frame = feature_frame

    def jacobi_scale(self, state: Tensor, bones: Tensor, dims: Tensor, chunk: int = 4096) -> Tensor:
        """Mean over the batch of diag(J^T J) on `dims`, for q states: (D,) float64."""
        acc = torch.zeros(dims.numel(), dtype=torch.float64)
        B = state.shape[0]
        buf = self._jacobian_buffer(state, chunk)
        for s in range(0, B, chunk):
            b = bones if bones.dim() == 1 else bones[s: s + chunk]
            q = state[s: s + chunk]
            jac = self.skeleton.jacobian(q, b, buf[: q.shape[0]])[:, :, dims]  # (b, 3J, D)
            acc += (jac.double() ** 2).sum((0, 1))
        return acc / max(B, 1)

    def _jacobian_buffer(self, state: Tensor, chunk: int) -> Tensor:
        """One (chunk, 3J, 38) Jacobian buffer that a chunked loop reuses (fresh pages cost
        as much as computing the entries)."""
        J = len(self.skeleton.joint_names)
        return torch.empty(min(chunk, state.shape[0]), 3 * J, state.shape[1], dtype=state.dtype)

    # state construction
    def init_state(self, q0: Tensor, bones: Tensor) -> Tensor:
        """State from an initial pose q0 (B, 38)."""
        return q0.clone()

    def star_state(self, q_star: Tensor, bones: Tensor) -> Tensor:
        """Ground-truth state from q* (B, 38)."""
        return q_star.clone()

    # geometry
    def joints(self, state: Tensor, bones: Tensor) -> Tensor:
        """Joint positions (B, J, 3) of a state."""
        return self.skeleton.joints(state, bones)

    def frames(self, state: Tensor, bones: Tensor) -> Tuple[Tensor, Tensor]:
        """Joint frames (R (B, J, 3, 3), p (B, J, 3)) that index the features
        (`root_feature_frames` for `feature_frame="root"`)."""
        R, p = self.skeleton.frames(state, bones)
        if self.feature_frame == "root":
            R = root_feature_frames(R, self.skeleton.joint_names.index("root"))
        return R, p

    def dims(self, group: str) -> List[int]:
        """Indices into the flat state that a stage of `group` regresses."""
        if group not in self.skeleton.groups:
            raise ValueError(f"unknown group {group!r}; expected one of {sorted(self.skeleton.groups)}")
        return list(self.skeleton.groups[group])

    # boosting
    def target(self, state: Tensor, state_star: Tensor, bones: Tensor, dims: Tensor,
               gt_joints: Optional[Tensor] = None) -> Tensor:
        """Regression target (B, D) for the stage's `dims`."""
        raise NotImplementedError

    def stage_joints(self, state: Tensor, state_star: Tensor, bones: Tensor, dims: Tensor,
                     gt_joints: Optional[Tensor] = None) -> Tensor:
        """Joints (B, J, 3) a stage of `dims` aims at (q states): those of Algorithm 1's
        `q^{s,*}`, the current pose with the stage's DOF set to their true values."""
        local = state.clone()
        local[:, dims] = state_star[:, dims].to(state.dtype)
        return self.skeleton.joints(local, bones)

    def apply(self, state: Tensor, dims: Tensor, step: Tensor) -> Tensor:
        """New state with `step` (B, D) added on `dims` (the caller scales by beta)."""
        flat = state.reshape(state.shape[0], -1).clone()
        flat[:, dims] += step.to(flat.dtype)
        return flat.reshape(state.shape)

    def loss(self, state: Tensor, gt_joints: Tensor, bones: Tensor) -> Tensor:
        """Eq. 2 per sample: sum over joints of ||J(state) - J*||^2, (B,)."""
        d = self.joints(state, bones) - gt_joints
        return (d * d).sum((1, 2))


class JointResidual(Objective):
    """Targets built from the joint residual of Eq. 3, `J(q) - J(q^{s,*})` (or `J(q*)`).

    The common part of `PoseGradient` and `GaussNewton`: which ground truth the
    residual is taken against.

    Args:
        skeleton: the skeleton.
        target: "full": the residual against the true joints `J(q*)` (Eq. 3 read
            literally); "stage": against `J(q with the stage's DOF set to q*)`, the
            stage's own ground truth `q^{s,*}` of Algorithm 1, line 3 (the other
            DOF keep their current values, so the target points at the true
            values of the stage's DOF instead of at a compromise that makes up for
            the parts later stages will fix).
        feature_frame: see `Objective`.
    """

    def __init__(self, skeleton: Skeleton, target: str = "full", feature_frame: str = "joint") -> None:
        super().__init__(skeleton, feature_frame)
        if target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
        self.target_mode = target

    def stage_joints(self, state: Tensor, state_star: Tensor, bones: Tensor, dims: Tensor,
                     gt_joints: Optional[Tensor] = None) -> Tensor:
        """What the target's residual is taken against: `q^{s,*}`'s joints for
        `target="stage"`, the true joints for "full"."""
        if self.target_mode == "stage":
            return super().stage_joints(state, state_star, bones, dims, gt_joints)
        return self.skeleton.joints(state_star, bones) if gt_joints is None else gt_joints


class PoseGradient(JointResidual):
    """The paper's negative pose gradient (Eq. 3) on the stage's DOF.

    Args:
        skeleton: the skeleton.
        precondition: "none" (Eq. 3 verbatim) or "jacobi" (divide each DOF's gradient
            by the batch mean of its `diag(J^T J)` entry: the same direction per DOF,
            comparable units across DOF).
        target: "full" or "stage" (`JointResidual`).
        feature_frame: see `Objective`.
    """

    name = "pose_gradient"

    def __init__(self, skeleton: Skeleton, precondition: str = "none", target: str = "full",
                 feature_frame: str = "joint") -> None:
        super().__init__(skeleton, target, feature_frame)
        if precondition not in PRECONDITIONERS:
            moved = " (the damped Gauss-Newton step is objective 'gauss_newton' now, GaussNewton)" \
                if precondition == "gauss_newton" else ""
            raise ValueError(f"precondition must be one of {PRECONDITIONERS}, got {precondition!r}{moved}")
        self.precondition = precondition

    def gradient(self, state: Tensor, bones: Tensor, gt_joints: Tensor) -> Tensor:
        """Full negative gradient -(dJ/dq)^T (J(q) - J*): (B, 38), via `jacobian_t`."""
        res = self.skeleton.joints(state, bones) - gt_joints
        return -self.skeleton.jacobian_t(state, bones, res)

    def target(self, state: Tensor, state_star: Tensor, bones: Tensor, dims: Tensor,
               gt_joints: Optional[Tensor] = None) -> Tensor:
        gt = self.stage_joints(state, state_star, bones, dims, gt_joints)
        g = self.gradient(state, bones, gt)[:, dims]
        if self.precondition == "jacobi":
            g = g / self.jacobi_scale(state, bones, dims).clamp_min(1e-8).to(g.dtype)
        return g


class GaussNewton(JointResidual):
    """Damped Gauss-Newton steps on the stage's DOF (Newton boosting; not the paper's Eq. 3).

    Per frame, solve `(H + damping (diag(H) + mean(diag H) I)) dq = -J_s^T r`,
    H = J_s^T J_s, on the stage's DOF (`damped_step`), `gn_iters` times from the pose
    the previous steps reached, and sum the steps: the target a perfect learner would
    need to land each frame on its stage's ground truth, Levenberg-Marquardt damped.

    Args:
        skeleton: the skeleton.
        target: "full" or "stage" (`JointResidual`).
        damping: the Levenberg-Marquardt factor.
        gn_iters: Gauss-Newton steps summed into the target (several follow the arc of
            a large rotation instead of its tangent).
        gn_prior: what the damping pulls each step towards: "zero" (Levenberg-Marquardt)
            or "truth" (the angle residual `q* - q` of the stage's DOF). They differ where
            the joints cannot see a DOF (a straight arm's twist): "zero" leaves it where it
            is, "truth" moves it to its true value, which the next joint's bend needs.
        feature_frame: see `Objective`.
    """

    name = "gauss_newton"

    def __init__(self, skeleton: Skeleton, target: str = "full", damping: float = 0.1, gn_iters: int = 1,
                 gn_prior: str = "zero", feature_frame: str = "joint") -> None:
        super().__init__(skeleton, target, feature_frame)
        if gn_prior not in GN_PRIORS:
            raise ValueError(f"gn_prior must be one of {GN_PRIORS}, got {gn_prior!r}")
        self.gn_prior = gn_prior
        if not damping >= 0:
            raise ValueError(f"damping must be >= 0, got {damping}")
        if isinstance(gn_iters, bool) or not isinstance(gn_iters, int) or gn_iters < 1:
            raise ValueError(f"gn_iters must be an integer >= 1, got {gn_iters!r}")
        self.damping = float(damping)
        self.gn_iters = gn_iters

    def step(self, state: Tensor, bones: Tensor, gt_joints: Tensor, dims: Tensor,
             chunk: int = 4096, prior: Optional[Tensor] = None) -> Tensor:
        """One damped Gauss-Newton step on `dims` per frame: (B, D), float64 solve.

        Args:
            state: (B, 38) poses. bones: (n_bones,) or (B, n_bones). gt_joints: (B, J, 3)
                joints the residual is taken against. dims: (D,) the stage's DOF.
            chunk: frames per Jacobian evaluation.
            prior: (B, D) step the damping term pulls towards (None: zero), i.e. the
                minimiser of `|J_s dq + r|^2 + (dq - prior)^T Lambda (dq - prior)`.
        """
        B = state.shape[0]
        out = torch.empty(B, dims.numel(), dtype=state.dtype)
        buf = self._jacobian_buffer(state, chunk)
        for s in range(0, B, chunk):
            b = bones if bones.dim() == 1 else bones[s: s + chunk]
            q = state[s: s + chunk]
            J, jac = self.skeleton.joints_and_jacobian(q, b, buf[: q.shape[0]])
            r = (J - gt_joints[s: s + chunk]).reshape(J.shape[0], -1, 1).double()
            Js = jac[:, :, dims].double()  # (b, 3J, D)
            H = Js.transpose(1, 2) @ Js
            g = (Js.transpose(1, 2) @ r).squeeze(-1)
            p = None if prior is None else prior[s: s + chunk]
            out[s: s + chunk] = damped_step(H, g, self.damping, p).to(state.dtype)
        return out

    def target(self, state: Tensor, state_star: Tensor, bones: Tensor, dims: Tensor,
               gt_joints: Optional[Tensor] = None) -> Tensor:
        gt = self.stage_joints(state, state_star, bones, dims, gt_joints)
        # several steps follow the arc of a large rotation instead of its tangent
        total = torch.zeros(state.shape[0], dims.numel(), dtype=state.dtype)
        for k in range(self.gn_iters):
            cur = state if k == 0 else self.apply(state, dims, total)
            prior = None
            if self.gn_prior == "truth":
                prior = EulerResidual.residual(cur, state_star, dims)
            total = total + self.step(cur, bones, gt, dims, prior=prior)
        return total


class EulerResidual(Objective):
    """Target `q* - q` on the stage's DOF, angles wrapped to (-pi, pi]."""

    name = "euler"

    def target(self, state: Tensor, state_star: Tensor, bones: Tensor, dims: Tensor,
               gt_joints: Optional[Tensor] = None) -> Tensor:
        return self.residual(state, state_star, dims)

    @staticmethod
    def residual(state: Tensor, state_star: Tensor, dims: Tensor) -> Tensor:
        """`q* - q` on `dims` (B, D), angles wrapped to (-pi, pi]."""
        d = (state_star.to(state.dtype) - state)[:, dims]
        rot = dims >= 3
        return torch.where(rot.unsqueeze(0), wrap_angle(d), d)


class JointPosition(Objective):
    """Sun et al.'s cascade on joint positions: no kinematic model.

    The state is `(B, J, 3)` joint positions; a stage of `group` regresses `J* - J` on
    the joints of `group_joints`:

    - "moved" (the default): every joint that the group's DOF move in the kinematic
      model, so the root and torso stages move every joint of the body (after one root
      stage a perfect learner leaves no error at all);
    - "own": only the joints the group's DOF set directly (`group_joints` of the
      skeleton and their children, the joints each group is judged on), the same
      hierarchy and budget as the angle objectives: the root stages place the pelvis,
      spine and hips, the torso stages the spine, head and shoulders, a limb stage its
      own limb.
    """

    name = "joint_position"
    state_is_q = False

    def __init__(self, skeleton: Skeleton, group_joints: str = "moved") -> None:
        super().__init__(skeleton)
        if group_joints not in JOINT_TARGETS:
            raise ValueError(f"group_joints must be one of {JOINT_TARGETS}, got {group_joints!r}")
        self.group_joints = group_joints

    def init_state(self, q0: Tensor, bones: Tensor) -> Tensor:
        return self.skeleton.joints(q0, bones)

    def star_state(self, q_star: Tensor, bones: Tensor) -> Tensor:
        return self.skeleton.joints(q_star, bones)

    def joints(self, state: Tensor, bones: Tensor) -> Tensor:
        return state

    def frames(self, state: Tensor, bones: Tensor) -> Tuple[Tensor, Tensor]:
        R = root_aligned_frame(state, self.skeleton)
        return R.unsqueeze(1).expand(-1, state.shape[1], -1, -1), state

    def dims(self, group: str) -> List[int]:
        dofs = super().dims(group)
        if self.group_joints == "own":
            own = set(self.skeleton.group_joints[group])
            parents = self.skeleton.parents.tolist()
            js = sorted(own | {c for c, p in enumerate(parents) if p in own})
        else:
            js = joints_moved_by(self.skeleton, dofs)
        return [3 * j + c for j in js for c in range(3)]

    def target(self, state: Tensor, state_star: Tensor, bones: Tensor, dims: Tensor,
               gt_joints: Optional[Tensor] = None) -> Tensor:
        gt = state_star if gt_joints is None else gt_joints
        return (gt - state).reshape(state.shape[0], -1)[:, dims]


def make_objective(name: str, skeleton: Skeleton, precondition: str = "none", target: str = "full",
                   damping: float = 0.1, gn_iters: int = 1, gn_prior: str = "zero",
                   feature_frame: str = "joint", group_joints: str = "moved") -> Objective:
    """The objective called `name` (one of `OBJECTIVES`).

    Args:
        name: "pose_gradient", "gauss_newton", "joint_position" or "euler".
        skeleton: the skeleton.
        precondition: pose_gradient only ("none" or "jacobi"); every other objective
            refuses anything but "none", which it ignores.
        target: pose_gradient and gauss_newton: "full" or "stage".
        damping, gn_iters, gn_prior: gauss_newton only.
        feature_frame: the angle objectives (joint_position always indexes by the
            root-aligned frame).
        group_joints: joint_position only.

    Raises:
        ValueError: an unknown name or a bad setting.
    """
    if name not in OBJECTIVES:
        raise ValueError(f"unknown objective {name!r}; expected one of {list(OBJECTIVES)}")
    if name == "pose_gradient":
        return PoseGradient(skeleton, precondition, target, feature_frame)
    if precondition != "none":
        # a precondition that silently does nothing would hide a misnamed objective
        raise ValueError(f"precondition applies to objective 'pose_gradient' only; got {precondition!r} with "
                         f"objective {name!r}")
    if name == "gauss_newton":
        return GaussNewton(skeleton, target, damping, gn_iters, gn_prior, feature_frame)
    if name == "euler":
        return EulerResidual(skeleton, feature_frame)
    return JointPosition(skeleton, group_joints)


def step_loss(objective: Objective, state: Tensor, dims: Tensor, direction: Tensor, gt_joints: Tensor,
              bones: Tensor, chunk: int = 65536) -> Callable[[float], float]:
    """The 1-D function of Eq. 4: beta -> sum_i ||J(state_i + beta g_i) - J*_i||^2 (float64 sum)."""

    def f(beta: float) -> float:
        total = 0.0
        B = state.shape[0]
        for s in range(0, B, chunk):
            b = bones if bones.dim() == 1 else bones[s: s + chunk]
            st = objective.apply(state[s: s + chunk], dims, beta * direction[s: s + chunk])
            total += exact_sum(objective.loss(st, gt_joints[s: s + chunk], b))
        return total

    return f
