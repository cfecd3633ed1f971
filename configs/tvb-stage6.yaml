# Sixth stage of TVB (shipped, --seed 4): the third stage's recipe (configs/tvb-stage3.yaml) once more,
# from the shipped fifth-stage weights, with the encoder trained again and the preset's head
# (the latent on the query grid, BAF attending once). The fourth stage, the same recipe from
# the third's result, gained 0.008 vehicle IoU on the intersection's test split; this asks
# whether another cycle still gains. It changes the encoder, so the cooperative TVBs were
# retrained over it (docs/model-card.md, "Cooperative TVBs").
# Result, two seeds (docs/model-card.md, "Sixth stage"): intersection vehicle 0.401 in both,
# against the fifth stage's 0.394; paired frame by frame, ahead on every intersection class in
# both seeds. Seed 4 had the best validation and shipped.
#
#   coperc train --config configs/tvb-stage6.yaml --data data/v3 --seed 4 --out runs/tvb-s6-seed4
kind: tvb
preset: tvb
model:
  context_dilations: []        # no decoder context blocks, as this stage was trained
  kl_warmup_steps: 0
init_from: coperc/weights/tvb.pt
steps: 2000
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 3
threads: 2
vehicle_target: visible
