# One body shape: the skeleton's default adult (about 1.74 m), no variation.
_target_: cascade_torch.skeleton.body.BodySampler
height: [1.74, 1.74]
limb_scale: 0.0
girth_scale: 0.0
girth_part_scale: 0.0
seed: ${seed}
