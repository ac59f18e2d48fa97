# Every key of a data config that cascade_torch.data.build reads, with its default: the data
# group's options (conf/data/*.yaml) start from this file and set only their source and
# what differs. Not a data option itself (pick one with data=NAME / +data=NAME).
# Set by every data option: its name and its clip source (procedural or mocap).
name: ???
source: ???
# Dataset folder (relative paths: to the working directory).
output: outputs/data/${data.name}
# Stop after this many frames (views included); null: all clips.
max_frames: null
# Keep a frame only if some joint moved at least this far (metres) since the last kept one.
min_joint_motion: 0.05
# Renders of every kept pose, each with its own body shape and placement.
views_per_pose: 1
# Mocap only: floor = this quantile of the lowest foot point over a clip.
floor_quantile: 0.9
# Frames per render batch.
batch_size: 64
# torch threads while building (null: torch's default). One thread per process is the
# fastest on a shared machine: OpenMP threads spin-wait for each other when cores are busy.
threads: 1
# Clips read (and retargeted) ahead in a loader thread, beside the rendering.
prefetch: 1
# Render processes beside the builder (0: render in the builder process). On an idle
# multi-core machine 2 or more speed the build up; on a busy one they only add overhead.
# The output is the same bytes for any number.
workers: 0
# Fractions of frames per split; whole clips go to one split (protocol "clip"),
# and the same fractions cut the shuffled frames for protocol "random_frame".
split: {train: 0.8, val: 0.1, test: 0.1}
placement:
  distance: [1.5, 4.0]          # root depth (m); raised where a body does not fit at the near end
  yaw_deg: [-45.0, 45.0]        # heading about the vertical; 0 faces the camera
  full_circle: false            # true: heading uniform over 360 deg
  camera_height: [0.8, 1.1]     # camera above the floor (m); the camera is level
  lateral: 1.0                  # fraction of the sideways range that keeps the body in view
  margin_px: 2                  # free pixels at the image border
# Kinect v2 sensor noise (cascade_torch.render.noise.KinectNoise keyword arguments), or null for exact depth.
noise: null
# What surrounds the person: null (nothing: background everywhere else) or room (a floor
# under the feet, walls and boxes behind and beside at random distances; the labels stay
# the person's; cascade_torch.render.scene).
scene: null
# Render a T-pose calibration frame of every body (each frame has its own body and
# placement): the subject calibration of the paper's §3, which evaluation uses to estimate
# the bones the model is given. false: no calibration frames (evaluation then uses the true bones and says so).
calibration: true
# Partial views: the probability that a frame is cut by an image border (half of them lose
# the lower body below a row between chest and knees, half a band at a random border;
# cascade_torch.render.truncate), or null for whole-body views only.
truncate: null
# Left-right mirrored poses: the share of frames (spread evenly along each clip, no random
# draw) that show their pose reflected through the body's midplane (sides swapped; the
# truth is the mirrored pose), or null for the poses as performed. 0.5 with two views per
# pose: every pose once as performed and once mirrored, twice the distinct poses per frame.
mirror: null
# A clip that cannot be read (or gives non-finite poses): stop the build naming it, or skip it.
on_error: stop
# Checksums of a cached dataset compared when a run opens it: full (every byte, once per run),
# quick (sizes and sampled blocks) or none. A damaged cache is rebuilt; a damaged data.path refused.
verify: full
