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
