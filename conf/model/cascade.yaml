# The cascaded pose regressor of the paper (cascade_torch.model.cascade.CascadeConfig):
# objective, stage counts (from the model/stages group: root, torso, per limb),
# features per stage, probe radius of Eq. 8, unary share, initialisation.
defaults:
  - _self_
  - stages: s5_10_5

cascade:
  _target_: cascade_torch.model.cascade.CascadeConfig
  # gauss_newton (damped Gauss-Newton steps towards the stage's joints: measured best of
  # the joint-error targets; called pose_gradient with precondition gauss_newton before),
  # pose_gradient (the paper's Eq. 3 gradient), joint_position (Sun et al. 2015: no
  # kinematic model) or euler (angle residual q* - q).
  objective: gauss_newton
  # Whole-body stages (all 38 DOF, probes around every joint) between the torso and the
  # limb stages: limbs then start from a pose the whole-body features moved, not from the
  # initial pose, around which a limb's probes cannot see it raised. The body_stages of
  # the stage presets come after the limbs.
  lead_body_stages: 0
  # Features sampled per stage (Eq. 6-7); 50 % unary by default.
  n_features: 400
  # The limbs' probe-ball radius of Eq. 8, metres (paper: 100 mm); root and torso scale it up.
  probe_radius: 0.1
  # Factors on probe_radius for the limb stages of the first rounds (the last one for
  # later rounds; [] = 1 everywhere, the paper): limbs start at the mean pose, and probes
  # around a hanging arm never see a raised one.
  limb_probe_scale: []
  # How a probe's canonical offset reaches the camera frame (angle objectives): "joint"
  # (the joint's world transform, Eq. 7) or "root" (the root's rotation at the joint's
  # position, as joint_position's root-aligned frame). Measured on +exp=mocap2v
  # (gauss_newton, gn_prior=truth, gn_damping=0.1): root 5.47 cm against joint 4.90 cm
  # validation error after 29 of 35 stages.
  feature_frame: joint
  unary_fraction: 0.5
  # joint_position only: the joints a stage regresses: "moved" (every joint its group's
  # DOF move, so root and torso stages move the whole body) or "own" (only the joints
  # the group sets directly: the angle objectives' hierarchy and budget).
  group_joints: moved
  # Probe depth relative to the probe ("relative", model.features.combine_probes) or the
  # paper's difference of two probe depths ("depth_difference", Eq. 6); relative features
  # are clamped to +-feature_clip metres.
  feature_mode: relative
  feature_clip: 0.5
  # pose_gradient only: "none" (the raw gradient of Eq. 3, the paper verbatim) or "jacobi"
  # (each DOF's gradient divided by the batch mean of its diag(J^T J)); other objectives
  # need "none".
  precondition: none
  # gauss_newton: damped Gauss-Newton steps summed into each target and their
  # Levenberg-Marquardt damping (measured on the shared mocap at 2/3/2 stages: 5 steps at
  # 0.01 beat 1 at 0.1); gn_damping also damps the leaf steps of leaf_fit=joint.
  gn_iters: 5
  gn_damping: 0.01
  # What gauss_newton's damping pulls towards: "zero" (Levenberg-Marquardt) or "truth" (q* - q of
  # the stage's DOF, which fixes the twists the joints cannot see, e.g. of a straight arm).
  gn_prior: zero
  # Ground truth of the gauss_newton and pose_gradient targets: "stage" (the stage's own q^{s,*} of
  # Algorithm 1, line 3) or "full"; the line search minimises Eq. 4 against the true
  # joints ("full": the training loss never increases) or the stage's ground truth ("stage").
  target: stage
  line_search_loss: full
  # "joint_metric": scale each target column by how far a unit of its DOF moves the
  # joints before fitting (measured: 12.3 -> 10.9 cm gauss_newton, 8.0 cm euler on the
  # shared mocap at 2/3/2 stages); "none": raw units, the paper verbatim.
  target_weight: joint_metric
  # "oob": move the training poses with out-of-bag predictions (what the forest does on
  # unseen frames), or "in_sample" (Algorithm 1 verbatim). Measured on the shared mocap
  # (16 trees of depth 12): 8.7 -> 5.7 cm validation error (euler). Small forests of
  # few trees (exp/quick) do better in_sample: their out-of-bag means are too noisy.
  state_update: oob
  # "target": each forest leaf holds the mean stage target of its frames (what the forest
  # fits); "joint": each leaf is refitted as the damped Gauss-Newton step that lowers its
  # frames' joint error together (Newton boosting leaves on the forest's partition,
  # cascade_torch/model/leaves.py; angle objectives with a forest), leaf_iters times.
  leaf_fit: target
  leaf_iters: 2
  # Frames the learner is fitted on per stage (seeded subset; line search uses all); null = all.
  max_train_samples: null
  line_search_beta0: 1.0
  line_search_rel_tol: 1.0e-3
  # Mean-shift initialisation (§4.3).
  init_bandwidth: 0.15
  init_iters: 10
  init_stride: 2
  init_points: 1024
  # "a_pose" (paper), "mean" (the training set's mean angles) or "perturbed": a tracking
  # cascade trained from the true pose plus noise (init_noise: root metres, root radians,
  # joint radians), for `infer tracking=true init_model=SINGLE_FRAME_MODEL`.
  init_pose: mean
  init_noise: [0.05, 0.1, 0.15]
  # Root offset from the mean-shift mode (metres up, metres deeper), used unless
  # learn_root_offset replaces it by the training set's mean of q*_root - mode.
  init_height_offset: 0.14
  init_depth_offset: 0.1
  learn_root_offset: true
  seed: ${seed}

# Frames per forward pass when evaluating.
eval_batch_size: 256
# Where the fitter keeps the depth crops of the training and validation frames (about 45 KB
# a frame at 512 x 424): "file" writes them to an unlinked temporary file in spill_dir (null:
# the system's temporary folder; not a RAM-backed tmpfs, or nothing is saved) and reads a
# chunk of 1,024 frames at a time when a stage probes them; "memory" holds them all
# (7 GB for the 159 K training frames of +exp=depth15). The model is the same bits either way.
depth_store: file
spill_dir: null
