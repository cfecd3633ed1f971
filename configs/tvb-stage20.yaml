# Twentieth stage, shipped as tvb.pt until the twenty-first (from soup18, the nineteenth stage's start): a spatial latent,
# one 6-dim z per 2 m cell of the 32x32 query grid (prior and posterior start fresh: their last block
# changes shape), with the KL weighted 1e-6. configs/ablation/tvb-stage20-spatial-query.yaml weights
# it 2e-5 (the ELBO's weight for a mean reconstruction loss): there the posterior collapsed, because
# the code it finds costs thousands of nats. Here KL is about 1200 nats and the candidates differ
# where the map is wrong (docs/model-card.md, "Spatial latents and the KL's weight").
#
#   coperc train --config configs/tvb-stage20.yaml --data data/v3 --out runs/spq-kl1e-6-seed31
#   cp runs/spq-kl1e-6-seed31/best.pt coperc/weights/tvb.pt
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  spatial_latent: true
  latent_channels: [64]
  l2: 0.000001
  l3: 0.000001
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
