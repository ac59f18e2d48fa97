"""One source of defaults (conf/) and one constraint table per component."""

import json

import pytest
import torch

from cascade_torch.config.constraints import (CASCADE, DATA, FOREST, ConfigError, Int, Options, Real, check,
                                              check_value, describe)
from cascade_torch.config.defaults import cascade_defaults, data_defaults, learner_defaults


def test_python_defaults_are_the_yaml_defaults():
    from cascade_torch.learners.forest import ForestLearner
    from cascade_torch.model.cascade import CascadeConfig

    assert CascadeConfig().to_dict() == {**cascade_defaults(), "init_noise": tuple(cascade_defaults()["init_noise"]),
                                         "limb_probe_scale": tuple(cascade_defaults()["limb_probe_scale"])}
    f = ForestLearner()
    assert {k: getattr(f, k) for k in learner_defaults("forest")} == learner_defaults("forest")
    assert (f.max_features, f.min_samples_leaf, CascadeConfig().state_update) == (0.3, 5, "oob")


def test_every_field_has_a_yaml_default_and_a_constraint():
    import dataclasses

    from cascade_torch.learners.forest import ForestLearner
    from cascade_torch.model.cascade import CascadeConfig

    assert {f.name for f in dataclasses.fields(CascadeConfig)} == set(cascade_defaults()) == set(CASCADE)
    assert {f.name for f in dataclasses.fields(ForestLearner)} == set(learner_defaults("forest")) <= set(FOREST)
    assert set(data_defaults()) >= {k.split(".")[0] for k in DATA} - {"protocol"} | {"protocol"}


def test_one_message_form_naming_the_key():
    with pytest.raises(ConfigError) as e:
        check_value("learner.n_trees", 0, (Int(1),))
    assert e.value.key == "learner.n_trees" and str(e.value) == "learner.n_trees: expected an integer >= 1, got 0"
    assert describe((Real(0.0, 0.5, "right", fraction=True), Int(1), None)) == \
        "a fraction in (0, 0.5], an integer >= 1 or null"
    assert describe((Options(("a", "b")),)) == "one of ['a', 'b']"
    with pytest.raises(ConfigError, match="model.cascade.probe_radius: expected a number in \\(0, 5\\] metres"):
        check(CASCADE, {"probe_radius": 0.0}, "model.cascade")
    check(CASCADE, cascade_defaults())
    with pytest.raises(ConfigError, match="missing"):
        check({"x": (Int(),)}, {}, required=True)
    # bools are not integers, NumPy scalars are
    import numpy as np

    with pytest.raises(ConfigError):
        check_value("n", True, (Int(0),))
    assert check_value("n", np.int64(3), (Int(0),)) == 3


def test_the_same_table_checks_every_component():
    from cascade_torch.baselines.body_parts import BodyPartsError, sample_offsets
    from cascade_torch.learners.forest import ForestLearner
    from cascade_torch.ops.trees import ForestError
    from cascade_torch.model.cascade import CascadeConfig

    with pytest.raises(ConfigError, match="CascadeConfig.init_points: expected an integer >= 1, got 0"):
        CascadeConfig(init_points=0)
    with pytest.raises(ForestError, match="^min_samples_leaf: expected an integer >= 1 or a fraction in \\(0, 0.5\\]"):
        ForestLearner(min_samples_leaf=0)
    with pytest.raises(ForestError, match="max_samples"):
        ForestLearner(kind="extra", max_samples=0.5)  # needs a bootstrap
    with pytest.raises(BodyPartsError, match="^radius: expected a number > 0 pixel-metres, got -1"):
        sample_offsets(4, -1.0)


def test_old_headers_migrate_to_the_values_of_their_time(tmp_path):
    from safetensors import safe_open

    from cascade_torch.camera.pinhole import Camera
    from cascade_torch.model.cascade import HEADER_V1_MIGRATION, CascadedPoseRegressor, migrate_header

    m = CascadedPoseRegressor(Camera(64, 53, 45.7, 45.7, 31.5, 26.0))
    assert m.init_stride == cascade_defaults()["init_stride"] and m.feature_frame == cascade_defaults()["feature_frame"]
    m.save(tmp_path / "m.safetensors")
    with safe_open(str(tmp_path / "m.safetensors"), framework="pt") as f:
        h, t = json.loads(f.metadata()["cascade_torch"]), {k: f.get_tensor(k) for k in f.keys()}
    h["config"] = {}
    h["stages"] = [{"index": 0}]
    out = migrate_header(h)
    assert out["config"]["feature_frame"] == HEADER_V1_MIGRATION["config.feature_frame"] == "joint"
    assert out["stages"][0]["feature_mode"] == "depth_difference" and out["stages"][0]["feature_clip"] == 0.5
    assert h["config"] == {}  # a copy
    h["stages"] = []
    old = CascadedPoseRegressor.from_parts(h, t)
    d = torch.full((1, 53, 64), 2.0)
    assert torch.equal(old(d)[0], m(d)[0])


def test_resume_of_a_run_checkpointed_before_keys_were_added():
    from cascade_torch.training.train import ADDED_KEYS, _config_diff

    new = {"model": {"cascade": {"feature_mode": "relative", "n_features": 3}}, "learner": {"block_depth": None}}
    assert _config_diff({"model": {"cascade": {"n_features": 3}}, "learner": {}}, new) == []
    assert _config_diff({"model": {"cascade": {"n_features": 3, "feature_mode": "depth_difference"}}}, new) == \
        ["model.cascade.feature_mode"]
    assert "model.cascade.feature_mode" in ADDED_KEYS


# ------------------------------------------------------------- the gauss_newton objective
def test_the_objective_names_and_where_precondition_applies():
    from cascade_torch.config.validate import check_cascade
    from cascade_torch.model.cascade import CascadeConfig

    assert CASCADE["objective"][0].choices == ("pose_gradient", "gauss_newton", "joint_position", "euler")
    assert CASCADE["precondition"][0].choices == ("none", "jacobi")
    assert cascade_defaults()["objective"] == "gauss_newton" and cascade_defaults()["precondition"] == "none"
    for precondition in ("none", "jacobi"):  # Eq. 3 verbatim and its diagonal scaling
        assert CascadeConfig(objective="pose_gradient", precondition=precondition).precondition == precondition
    # the old spelling of the damped Gauss-Newton target says what to write instead
    with pytest.raises(ConfigError, match=r"^CascadeConfig\.precondition: expected one of \['none', 'jacobi'\], "
                                          r"got 'gauss_newton'; .*use objective=gauss_newton"):
        CascadeConfig(objective="pose_gradient", precondition="gauss_newton")
    with pytest.raises(ConfigError, match=r"^model\.cascade\.precondition: .*use objective=gauss_newton"):
        check_cascade({"model": {"cascade": {"objective": "pose_gradient", "precondition": "gauss_newton"}}})
    # a precondition no objective but pose_gradient reads is refused, not ignored
    for objective in ("gauss_newton", "euler", "joint_position"):
        with pytest.raises(ConfigError, match=f"^CascadeConfig.precondition: 'jacobi' scales objective=pose_gradient"
                                              f"'s gradient only, got objective={objective}; set precondition=none"):
            CascadeConfig(objective=objective, precondition="jacobi")


def _write_with_header(path, header, tensors) -> None:
    """A model file as `save` writes it, with `header` (checksum included) as given."""
    from safetensors.torch import save_file

    from cascade_torch.io.integrity import tensors_sha256
    from cascade_torch.model.cascade import CHECKSUM_KEY, _canonical_header

    header = {k: v for k, v in header.items() if k != CHECKSUM_KEY}
    header[CHECKSUM_KEY] = tensors_sha256(tensors, _canonical_header(header))
    save_file(tensors, str(path), metadata={"cascade_torch": json.dumps(header)})


def test_an_old_pose_gradient_gauss_newton_file_loads_as_gauss_newton_and_predicts_the_same(tmp_path):
    from safetensors import safe_open

    from cascade_torch.model.cascade import CascadedPoseRegressor, migrate_header, migrate_objective
    from cascade_torch.testing.synthetic import synthetic_model

    m = synthetic_model(1, 1, 1, n_trees=2, max_depth=4, n_features=16, n_samples=200, seed=7, step_scale=0.3)
    assert m.objective == "gauss_newton" and m.config_dict["precondition"] == "none"
    m.save(tmp_path / "new.safetensors")
    with safe_open(str(tmp_path / "new.safetensors"), framework="pt") as f:
        h, t = json.loads(f.metadata()["cascade_torch"]), {k: f.get_tensor(k) for k in f.keys()}
    depth = torch.full((2, m.height, m.width), 4.0)
    depth[:, 60:380, 200:320] = 2.5
    q, J = m(depth)
    assert not torch.equal(q, m.initial(depth)[0])  # the stages move the pose

    # as the code before `gauss_newton` had its name wrote the package default
    old = {**h, "objective": "pose_gradient",
           "config": {**h["config"], "objective": "pose_gradient", "precondition": "gauss_newton"}}
    _write_with_header(tmp_path / "old.safetensors", old, t)
    loaded = CascadedPoseRegressor.load(tmp_path / "old.safetensors")  # the checksum of the file as written
    assert loaded.objective == "gauss_newton"
    assert (loaded.config_dict["objective"], loaded.config_dict["precondition"]) == ("gauss_newton", "none")
    q2, J2 = loaded(depth)
    assert torch.equal(q2, q) and torch.equal(J2, J)
    assert loaded.header()["objective"] == "gauss_newton"  # saved again: today's name
    assert old["objective"] == "pose_gradient" and migrate_header(old) is not old  # a copy

    # pose_gradient with "none" or "jacobi" was Eq. 3 then and is now; other objectives never read precondition
    for objective, precondition, want in (("pose_gradient", "none", ("pose_gradient", "none")),
                                          ("pose_gradient", "jacobi", ("pose_gradient", "jacobi")),
                                          ("euler", "gauss_newton", ("euler", "none")),
                                          ("joint_position", "jacobi", ("joint_position", "none")),
                                          ("gauss_newton", "none", ("gauss_newton", "none"))):
        out = migrate_header({**h, "objective": objective,
                              "config": {**h["config"], "objective": objective, "precondition": precondition}})
        assert (out["objective"], out["config"]["objective"], out["config"]["precondition"]) == (want[0], *want)
    assert migrate_objective({"n_features": 3}) == {"n_features": 3}  # nothing to rename


def test_resume_of_a_run_checkpointed_as_pose_gradient_gauss_newton():
    from cascade_torch.training.train import _config_diff

    old = {"model": {"cascade": {"objective": "pose_gradient", "precondition": "gauss_newton", "gn_iters": 5}}}
    new = {"model": {"cascade": {"objective": "gauss_newton", "precondition": "none", "gn_iters": 5}}}
    assert _config_diff(old, new) == []
    eq3 = {"model": {"cascade": {"objective": "pose_gradient", "precondition": "none", "gn_iters": 5}}}
    assert _config_diff(old, eq3) == ["model.cascade.objective"]  # Eq. 3 is another computation
