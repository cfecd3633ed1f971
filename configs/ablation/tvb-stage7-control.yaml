# Control of configs/tvb-stage7.yaml: the same run (the sixth-stage TVB, encoder frozen, 2000
# steps, seed 5) without the decoder's context blocks, so that what more training of the decoder
# alone gains is not credited to the blocks. It starts from the sixth stage's run, not from
# coperc/weights/tvb.pt, which has the blocks since the seventh stage shipped.
#
#   coperc train --config configs/ablation/tvb-stage7-control.yaml --data data/v3 --out runs/tvb-s7-control
kind: tvb
preset: tvb
model:
  context_dilations: []        # the control: no decoder context blocks
  kl_warmup_steps: 0
init_from: runs/tvb-s6-seed4/best.pt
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
