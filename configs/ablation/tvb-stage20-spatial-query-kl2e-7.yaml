# configs/ablation/tvb-stage20-spatial-query.yaml with the KL weighted 2e-7 (there 2e-5, the ELBO's
# weight for a mean reconstruction loss). A posterior trained on the reconstruction alone, with no
# KL at all, does use z (docs/model-card.md, "Spatial latents and the KL's weight"), but with a code
# of tens of thousands of nats; at 2e-5 that code costs far more than the reconstruction gains.
# Result, two seeds (docs/model-card.md, "Spatial latents and the KL's weight"): KL about 6000 nats,
# spread and IoU as at 1e-6, GED² less good (0.347 and 0.341). By GED², 1e-6 is the better weight.
#
#   coperc train --config configs/ablation/tvb-stage20-spatial-query-kl2e-7.yaml --data data/v3 --out runs/spq-kl2e-7-seed31
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  spatial_latent: true
  latent_channels: [64]
  l2: 0.0000002
  l3: 0.0000002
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
