# The eighth stage's recipe (configs/tvb-stage8.yaml) once more from the shipped TVB, with free
# bits against posterior collapse: no KL gradient while the batch's KL estimate is below half a
# nat, so the reconstruction through the posterior may put information in the latent that the
# prior must then learn to spread where the scene is uncertain. The shipped TVB's KL is about
# 0.01 nats. Result, two seeds, each beside a control run of configs/tvb-stage8.yaml with the same
# seed (docs/model-card.md, "Nineteenth stage and free bits"): KL 0.03 to 0.11 nats, the
# candidates' spread and IoU the control's. Not kept.
#
#   coperc train --config configs/ablation/tvb-stage19-freebits.yaml --data data/v3 --out runs/fb-seed31
#   coperc train --config configs/ablation/tvb-stage19-freebits.yaml --data data/v3 --seed 32 --out runs/fb-seed32
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  free_nats: 0.5
init_from: coperc/weights/tvb.pt
steps: 2000
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 31
threads: 1
vehicle_target: visible
