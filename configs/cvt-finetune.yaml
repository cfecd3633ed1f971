# Second stage of the CVT baseline (coperc/weights/cvt.pt), the same as configs/tvb-finetune.yaml's
# for TVB: the same data (data/v2), steps and schedule, so that the two stay comparable.
#
#   coperc train --config configs/cvt-finetune.yaml --data data/v2 --out runs/cvt-ft
kind: cvt
preset: cvt
model:
  context_dilations: []        # no decoder context blocks, as this stage was trained
init_from: coperc/weights/cvt.pt
steps: 1500
batch_size: 8
lr: 0.001
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible
