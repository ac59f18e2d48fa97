# Defaults of the deployed estimator (cascade_torch.runtime.compile.FastCascade and the
# eager CascadedPoseRegressor's `person` check; ops.foreground.person_found).
person:
  # A frame shows a person when at least this many pixels of the initialisation's
  # stride-spaced grid (stride 4 by default: about 16 image pixels each) hold a surface
  # and their median depth lies in the camera's [near, far].
  min_points: 16
# `infer`'s per-frame quality figure (cascade_torch.runtime.confidence.BodyAgreement): the
# fitted body is rendered and compared with the person's observed pixels; a pixel agrees
# when both depths are there and differ by at most this many metres.
quality:
  tolerance: 0.05
  # wider frames are compared on a 2x2 (3x3, ...) reduced grid: the render's cost
  max_width: 320
# `infer`'s per-joint in_view flag (cascade_torch.runtime.confidence.joints_in_view): the joint
# projects inside the image and some person pixel within `radius` metres (at the joint's
# depth) lies between `front` metres in front of the joint and `behind` metres behind it.
in_view:
  radius: 0.05
  front: 0.35
  behind: 0.10
