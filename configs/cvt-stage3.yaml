# Third stage of the CVT baseline (coperc/weights/cvt.pt), the same as configs/tvb-stage3.yaml's for
# TVB: the same data (data/v3), steps and schedule, so that the two stay comparable.
#
#   coperc train --config configs/cvt-stage3.yaml --data data/v3 --out runs/cvt-s3
kind: cvt
preset: cvt
model:
  context_dilations: []        # no decoder context blocks, as this stage was trained
init_from: coperc/weights/cvt.pt
steps: 2000
batch_size: 8
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible
