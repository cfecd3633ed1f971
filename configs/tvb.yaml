# TVB at the CPU default size (4 cameras 96x128, BEV 128x128 at 0.5 m): the weights `coperc run`
# ships with (coperc/weights/tvb.pt). Every ModelConfig field can be overridden under `model:`.
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 300     # ramp the KL in: without it the posterior is ignored early on
steps: 3000
batch_size: 4
lr: 0.002
warmup_steps: 100
val_every: 500
val_limit: 120
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible    # a single car is trained on what its cameras can see
