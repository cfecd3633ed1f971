# The spatial-latent probe (configs/ablation/tvb-stage20-spatial.yaml) with the KL weighted as the
# ELBO weighs it. The reconstruction loss is a mean over the 49 152 cells and classes of a map and
# the KL a sum over the latent, so at l2 = l3 = 1 one nat of KL weighs as much as the whole map's
# mean focal loss; the ELBO's own balance is l2 = l3 = 1 / 49 152. Measured on the shipped TVB
# (16 validation frames): the reconstruction's gradient on the posterior mean is about 8e-7 per
# sample, the KL's (mu_q - mu_p) / sigma_p^2 about 6e-3, so at l2 = 1 the KL wins by four orders
# of magnitude, and even free bits leave only the reconstruction's gradient, small against the
# noise of the latent draws. Result (docs/model-card.md, "Spatial latents and the KL's weight"):
# KL 0.14 nats at the end, the spread and IoU as at weight 1. Not kept.
#
#   coperc train --config configs/ablation/tvb-stage20-spatial-elbo.yaml --data data/v3 --out runs/spe-seed31
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  spatial_latent: true
  l2: 0.00002
  l3: 0.00002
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
