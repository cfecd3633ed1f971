# The eighth stage's recipe (configs/tvb-stage8.yaml) once more from the shipped TVB, with a spatial
# latent: one 6-dim z per cell of the latent nets' last block (4x4 cells of 16 m) instead of one for
# the scene. Free bits and a reconstruction-only probe (configs/ablation/tvb-stage19-*.yaml) left
# the latent unused, which pointed at its shape: six numbers for the whole scene, through the
# coarse residual head, can lower the reconstruction loss only a little. Per cell, the posterior
# can say where a vehicle is. No new weights: the pooled layers are applied per cell, so the
# shipped TVB starts it. Compared with the nineteenth stage's controls (same recipe, seeds 31, 32).
# Result (docs/model-card.md, "Spatial latents and the KL's weight"): KL about 0 nats, the spread
# where wrong lower than the controls', IoU the controls'. Not kept.
#
#   coperc train --config configs/ablation/tvb-stage20-spatial.yaml --data data/v3 --out runs/sp-seed31
#   coperc train --config configs/ablation/tvb-stage20-spatial.yaml --data data/v3 --seed 32 --out runs/sp-seed32
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  spatial_latent: true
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
