# The paper's weak learner: a multi-output random forest fitted by scikit-learn and
# converted to flat tensors (cascade_torch.learners.forest.ForestLearner). The
# defaults are the paper's setting: 16 trees of depth 15 per stage.
_target_: cascade_torch.learners.forest.ForestLearner
# random (RandomForestRegressor) or extra (ExtraTreesRegressor).
kind: random
n_trees: 16
max_depth: 15
# Features tried per split: a fraction of F in (0, 1], a count, "sqrt", "log2" or null (all).
max_features: 0.3
# Minimum frames per leaf: an integer >= 1 or a fraction in (0, 0.5].
min_samples_leaf: 5
# Bootstrap each tree (null: scikit-learn's default, true for random, false for extra)
# and its sample size (fraction or count; null: all frames).
bootstrap: null
max_samples: null
# scikit-learn threads for fitting (-1: all cores); the result does not depend on it.
n_jobs: -1
# Leaf values stored as float32 or float16 (half the model size).
leaf_dtype: float32
# Levels per block step of the flat forest's traversal (null: chosen from the depth).
block_depth: null
# The fitter seeds every stage's forest from (seed, stage); this is only the fallback.
seed: ${seed}
