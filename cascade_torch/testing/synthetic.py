"""A model of the paper's size with random forests, for timing without training data."""

from typing import Any, Dict, Optional

import torch


def synthetic_model(root_stages: int = 5, torso_stages: int = 10, limb_stages: int = 5, n_trees: int = 16,
                    max_depth: int = 15, n_features: int = 400, n_samples: int = 20000, seed: int = 0,
                    n_jobs: int = 1, objective: Optional[str] = None, reuse: bool = True, step_scale: float = 0.02,
                    feature_mode: str = "depth_difference"):
    """A cascade of the requested size whose forests are fitted to random targets.

    For timing and for tests of the runtime only: its estimates mean nothing. The
    stages have the real structure (groups, DOF, Eq. 8 feature specs, FlatForests of
    `n_trees` trees of depth `max_depth` grown on `n_samples` samples of synthetic
    depth-difference features: mostly small, some +-97.5 m probe-off-body values), so
    op counts, tree sizes and memory match a trained model of that size. With
    `reuse`, stages with the same output size share one fitted forest (faster to build);
    `step_scale` sets the size of the leaf values (radians / metres); `feature_mode` is the
    stages' feature definition (see `features.combine_probes`); `objective` is the name its
    header records (None: the package default of conf/model/cascade.yaml).

    Returns:
        `CascadedPoseRegressor` (Kinect v2 camera).
    """
    import numpy as np

    from ..camera.pinhole import Camera
    from ..learners.forest import fit_forest
    from ..model.cascade import CascadeConfig, CascadedPoseRegressor, Stage
    from ..model.features import sample_features
    from ..skeleton.definition import Skeleton

    skel = Skeleton.default()
    # The light initialisation (stride 4, 256 points) every timing of the synthetic model was made with.
    named = {} if objective is None else {"objective": objective}
    cfg = CascadeConfig(root_stages=root_stages, torso_stages=torso_stages, limb_stages=limb_stages,
                        n_features=n_features, seed=seed, init_bandwidth=0.1, init_stride=4, init_points=256, **named)
    init = {"bandwidth": cfg.init_bandwidth, "iters": cfg.init_iters, "stride": cfg.init_stride,
            "n_points": cfg.init_points}
    model = CascadedPoseRegressor(Camera.kinect_v2(), cfg.objective, skel, init=init,
                                  config=dict(cfg.to_dict(), synthetic="random forests for timing only"))
    rng = np.random.default_rng(seed)
    cache: Dict[int, Any] = {}
    for i, g in enumerate(cfg.stage_groups()):
        dofs = skel.groups[g]
        D = len(dofs)
        if D not in cache or not reuse:
            X = rng.normal(0.0, 0.05, size=(n_samples, n_features)).astype(np.float32)
            off = rng.random((n_samples, n_features)) < 0.2
            X[off] = np.float32(97.5) * np.sign(rng.normal(size=int(off.sum()))).astype(np.float32)
            W = rng.normal(size=(n_features, D)).astype(np.float32) / np.sqrt(n_features)
            Y = (np.tanh(X * 5.0) @ W + 0.1 * rng.normal(size=(n_samples, D))).astype(np.float32) * step_scale
            cache[D] = fit_forest(X, Y, n_trees=n_trees, max_depth=max_depth, max_features=0.3, n_jobs=n_jobs,
                                  seed=seed + i)
        spec = sample_features(skel, g, n_features, generator=torch.Generator().manual_seed(seed * 1000 + i))
        model.stages.append(Stage(g, torch.tensor(dofs), spec, cache[D], 0.5, feature_mode=feature_mode))
    return model.eval()
