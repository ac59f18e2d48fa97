# @package model.cascade
# 5 root, 10 torso and 5 stages per limb (each limb: left arm, right arm, left leg, right leg).
root_stages: 5
torso_stages: 10
limb_stages: 5
body_stages: 0
