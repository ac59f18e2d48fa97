# @package model.cascade
# 8 root, 15 torso and 8 stages per limb (each limb: left arm, right arm, left leg, right leg).
root_stages: 8
torso_stages: 15
limb_stages: 8
body_stages: 0
