# Ablation pair (with tvb-k0.yaml): TVB, K = 4, short schedule, every vehicle as target.
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 200     # ramp the KL in: without it the posterior is ignored early on
steps: 1200
batch_size: 4
lr: 0.002
warmup_steps: 50
val_every: 300
val_limit: 120
val_samples: 4
seed: 0
threads: 1
