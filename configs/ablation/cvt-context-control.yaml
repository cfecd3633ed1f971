# Control of configs/ablation/cvt-context.yaml: the same run (the fourth-stage cvt.pt, then shipped,
# 2000 more steps, seed 5) without the decoder's context blocks.
#
#   coperc train --config configs/ablation/cvt-context-control.yaml --data data/v3 --out runs/cvt-context-control
kind: cvt
preset: cvt
model:
  context_dilations: []        # the control: no decoder context blocks
init_from: coperc/weights/cvt.pt
steps: 2000
batch_size: 8
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 5
threads: 1
vehicle_target: visible
