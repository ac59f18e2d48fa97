"""Tests of cascade_torch.mocap.retarget: self-consistency on our own skeleton, real clips."""

import numpy as np
import pytest
import torch

from cascade_torch import mocap
from cascade_torch.mocap import Motion
from cascade_torch.mocap.retarget import RetargetError, detect_map, retarget
from cascade_torch.skeleton.definition import Skeleton

DATA = mocap.default_data_dir()
needs_data = pytest.mark.skipif(
    DATA is None, reason="shared mocap data not found: set CASCADE_MOCAP_DIR or provide <repo>/../shared/data"
)


def _own_motion(sk: Skeleton, q: torch.Tensor, bones: torch.Tensor) -> Motion:
    """A Motion whose source skeleton is ours, sampled from known joint coordinates."""
    R, p = sk.frames(q.double(), bones.double())
    parents = sk.parents.tolist()
    off = sk.offsets(bones.double())[0].numpy()
    return Motion(
        fps=30.0, joint_names=list(sk.joint_names), parents=parents, positions=p.numpy(),
        rotations=R.numpy(), offsets=off, end_sites=[sk.joint_names.index(n) for n in sk.end_sites],
        source="<own skeleton>", unit_scale=1.0,
    )


def _smooth_poses(sk: Skeleton, n: int) -> torch.Tensor:
    """A smooth random trajectory well inside the joint limits."""
    g = torch.Generator().manual_seed(0)
    lim = sk.limits.float()
    mid, half = lim.mean(1), 0.5 * (lim[:, 1] - lim[:, 0])
    t = torch.linspace(0, 1, n)[:, None]
    phase = torch.rand(1, 38, generator=g) * 6.28
    q = mid + 0.4 * half * torch.sin(6.28 * t + phase)
    q[:, 0:3] = torch.tensor([0.1, -0.9, 3.0]) + 0.2 * torch.sin(6.28 * t + phase[:, :3])
    q[:, 3:6] = 0.3 * torch.sin(6.28 * t + phase[:, 3:6])
    return q


def test_recovers_directions_of_own_skeleton() -> None:
    sk = Skeleton.default()
    bones = sk.default_bones()
    q = _smooth_poses(sk, 120)
    identity = {n: n for n in sk.joint_names}
    res = retarget(_own_motion(sk, q, bones), sk, joint_map=identity)
    assert res.q.shape == (120, 38)
    assert np.median(res.direction_error_deg) < 0.5
    assert np.percentile(res.direction_error_deg, 95) < 3.0
    # bone lengths are measured from the source
    assert np.allclose(res.bones[:12], bones[:12].numpy(), atol=2e-3)
    lim = sk.limits.numpy()
    assert np.all(res.q[:, 6:] >= lim[6:, 0] - 1e-5) and np.all(res.q[:, 6:] <= lim[6:, 1] + 1e-5)


def test_unknown_skeleton_needs_a_map() -> None:
    sk = Skeleton.default()
    m = _own_motion(sk, torch.zeros(2, 38), sk.default_bones())
    m.joint_names = [f"j{i}" for i in range(len(m.joint_names))]
    with pytest.raises(RetargetError, match="no built-in joint map"):
        detect_map(m)
    with pytest.raises(RetargetError, match="unknown joints"):
        retarget(m, sk, joint_map={n: n for n in sk.joint_names})


@needs_data
@pytest.mark.parametrize("rel", ["cmu/01/01_01.amc", "cmu_bvh/131_03.bvh", "bandai1/dataset-1_kick_normal_001.bvh"])
def test_real_clips_follow_the_source(rel: str) -> None:
    sk = Skeleton.default()
    motion = mocap.load(DATA / rel).resample(30.0)
    res = retarget(motion, sk)
    err = res.direction_error_deg
    assert np.median(err) <= 3.0 and np.percentile(err, 95) <= 10.0, (np.median(err), np.percentile(err, 95))
    # feet on the floor where the source's are: lowest foot point heights agree per frame
    P = sk.joints(torch.as_tensor(res.q), torch.as_tensor(res.bones)).numpy()
    feet = [sk.joint_names.index(n) for n in ("lfoot", "ltoes", "ltoes_end", "rfoot", "rtoes", "rtoes_end")]
    from cascade_torch.mocap.retarget import source_points

    S = source_points(motion, res.joint_map, sk.joint_names)
    assert np.abs(P[:, feet, 1].max(1) - S[:, feet, 1].max(1)).max() < 1e-4
    # a body of human size: rest-pose height from head top to toes
    rest = sk.joints(torch.zeros(1, 38), torch.as_tensor(res.bones))[0]
    assert 1.4 < float(rest[:, 1].max() - rest[:, 1].min()) < 2.0
