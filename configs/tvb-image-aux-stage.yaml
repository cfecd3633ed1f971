# configs/tvb-stage8.yaml's stage with image-space supervision of the camera features added
# (models/image_head.py): per-pixel log-depth (L1) and class (cross-entropy, the classes include
# lane markings), read from data written with `coperc dataset ... --aux-labels`. It asks whether
# telling the encoder what each pixel shows and how far away it is closes TVB's gap to CVT on
# lanes and in rain. The head is new (it starts at its own initialisation, train.py
# with_new_parts) and inference never runs it. Weights of 0.1 keep the two new terms (about 0.13
# and 0.16 at the start) below the BEV losses they join, so the trained encoder is not pulled away
# from them while the head is still untrained. Result, two seeds against the plain stage from the
# same start (docs/model-card.md, "Image-space supervision"): no IoU gain that the seeds agree on
# (the intersection's lanes -0.003 to +0.008, the highway's lanes behind in every pairing), a
# lower ECE in both; not shipped.
#
#   coperc train --config configs/tvb-image-aux-stage.yaml --data data/aux --init-from runs/tvb-s11-seed13/best.pt \
#       --seed 17 --out runs/tvb-s12aux-seed17      # and --seed 18
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  image_depth_weight: 0.1
  image_class_weight: 0.1
init_from: coperc/weights/tvb.pt
steps: 2000
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 17
threads: 1
vehicle_target: visible
