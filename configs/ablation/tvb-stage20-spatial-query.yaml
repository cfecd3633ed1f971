# A spatial latent on the query grid: one 6-dim z per 2 m cell (32 x 32), from prior and posterior
# nets of one residual block each that start fresh (`fresh`; everything else starts from the
# shipped TVB), with the KL weighted as the ELBO weighs it (configs/ablation/tvb-stage20-spatial-elbo.yaml
# says why). On the latent nets' 4 x 4 grid (16 m cells) the reconstruction's gradient on z was too
# small to train the posterior at any KL weight; a 2 m cell is where a missed vehicle is.
# Result, two seeds (docs/model-card.md, "Spatial latents and the KL's weight"): KL about a nat at
# first, 0.28 and 0.08 at the end; spread and IoU the controls'. Not kept.
#
#   coperc train --config configs/ablation/tvb-stage20-spatial-query.yaml --data data/v3 --out runs/spq-seed31   # and --seed 32
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  spatial_latent: true
  latent_channels: [64]
  l2: 0.00002
  l3: 0.00002
init_from: coperc/weights/tvb.pt
fresh: [prior, posterior]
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
