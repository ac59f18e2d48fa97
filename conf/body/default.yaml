# Random body shapes of the rendered subjects (cascade_torch.skeleton.body.BodySampler).
_target_: cascade_torch.skeleton.body.BodySampler
height: [1.50, 1.95]
limb_scale: 0.05
girth_scale: 0.20
girth_part_scale: 0.05
seed: ${seed}
