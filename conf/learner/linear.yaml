# Ridge regression as the weak learner (cascade_torch.learners.linear.LinearLearner): seconds
# instead of minutes, for smoke tests and debugging of everything around the forests.
_target_: cascade_torch.learners.linear.LinearLearner
ridge: 1.0e-3
