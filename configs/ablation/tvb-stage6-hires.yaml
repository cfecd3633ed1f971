# Ablation: what a larger camera image buys. The sixth stage's recipe (configs/tvb-stage6.yaml:
# the shipped TVB, its encoder trained again, 2000 steps at lr 5e-4) on cameras of 256x192
# pixels instead of 128x96. The model is the same: the backbone is convolutional and the
# geometric cross-view layer samples its features where each pillar projects, whatever the
# image size. The data are the same traffic seeds re-rendered at the larger size (the scenarios
# with `cameras: {width: 256, height: 192}`; docs/model-card.md, "A larger camera image").
# Result, two seeds, stopped after step 1700: validation +0.03 vehicle IoU, but on the
# intersection's 2000-sample test split vehicles equal or worse and drivable area 0.035 worse,
# paired against the 128x96 sixth stage; trained on half its distinct samples. Not shipped.
#
#   coperc train --config configs/ablation/tvb-stage6-hires.yaml --data DATA_256x192 --out runs/tvb-s6-hires
kind: tvb
preset: tvb
model:
  context_dilations: []        # no decoder context blocks, as this stage was trained
  kl_warmup_steps: 0
init_from: coperc/weights/tvb.pt
steps: 2000
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 3
threads: 1
vehicle_target: visible
