# The deterministic CVT baseline, same data and recipe as tvb.yaml (batch 8: it is 4x cheaper a step).
# coperc/weights/cvt.pt; TVB is compared with it.
kind: cvt
preset: cvt
model: {}
steps: 3000
batch_size: 8
lr: 0.002
warmup_steps: 100
val_every: 500
val_limit: 120
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible    # a single car is trained on what its cameras can see
