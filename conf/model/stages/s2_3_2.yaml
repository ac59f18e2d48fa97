# @package model.cascade
# 2 root, 3 torso and 2 stages per limb (each limb: left arm, right arm, left leg, right leg).
root_stages: 2
torso_stages: 3
limb_stages: 2
body_stages: 0
