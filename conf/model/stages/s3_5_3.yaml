# @package model.cascade
# 3 root, 5 torso and 3 stages per limb (each limb: left arm, right arm, left leg, right leg).
root_stages: 3
torso_stages: 5
limb_stages: 3
body_stages: 0
