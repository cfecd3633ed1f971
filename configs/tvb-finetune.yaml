# Second stage of the shipped TVB (coperc/weights/tvb.pt): continue from configs/tvb.yaml's
# weights at its last step (runs/tvb/last.pt) with vehicles weighted 4x more (pos_weight 16),
# because after the first stage the vehicle channel had not yet separated from its prior.
# docs/model-card.md has the figures of both stages.
kind: tvb
preset: tvb
model:
  pos_weight: [16.0, 1.0, 4.0]
init_from: runs/tvb/last.pt
steps: 1000
batch_size: 4
lr: 0.001
warmup_steps: 50
val_every: 250
val_limit: 240
val_samples: 4
seed: 1
threads: 2
vehicle_target: visible
