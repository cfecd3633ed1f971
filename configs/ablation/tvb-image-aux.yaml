# configs/tvb.yaml with image-space supervision of the camera features (models/image_head.py):
# per-pixel log-depth (L1) and class (cross-entropy) from data written with
# `coperc dataset ... --aux-labels`. Not trained from scratch; the same head, added to the
# eleventh-stage TVB for one stage, was measured in configs/tvb-image-aux-stage.yaml.
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 300
  image_depth_weight: 1.0
  image_class_weight: 1.0
steps: 3000
batch_size: 4
lr: 0.002
warmup_steps: 100
val_every: 250
val_limit: 240
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible
