# Ablation pair (with tvb-k4.yaml): no normalizing flow (K = 0), everything else equal.
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 200
  flow_steps: 0            # ablation: no flow (K = 0), analytic KL
steps: 1200
batch_size: 4
lr: 0.002
warmup_steps: 50
val_every: 300
val_limit: 120
val_samples: 4
seed: 0
threads: 1
