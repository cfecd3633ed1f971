# Control of configs/ablation/tvb-stage7-context.yaml: the same run (the sixth-stage TVB, encoder
# frozen, 2000 steps, seed 5) without the decoder's context blocks, so that what more training of
# the decoder alone gains is not credited to the blocks.
#
#   coperc train --config configs/ablation/tvb-stage7-control.yaml --data data/v3 --out runs/tvb-s7-control
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
init_from: coperc/weights/tvb.pt
freeze: [encoder]
steps: 2000
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 5
threads: 1
vehicle_target: visible
