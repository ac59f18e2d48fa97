# Soft decision-tree ensembles (cascade_torch.learners.soft.SoftTreeLearner): complete
# trees of sigmoid splits sigma((x_f - t) / (tau s_f)), fitted on the stage's joint loss
# through the skeleton's forward kinematics (Adam, tau annealed), deployed hardened
# (tau -> 0) as a flat forest. model.cascade.state_update=oob needs bootstrap: true.
_target_: cascade_torch.learners.soft.SoftTreeLearner
n_trees: 8
depth: 5
# Initialise splits and leaves from a scikit-learn forest of the same depth fitted on the
# stage's target (warm_kind: random or extra; max_features and min_samples_leaf as in forest.yaml;
# extra is faster to fit, 8.34 against 8.39 cm with random at lr 0.05 on +exp=quick seed=3).
warm_start: true
warm_kind: random
max_features: 0.3
min_samples_leaf: 5
# scikit-learn threads of the warm start (-1: all cores); the result does not depend on it.
n_jobs: -1
# Bagging: true fits every tree alone, on the stage loss of its own output, over its own seeded
# bootstrap sample of the rows (warm start and minibatches from those rows only), so each row
# has out-of-bag trees and model.cascade.state_update=oob works; false fits all trees jointly
# on all rows (their mean's loss). max_samples: each bootstrap's size (fraction or count; null: N).
bootstrap: false
max_samples: null
# gauss_newton: exact FK and Jacobian every relinearize_every steps, Adam on the per-frame
# quadratic model in between; exact: autograd through skeleton.joints at every step (slower).
fk_loss: gauss_newton
relinearize_every: 25
# Levenberg-Marquardt penalty damping (diag H + mean diag H) on each frame's step, as the
# cascade's Gauss-Newton target (model.cascade.gn_damping): keeps DOF the joints barely see
# from fitting noise (gauss_newton only).
damping: 0.01
# Soft Adam steps (thresholds and leaves), then leaf-only steps under hard routing: the
# deployed forest is the one these last steps fitted.
steps: 60
hard_steps: 20
batch_size: 256
# Adam steps: leaves in units of each output's spread, thresholds in feature spreads.
# Measured on +exp=quick seed=3 (test error): lr 0.02 / 0.01 7.51 cm, 0.05 / 0.02 8.39 cm
# (the larger steps fit the training rows' residuals closer and generalise worse).
lr: 0.02
lr_threshold: 0.01
# Routing temperature in feature spreads, annealed geometrically over the soft steps.
tau_start: 0.5
tau_end: 0.02
leaf_dtype: float32
block_depth: null
# The fitter seeds every stage's learner from (seed, stage); this is only the fallback.
seed: ${seed}
