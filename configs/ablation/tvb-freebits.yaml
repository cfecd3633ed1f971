# Posterior-collapse probe: configs/ablation/tvb-k4.yaml with free bits (1 nat on the whole latent), 600 steps.
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 200
  free_nats: 1.0           # no KL gradient while the batch KL estimate is below 1 nat
steps: 600
batch_size: 4
lr: 0.002
warmup_steps: 50
val_every: 300
val_limit: 120
val_samples: 4
seed: 0
threads: 2
