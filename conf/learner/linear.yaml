# Ridge regression as the weak learner (cascade_torch.model.cascade.LinearLearner): seconds
# instead of minutes, for smoke tests and debugging of everything around the forests.
_target_: cascade_torch.model.cascade.LinearLearner
ridge: 1.0e-3
