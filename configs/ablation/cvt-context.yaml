# Ablation: the seventh stage's decoder context blocks (configs/tvb-stage7.yaml) in the CVT
# baseline, so that TVB and CVT are compared with the same decoder. The fourth-stage cvt.pt (then
# shipped; init_from reads whatever cvt.pt is now) for 2000 more steps of the third stage's
# recipe (configs/cvt-stage3.yaml) with three context blocks (dilations 1, 2, 4) that start as
# the identity. Its control is configs/ablation/cvt-context-control.yaml, the same run without them.
# Result, one seed (docs/model-card.md, "The same blocks in CVT"): against the control, drivable
# area +0.003 and lanes +0.008 on the intersection, vehicles equal; the 2000 more steps alone
# gave CVT +0.014 vehicles there. Not shipped: configs/cvt-context.yaml, the same for 6000 steps
# (as many as TVB had since the fourth stage), is the shipped cvt.pt.
#
#   coperc train --config configs/ablation/cvt-context.yaml --data data/v3 --out runs/cvt-context-2000
kind: cvt
preset: cvt
model:
  context_dilations: [1, 2, 4]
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
