# configs/tvb.yaml (the first stage of the shipped TVB) with free bits against posterior
# collapse: no KL gradient while the batch KL estimate is below 1 nat. Same schedule as
# configs/tvb.yaml (3000 steps), so its validation at steps 500 / 1000 / 1500 compares with that
# run's at the same steps (docs/model-card.md, "Posterior collapse").
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 300
  free_nats: 1.0
steps: 3000
batch_size: 4
lr: 0.002
warmup_steps: 100
val_every: 500
val_limit: 120
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible
