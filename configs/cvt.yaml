# The deterministic CVT baseline at the CPU default size (4 cameras 96x128, BEV 128x128 at 0.5 m); the baseline
# TVB is compared with.
kind: cvt
preset: cvt
model: {}
steps: 1200
batch_size: 8
lr: 0.002
warmup_steps: 50
val_every: 300
val_limit: 120
val_samples: 4
seed: 0
threads: 1
