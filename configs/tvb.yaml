# TVB at the CPU default size (4 cameras 96x128, BEV 128x128 at 0.5 m) with the geometric prior
# (preset "tvb": one projected cross-view layer over the merged stride-4 features): the weights
# `coperc run` ships with (coperc/weights/tvb.pt). Every ModelConfig field can be overridden
# under `model:`; preset "tvb-dense" is the paper's plain recipe (CVT's dense attention).
# Data and commands: docs/model-card.md.
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 300     # ramp the KL in: without it the posterior is ignored early on
steps: 3000
batch_size: 4
lr: 0.002
warmup_steps: 100
val_every: 250
val_limit: 240
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible    # a single car is trained on what its cameras can see
