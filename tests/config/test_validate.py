"""Start-up validation: bad values fail before any work, with the config key in the message."""

import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from cascade_torch.config.validate import validate_evaluate_config, validate_train_config
from cascade_torch.config.constraints import ConfigError
from cascade_torch.skeleton.definition import skeleton_signature
from cascade_torch.mocap import default_data_dir

CONF = str(Path(__file__).resolve().parents[2] / "conf")


def _train_cfg(tmp_path, *overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("train", overrides=[f"paths.root_dir={tmp_path}", f"paths.output_dir={tmp_path}/run",
                                           "+exp=quick", *overrides])


def _eval_cfg(tmp_path, *overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("evaluate", overrides=[f"paths.root_dir={tmp_path}", f"paths.output_dir={tmp_path}/ev",
                                              *overrides])


def _compose_exp(tmp_path, exp):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("train", overrides=[f"paths.root_dir={tmp_path}", f"paths.output_dir={tmp_path}/r",
                                           f"+exp={exp}"])


def test_the_quick_experiment_composes_and_validates(tmp_path):
    cfg = _compose_exp(tmp_path, "quick")
    assert validate_train_config(cfg) is None
    assert cfg.data.source.kind == "procedural"


@pytest.mark.skipif(default_data_dir() is None,
                    reason="shared mocap data not found: set CASCADE_MOCAP_DIR or provide <repo>/../shared/data")
def test_the_mocap_experiments_compose_and_validate(tmp_path):
    for exp in ("mocap20k", "depth15", "no_kinematic", "euler"):
        cfg = _compose_exp(tmp_path, exp)
        assert validate_train_config(cfg) is None
    assert cfg.model.cascade.objective == "euler" and cfg.learner.max_depth == 15
    assert (cfg.model.cascade.root_stages, cfg.model.cascade.torso_stages, cfg.model.cascade.limb_stages) == (5, 10, 5)
    assert cfg.data.max_frames == 200000 and cfg.model.cascade.probe_radius == pytest.approx(0.1)


@pytest.mark.skipif(default_data_dir() is None,
                    reason="shared mocap data not found: set CASCADE_MOCAP_DIR or provide <repo>/../shared/data")
def test_the_two_view_experiment_uses_bootstrapped_extra_trees(tmp_path):
    cfg = _compose_exp(tmp_path, "mocap2v")
    assert validate_train_config(cfg) is None
    # out-of-bag state updates (the default) need bootstrap samples
    assert cfg.learner.kind == "extra" and cfg.learner.bootstrap is True
    assert cfg.model.cascade.state_update == "oob"
    assert cfg.data.views_per_pose == 2 and cfg.learner.max_depth == 12 and cfg.learner.n_trees == 16
    # the experiment back-fits; the package's default does not
    assert cfg.trainer.callbacks.backfit.enabled is True


@pytest.mark.parametrize("override, key", [
    ("learner.max_depth=-3", "learner.max_depth"),
    ("learner.n_trees=0", "learner.n_trees"),
    ("learner.kind=bagged", "learner.kind"),
    ("learner.max_features=1.5", "learner.max_features"),
    ("model.cascade.objective=quaternion", "model.cascade.objective"),
    ("model.cascade.probe_radius=-0.1", "model.cascade.probe_radius"),
    ("model.cascade.unary_fraction=2", "model.cascade.unary_fraction"),
    ("model.cascade.torso_stages=-1", "model.cascade.torso_stages"),
    ("model.cascade.n_features=0", "model.cascade.n_features"),
    ("seed=-1", "seed"),
    ("data.max_frames=0", "data.max_frames"),
    ("data.protocol=by_subject", "data.protocol"),
    ("camera.fx=-5", "camera.fx"),
    ("trainer.max_stages=-2", "trainer.max_stages"),
    ("learner.kind=extra model.cascade.state_update=oob", "model.cascade.state_update"),
    ("learner=soft model.cascade.state_update=oob", "model.cascade.state_update"),
    ("learner=soft learner.max_samples=0.5", "learner.max_samples"),
    ("trainer.callbacks.early_stopping.patience=0", "trainer.callbacks.early_stopping.patience"),
])
def test_bad_values_name_their_key(tmp_path, override, key):
    cfg = _train_cfg(tmp_path, *override.split())
    with pytest.raises(ConfigError) as e:
        validate_train_config(cfg)
    assert e.value.key == key and str(e.value).startswith(key)


def test_soft_trees_with_out_of_bag_updates_need_their_bootstrap(tmp_path):
    cfg = _train_cfg(tmp_path, "learner=soft", "model.cascade.state_update=oob")
    with pytest.raises(ConfigError, match="learner.bootstrap=true"):
        validate_train_config(cfg)
    cfg = _train_cfg(tmp_path, "learner=soft", "learner.bootstrap=true", "learner.max_samples=0.8",
                     "model.cascade.state_update=oob")
    assert validate_train_config(cfg) is None


def test_all_stage_counts_zero_is_refused(tmp_path):
    cfg = _train_cfg(tmp_path, "model.cascade.root_stages=0", "model.cascade.torso_stages=0",
                     "model.cascade.limb_stages=0")
    with pytest.raises(ConfigError, match="root_stages"):
        validate_train_config(cfg)


def test_missing_data_folders_are_refused(tmp_path):
    cfg = _train_cfg(tmp_path, f"data.path={tmp_path}/nowhere")
    with pytest.raises(ConfigError, match="data.path: the dataset folder .* does not exist"):
        validate_train_config(cfg)
    (tmp_path / "empty").mkdir()
    cfg = _train_cfg(tmp_path, f"data.path={tmp_path}/empty")
    with pytest.raises(ConfigError, match="data.path: .* is not a finished dataset"):
        validate_train_config(cfg)
    cfg = _train_cfg(tmp_path, "data=shared_mocap", f"data.source.root={tmp_path}/no_mocap")
    with pytest.raises(ConfigError, match="data.source.root: the mocap folder .* does not exist"):
        validate_train_config(cfg)
    (tmp_path / "mocap").mkdir()
    cfg = _train_cfg(tmp_path, "data=shared_mocap", f"data.source.root={tmp_path}/mocap")
    with pytest.raises(ConfigError, match="data.source.paths: .*cmu.* does not exist"):
        validate_train_config(cfg)


def test_trainer_checkpoint_of_another_skeleton_is_refused(tmp_path):
    from cascade_torch.io.checkpoint import CHECKPOINT_FORMAT

    sig = skeleton_signature()
    sig["dof_names"] = sig["dof_names"][:-1]
    ck = tmp_path / "other.ckpt"
    torch.save({"format": CHECKPOINT_FORMAT, "skeleton": sig, "stages_done": 0, "module": {}}, ck)
    cfg = _train_cfg(tmp_path, f"ckpt_path={ck}")
    with pytest.raises(ConfigError, match="ckpt_path: .*another skeleton"):
        validate_train_config(cfg)
    cfg = _train_cfg(tmp_path, f"ckpt_path={tmp_path}/missing.ckpt")
    with pytest.raises(ConfigError, match="ckpt_path: .*does not exist"):
        validate_train_config(cfg)


def _tiny_model():
    from cascade_torch.camera.pinhole import Camera
    from cascade_torch.model.cascade import CascadedPoseRegressor

    return CascadedPoseRegressor(Camera(64, 53, 45.7, 45.7, 31.5, 26.0))


def test_model_file_of_another_skeleton_is_refused_by_evaluate(tmp_path):
    from safetensors import safe_open
    from safetensors.torch import save_file

    good = tmp_path / "model.safetensors"
    _tiny_model().save(good)
    assert validate_evaluate_config(_eval_cfg(tmp_path, f"checkpoint={good}")) is not None
    with safe_open(str(good), framework="pt") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    header = json.loads(meta["cascade_torch"])
    header["skeleton"]["joint_names"] = header["skeleton"]["joint_names"][:-1]
    # a sound file of another skeleton: its checksum matches its (changed) header
    from cascade_torch.io.integrity import tensors_sha256
    from cascade_torch.model.cascade import CHECKSUM_KEY, _canonical_header
    header[CHECKSUM_KEY] = tensors_sha256(tensors, _canonical_header(header))
    bad = tmp_path / "other.safetensors"
    save_file(tensors, str(bad), metadata={"cascade_torch": json.dumps(header)})
    with pytest.raises(ConfigError, match="checkpoint: .*another skeleton"):
        validate_evaluate_config(_eval_cfg(tmp_path, f"checkpoint={bad}"))
    with pytest.raises(ConfigError, match="checkpoint: .*does not exist"):
        validate_evaluate_config(_eval_cfg(tmp_path, f"checkpoint={tmp_path}/none.safetensors"))
    with pytest.raises(ConfigError, match="split"):
        validate_evaluate_config(_eval_cfg(tmp_path, f"checkpoint={good}", "split=holdout"))


def test_unresolvable_config_names_the_key(tmp_path):
    cfg = _train_cfg(tmp_path)
    OmegaConf.set_struct(cfg, False)
    cfg.learner.n_trees = "${does_not_exist}"
    with pytest.raises(ConfigError, match="n_trees"):
        validate_train_config(cfg)


def test_configs_of_runs_made_before_the_folders_name_todays_classes():
    from hydra.utils import instantiate

    from cascade_torch.config import LEGACY_TARGETS, migrate_targets

    old = OmegaConf.create({"camera": {"_target_": "cascade_torch.camera.Camera", "width": 64, "height": 53,
                                       "fx": 45.7, "fy": 45.7, "cx": 31.5, "cy": 26.0},
                            "body": {"_target_": "cascade_torch.body.BodySampler", "seed": 0},
                            "trainer": {"callbacks": [{"_target_": "cascade_torch.trainer.ProgressBar"}]}})
    new = migrate_targets(old)
    assert new.body._target_ == "cascade_torch.skeleton.body.BodySampler"
    assert new.trainer.callbacks[0]._target_ == "cascade_torch.training.callbacks.ProgressBar"
    assert type(instantiate(new.camera)).__name__ == "Camera"
    assert type(instantiate(new.body)).__name__ == "BodySampler"
    for target in LEGACY_TARGETS.values():  # every new path resolves
        module, _, name = target.rpartition(".")
        assert hasattr(__import__(module, fromlist=[name]), name), target


@pytest.mark.skipif(default_data_dir() is None,
                    reason="shared mocap data not found: set CASCADE_MOCAP_DIR or provide <repo>/../shared/data")
def test_the_real_camera_experiment_is_mocap2v_with_noise_and_truncated_views(tmp_path):
    cfg, base = _compose_exp(tmp_path, "realcam"), _compose_exp(tmp_path, "mocap2v")
    assert validate_train_config(cfg) is None
    assert cfg.data.noise["_target_"].endswith("KinectNoise") and cfg.data.truncate == 0.5
    # mocap2v keeps exact depth and whole views; everything else is the same
    assert base.data.noise is None and base.data.truncate is None
    assert cfg.learner == base.learner and cfg.model == base.model and cfg.camera == base.camera
