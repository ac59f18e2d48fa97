# Defaults of the deployed estimator (cascade_torch.runtime.compile.FastCascade and the
# eager CascadedPoseRegressor's `person` check; ops.foreground.person_found).
person:
  # A frame shows a person when at least this many pixels of the initialisation's
  # stride-spaced grid (stride 4 by default: about 16 image pixels each) hold a surface
  # and their median depth lies in the camera's [near, far].
  min_points: 16
