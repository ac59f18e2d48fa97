# @package model.cascade
# 1 root, 2 torso and 1 stages per limb (each limb: left arm, right arm, left leg, right leg).
root_stages: 1
torso_stages: 2
limb_stages: 1
body_stages: 0
