# Cooperative TVB: one feature fusion (--fusion fcooper | attfuse | v2vnet | disconet) trained on
# top of the shipped single-agent TVB. The encoder, the prior and the posterior stay as
# coperc/weights/tvb.pt has them: every vehicle of a run uses that one encoder, so its BEV
# features are what each cooperative model fuses; training the fusion, the flow, the decoder,
# the head and BAF on the fused features keeps a trained model to a few hundred kB over tvb.pt
# (checkpoint.py: extra["base"]).
#
#   coperc train --config configs/coop.yaml --fusion attfuse --data data/coop --out runs/coop-attfuse
kind: tvb
preset: tvb
# the shipped tvb.pt's latent: one z per 2 m cell, the KL weighted 1e-6 (configs/tvb-stage20.yaml);
# the model config must be the base's, or its weights do not load
model:
  spatial_latent: true
  latent_channels: [64]
  l2: 0.000001
  l3: 0.000001
init_from: coperc/weights/tvb.pt
freeze: [encoder, prior, posterior]
steps: 600
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 200
val_limit: 0
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible             # with a fusion: the vehicles any CAV of the group sees
max_agents: 5
comm_range_m: 70.0
